"""Integrates free rigid bodies with so3jax and prints how well the invariants hold.

    python -m experiments.demo [--num_steps=100] [--dt=1e-3] [--seed=0]

For the paper's uniform cube and prism and one physical non-diagonal tensor it draws an
initial state as the datasets do (R0 uniform on SO(3), |Pi0| = 50), rolls it out with
fixed-step RK4 and adaptive Tsit5, in float32 and float64, and prints the largest
relative drift of the energy h = 1/2 Pi.J^-1 Pi, of the Casimir |Pi| and of the
world-frame angular momentum R Pi over the rollout.
"""

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

from so3jax import dynamics, inertia, so3

_NUM_STEPS = flags.DEFINE_integer("num_steps", 100, "frames to integrate")
_DT = flags.DEFINE_float("dt", 1e-3, "time between frames")
_SEED = flags.DEFINE_integer("seed", 0, "seed of the initial state")

BODIES = {
    "uniform cube": np.eye(3) * 3.0,
    "uniform prism": np.diag([2.4, 0.71, 0.6]),
    # A box-like body (principal moments 1 : 1.3 : 1.8) whose principal axes are turned
    # away from the body axes, so J^-1 is full.
    "non-diagonal (physical)": np.asarray(
        so3.exp(jnp.array([0.3, -0.5, 0.2]))
        @ jnp.diag(1.0 / jnp.array([1.0, 1.3, 1.8]))
        @ so3.exp(jnp.array([0.3, -0.5, 0.2])).T
    ),
}


def relative_drift(values: np.ndarray) -> float:
    """Largest deviation from the initial value, relative to its size."""
    values = np.asarray(values, np.float64)
    return float(np.max(np.abs(values - values[0])) / np.max(np.abs(values[0])))


def invariant_drifts(inverse_inertia: np.ndarray, dtype, solver: str, seed: int, dt: float, num_steps: int) -> dict:
    """Drifts of energy, |Pi| and R Pi over one rollout."""
    rng = np.random.default_rng(seed)
    q0 = jnp.asarray(rng.normal(size=4), dtype)
    pi0 = rng.normal(size=3)
    pi0 = jnp.asarray(50.0 * pi0 / np.linalg.norm(pi0), dtype)
    states = dynamics.rollout(q0, pi0, jnp.asarray(inverse_inertia, dtype), dt, num_steps, solver=solver)
    world = np.asarray(dynamics.world_angular_momentum(states))
    return {
        "energy": relative_drift(dynamics.energy(states.pi, jnp.asarray(inverse_inertia, dtype))),
        "|Pi|": relative_drift(dynamics.casimir(states.pi)),
        "R Pi": float(np.max(np.linalg.norm(world - world[0], axis=-1)) / np.linalg.norm(world[0])),
        "rotation (deg)": float(
            np.degrees(
                so3.rotation_angle(so3.quaternion_to_rotation(states.q[0]).T @ so3.quaternion_to_rotation(states.q[-1]))
            )
        ),
    }


def main(argv):
    del argv
    print(f"so3jax demo: |Pi0| = 50, dt = {_DT.value}, {_NUM_STEPS.value} steps, seed {_SEED.value}")
    print(f"{'body':26s} {'solver':7s} {'dtype':8s} {'energy':>10s} {'|Pi|':>10s} {'R Pi':>10s} {'turned':>8s}")
    for name, inverse_inertia in BODIES.items():
        inertia.validate_inverse_inertia(inverse_inertia, name=name, strict=True)
        for solver in ("rk4", "tsit5"):
            for dtype, enable_x64 in (("float32", False), ("float64", True)):
                with jax.enable_x64(enable_x64):
                    drifts = invariant_drifts(
                        inverse_inertia, jnp.dtype(dtype), solver, _SEED.value, _DT.value, _NUM_STEPS.value
                    )
                print(
                    f"{name:26s} {solver:7s} {dtype:8s} {drifts['energy']:10.2e} {drifts['|Pi|']:10.2e} "
                    f"{drifts['R Pi']:10.2e} {drifts['rotation (deg)']:7.1f}d"
                )
    print("drifts are max |x(t) - x(0)| / |x(0)| over the rollout; 'turned' is the angle from R(0) to R(T).")


if __name__ == "__main__":
    app.run(main)
