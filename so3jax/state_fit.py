"""The rollout's initial state fitted to the pixels of the frames it conditions on.

The model's initial state comes from its encodings (`so3jax.model.initial_state_from_encodings`).
Each encoding is a few hundredths of a radian off, so even five of them leave the body
rate a hundredth of a radian a frame off, a quarter of a radian after 30 frames: the
30-step error grows from that, not from ``J`` (within 1 % of the truth). The frames say
more than their encodings. Given a renderer ``D`` (the model's decoder, rotations to
frames), the state at the first of ``n`` conditioning frames ``I_0 .. I_{n-1}`` is refined
to minimise the pixel error of the rolled-out frames,

    C(theta) = sum_j || D(R_j(theta)) - I_j ||^2,
    (R_j(theta))_j = rollout(R_0 exp(delta), J (omega_0 + nu)),   theta = (delta, nu),

a correction ``delta`` of the rotation (radians, body frame) and ``nu`` of the body rate
(radians per time unit), from ``theta = 0`` at the encoder's state. The rollout is the
model's own Lie-Poisson solve with its learned ``J``; nothing learns, and no frame is read
but the conditioning ones (analysis by synthesis at test time, as the pose refinement
that follows a pose search in cryo-EM and in object pose estimation).

The solver is Levenberg-Marquardt with Marquardt's scaling: each iteration takes the
residual's six-column Jacobian in forward mode (six JVPs through the rollout and the
renderer), solves ``(A + lambda diag(A)) s = -J_r^T r`` with ``A = J_r^T J_r``, and keeps
the step only where ``C`` falls (``lambda / 3`` then, ``lambda * 10`` otherwise): ``C``
never rises. A fixed number of iterations, no data-dependent control flow, so the fit
jits and vmaps over trajectories.
"""

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from so3jax import dynamics, so3

Renderer = Callable[[Float[Array, "n 3 3"]], Float[Array, "n h w c"]]

INITIAL_DAMPING = 1e-2  # Marquardt's lambda at the first iteration
_ACCEPT, _REJECT = 1.0 / 3.0, 10.0


class StateFit(NamedTuple):
    """What `fit_initial_state` returns.

    Attributes:
      state: the fitted state at the first conditioning frame.
      cost: ``C`` at the fitted state.
      initial_cost: ``C`` at the encoder's state.
      history: ``(steps,)`` ``C`` after each iteration (never rising).
    """

    state: dynamics.RigidBodyState
    cost: Float[Array, ""]
    initial_cost: Float[Array, ""]
    history: Float[Array, " steps"]


def fit_initial_state(
    render: Renderer,
    frames: Float[Array, "n h w c"],
    start: dynamics.RigidBodyState,
    inverse_inertia: Float[Array, "3 3"],
    frame_dt: float,
    *,
    steps: int,
    solver: dynamics.SolverName = "rk4",
    substeps: int = 1,
) -> StateFit:
    """Refines ``start`` so that its rollout, rendered, matches ``frames`` (module docstring).

    Args:
      render: rotations ``(n, 3, 3)`` to frames ``(n, h, w, c)``, differentiable in
        forward mode (``jax.jvp``).
      frames: the ``n >= 2`` conditioning frames, the first at ``start``'s time.
      start: the state to refine, ``q`` ``(4,)`` and ``pi`` ``(3,)``.
      inverse_inertia: ``J^-1`` of the rollout.
      frame_dt: time between frames.
      steps: Levenberg-Marquardt iterations (a static int; 0 returns ``start``).
      solver: `so3jax.dynamics.rollout` solver.
      substeps: RK4 steps a frame.

    Returns:
      The `StateFit`.
    """
    if int(steps) != steps or steps < 0:
        raise ValueError(f"steps must be a non-negative int, got {steps!r}")
    count = frames.shape[0]
    if count < 2:
        raise ValueError(f"the fit needs at least 2 frames (a rotation and a rate), got {count}")
    inertia_tensor = jnp.linalg.inv(inverse_inertia)
    rotation = so3.quaternion_to_rotation(start.q)
    rate = inverse_inertia @ start.pi

    def state(theta):
        return dynamics.RigidBodyState(
            q=so3.rotation_to_quaternion(rotation @ so3.exp(theta[:3])), pi=inertia_tensor @ (rate + theta[3:])
        )

    def residual(theta):
        moved = state(theta)
        path = dynamics.rollout(
            moved.q, moved.pi, inverse_inertia, frame_dt, count - 1,
            solver=solver, substeps=substeps, forward_mode=True,
        )  # fmt: skip
        return (render(so3.quaternion_to_rotation(path.q)) - frames).ravel()

    def cost(theta):
        return jnp.sum(residual(theta) ** 2)

    def iteration(carry, _):
        theta, damping = carry
        # The residual and its six directional derivatives in one pass (the Jacobian's columns).
        values, columns = jax.vmap(lambda tangent: jax.jvp(residual, (theta,), (tangent,)), out_axes=(None, 1))(
            jnp.eye(6, dtype=theta.dtype)
        )
        current = jnp.sum(values**2)
        normal = columns.T @ columns
        gradient = columns.T @ values
        # Marquardt's scaling, with a floor for a direction the frames do not see.
        scaled = normal + damping * jnp.diag(jnp.diag(normal) + 1e-12 * jnp.trace(normal) + 1e-30)
        trial = theta + jnp.linalg.solve(scaled, -gradient)
        trial_cost = cost(trial)
        better = trial_cost < current  # a NaN trial is never better
        return (
            (jnp.where(better, trial, theta), jnp.where(better, damping * _ACCEPT, damping * _REJECT)),
            (current, jnp.where(better, trial_cost, current)),
        )

    theta = jnp.zeros(6, frames.dtype)
    if steps == 0:
        return StateFit(
            state=dynamics.RigidBodyState(q=start.q, pi=start.pi),
            cost=cost(theta),
            initial_cost=cost(theta),
            history=jnp.zeros((0,), frames.dtype),
        )
    (theta, _), (before, history) = jax.lax.scan(
        iteration, (theta, jnp.asarray(INITIAL_DAMPING, frames.dtype)), None, length=int(steps)
    )
    return StateFit(state=state(theta), cost=history[-1], initial_cost=before[0], history=history)
