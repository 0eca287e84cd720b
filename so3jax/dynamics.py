"""Free rigid-body dynamics on T*SO(3), reduced: Lie-Poisson (Euler) equations.

The state is ``(q, pi)``: the orientation quaternion ``q = (w, x, y, z)`` (body to
world, see `so3jax.so3`) and the body-frame angular momentum ``pi``. With the inverse
inertia tensor ``J^-1`` (body frame, symmetric positive definite)::

    Omega  = J^-1 pi                    body angular velocity
    dpi/dt = pi x Omega                 Lie-Poisson / Euler equation
    dq/dt  = 1/2 Q(Omega) q             quaternion kinematics of dR/dt = R hat(Omega)

where, for scalar-first quaternions, ``Q(Omega) = [[0, -Omega^T], [Omega, -hat(Omega)]]``
(``1/2 Q(Omega) q`` is the Hamilton product ``1/2 q * (0, Omega)``). The paper drops the
factor 1/2 (BUILD_NOTES.md, "The paper's errata"); it is here.

Invariants: the energy ``h(pi) = 1/2 pi . J^-1 pi``, the Casimir ``|pi|`` and the
world-frame angular momentum ``R(q) pi``.
"""

from typing import Literal, NamedTuple

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

from so3jax import so3
from so3jax.typing import Matrix3, Matrix4, Quaternion, Scalar, Vector3


class RigidBodyState(NamedTuple):
    """State of a free rigid body; leaves may carry leading (batch or time) axes.

    Attributes:
      q: ``(..., 4)`` unit quaternion ``(w, x, y, z)``, body to world.
      pi: ``(..., 3)`` angular momentum in the body frame,
        obeying ``dpi/dt = pi x J^-1 pi``.
    """

    q: Quaternion
    pi: Vector3


def kinematics_matrix(omega: Vector3) -> Matrix4:
    """``Q(Omega)`` with ``dq/dt = 1/2 Q(Omega) q`` for scalar-first quaternions.

    Args:
      omega: ``(..., 3)`` body angular velocity.

    Returns:
      ``(..., 4, 4)`` matrix ``[[0, -Omega^T], [Omega, -hat(Omega)]]``.
    """
    top = jnp.concatenate([jnp.zeros_like(omega[..., :1]), -omega], axis=-1)
    bottom = jnp.concatenate([omega[..., :, None], -so3.hat(omega)], axis=-1)
    return jnp.concatenate([top[..., None, :], bottom], axis=-2)


def lie_poisson_vector_field(state: RigidBodyState, inverse_inertia: Matrix3) -> RigidBodyState:
    """Time derivative of ``(q, pi)``: ``(1/2 Q(J^-1 pi) q, pi x J^-1 pi)``.

    Args:
      state: current ``(q, pi)``, unbatched.
      inverse_inertia: ``(3, 3)`` inverse inertia tensor ``J^-1`` in the body frame.

    Returns:
      The derivative, as a `RigidBodyState`.
    """
    omega = inverse_inertia @ state.pi
    dq = 0.5 * kinematics_matrix(omega) @ state.q
    dpi = jnp.cross(state.pi, omega)
    return RigidBodyState(q=dq, pi=dpi)


def energy(pi: Vector3, inverse_inertia: Matrix3) -> Scalar:
    """Reduced Hamiltonian ``h(pi) = 1/2 pi . J^-1 pi`` (rotational kinetic energy).

    Args:
      pi: ``(..., 3)`` body angular momentum.
      inverse_inertia: ``(3, 3)`` inverse inertia tensor.

    Returns:
      ``(...)`` energy.
    """
    return 0.5 * jnp.einsum("...i,ij,...j->...", pi, inverse_inertia, pi)


def casimir(pi: Vector3) -> Scalar:
    """The Casimir ``|pi|``, conserved by every Lie-Poisson flow on so(3)*.

    Args:
      pi: ``(..., 3)`` body angular momentum.

    Returns:
      ``(...)`` norm of ``pi``.
    """
    return jnp.linalg.norm(pi, axis=-1)


def world_angular_momentum(state: RigidBodyState) -> Vector3:
    """Spatial angular momentum ``R(q) pi``, constant for a free body.

    Args:
      state: ``(q, pi)`` with any leading axes.

    Returns:
      ``(..., 3)`` angular momentum in the world frame.
    """
    return jnp.einsum("...ij,...j->...i", so3.quaternion_to_rotation(state.q), state.pi)


class RK4(diffrax.AbstractERK):
    """The classical fourth-order Runge-Kutta method, as a diffrax solver.

    Fixed step only: its embedded error estimate is zero, so an adaptive step-size
    controller would never reject a step.
    """

    tableau = diffrax.ButcherTableau(
        c=np.array([0.5, 0.5, 1.0]),
        b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
        b_error=np.zeros(4),
        a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])),
    )
    interpolation_cls = diffrax.ThirdOrderHermitePolynomialInterpolation.from_k

    def order(self, terms):
        del terms
        return 4


SolverName = Literal["rk4", "tsit5", "dopri5"]


def _make_solver(solver: SolverName) -> diffrax.AbstractSolver:
    solvers = {"rk4": RK4, "tsit5": diffrax.Tsit5, "dopri5": diffrax.Dopri5}
    if solver not in solvers:
        raise ValueError(f"solver must be one of {sorted(solvers)}, got {solver!r}")
    return solvers[solver]()


def rollout(
    q0: Quaternion,
    pi0: Vector3,
    inverse_inertia: Matrix3,
    dt: float,
    num_steps: int,
    *,
    solver: SolverName = "rk4",
    rtol: float = 1e-8,
    atol: float = 1e-8,
    substeps: int = 1,
    forward_mode: bool = False,
) -> RigidBodyState:
    """Integrates the Lie-Poisson equations frame by frame with diffrax.

    Each frame interval ``[t, t + dt]`` is one diffrax solve: ``substeps`` fixed RK4
    steps (one by default), or an adaptive Tsit5/Dopri5 solve with the given tolerances.
    One RK4 step a frame is accurate for the datasets' rates (0.05-0.16 rad a frame) but
    unstable near 3 rad a frame (the energy grows without bound in 13 % of 9-frame
    rollouts of the prism's ``J``), a rate an encoder's two conditioning frames can imply
    when one of them is off by its symmetry; more substeps keep such a rollout bounded. The
    quaternion is renormalised after every frame (Andrle and Crassidis), so the
    returned orientations are unit quaternions.

    Args:
      q0: ``(4,)`` initial quaternion ``(w, x, y, z)``; normalised before use.
      pi0: ``(3,)`` initial body angular momentum.
      inverse_inertia: ``(3, 3)`` inverse inertia tensor ``J^-1``.
      dt: time between frames.
      num_steps: number of frames to advance (a static Python int).
      solver: ``"rk4"`` (fixed step, the default), ``"tsit5"`` or ``"dopri5"``.
      rtol: relative tolerance of the adaptive solvers.
      atol: absolute tolerance of the adaptive solvers.
      substeps: RK4 steps a frame (a static Python int; RK4 only).
      forward_mode: differentiate with ``jax.jvp`` / ``jax.jacfwd`` too (diffrax's
        `DirectAdjoint`); the default's checkpointed adjoint supports reverse mode only.

    Returns:
      `RigidBodyState` with leaves of shape ``(num_steps + 1, 4)`` and
      ``(num_steps + 1, 3)``: the initial state followed by one state per frame.
    """
    if int(num_steps) != num_steps or num_steps < 0:
        raise ValueError(f"num_steps must be a non-negative int, got {num_steps!r}")
    if int(substeps) != substeps or substeps < 1:
        raise ValueError(f"substeps must be a positive int, got {substeps!r}")
    if substeps != 1 and solver != "rk4":
        raise ValueError(f"substeps applies to the fixed-step rk4 solver only, got solver {solver!r}")
    ode_solver = _make_solver(solver)
    dt0 = dt / int(substeps)
    if solver == "rk4":
        controller = diffrax.ConstantStepSize()
        max_steps = int(substeps)
    else:
        controller = diffrax.PIDController(rtol=rtol, atol=atol)
        max_steps = 4096
    term = diffrax.ODETerm(lambda t, y, args: lie_poisson_vector_field(y, args))

    def advance_one_frame(state: RigidBodyState, _) -> tuple[RigidBodyState, RigidBodyState]:
        solution = diffrax.diffeqsolve(
            term,
            ode_solver,
            t0=0.0,
            t1=dt,
            dt0=dt0,
            y0=state,
            args=inverse_inertia,
            stepsize_controller=controller,
            saveat=diffrax.SaveAt(t1=True),
            max_steps=max_steps,
            adjoint=diffrax.DirectAdjoint() if forward_mode else diffrax.RecursiveCheckpointAdjoint(),
        )
        q, pi = jax.tree.map(lambda leaf: leaf[0], solution.ys)
        next_state = RigidBodyState(q=q / jnp.linalg.norm(q), pi=pi)
        return next_state, next_state

    q0 = q0 / jnp.linalg.norm(q0)
    initial = RigidBodyState(q=q0, pi=jnp.asarray(pi0, dtype=q0.dtype))
    _, trajectory = jax.lax.scan(advance_one_frame, initial, None, length=int(num_steps))
    return jax.tree.map(lambda first, rest: jnp.concatenate([first[None], rest], axis=0), initial, trajectory)
