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

A local fit cannot leave a wrong basin, and the encoder's rare gross errors are mostly of
one kind: an encoding turned by about half a turn about one of ``J``'s principal axes (on
the uniform prism, 31 of 7,000 test frames are more than 1 rad off; 25 of them are nearer
such a turn than the truth, and the median angle of the 31 to their nearest one is 0.65
rad). Those turns ``S`` are the symmetries of the inertia (``S J S^T = J``; for distinct
moments exactly the identity and the three half-turns, `inertia_symmetries`),
and Euler's equations carry them along: if ``(R_t, Pi_t)`` is a solution, so is
``(R_t S, S^T Pi_t)``. So no dynamics term can tell them apart. But a trajectory's
encodings can: before the state is taken from them, `agree_by_symmetries` turns the odd
one back to agree with the majority of its neighbours (as phase unwrapping does for an
angle known up to a period).

The decoder's own errors are the fit's limit: started at the aligned true state, the fit
moves to where the decoder draws the conditioning frames best, and the rollout drifts
from there (on the uniform prism's validation split, 0.029 rad off at step 1 and 0.099 at
30; the true state's rollout 0.002 and 0.020). Those errors depend on the pose. The
camera's roll is an exact symmetry of the frames: a frame of ``R`` turned a quarter turn
counter-clockwise in its plane is, pixel for pixel, the frame of ``R_z(pi/2) R``
(`so3jax.augment`; the lighting is along the view axis). So the fit may compare the
decoder's drawings at ``R_z(k pi/2) R_j`` with the frames rolled ``k`` quarter turns,
``k < rolls``: the same six unknowns, ``rolls`` times the evidence, drawn at poses the
decoder errs at differently, so its errors average rather than steer the state (as
test-time augmentation by a known symmetry does). The latent's world frame must be the
camera's for ``R_z`` to be the roll: the pose-first stage's search renders through the
scene's camera and gives it (the aligned world rotation of its runs is within 0.006 rad
of the identity); an encoder trained end to end from a random start learns its own.
"""

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from so3jax import augment, dynamics, so3

Renderer = Callable[[Float[Array, "n 3 3"]], Float[Array, "n h w c"]]

INITIAL_DAMPING = 1e-2  # Marquardt's lambda at the first iteration
_ACCEPT, _REJECT = 1.0 / 3.0, 10.0


# Sign patterns diag(s) of the inertia's symmetries in its principal frame: the identity,
# then half-turns about the first, second and third principal axis (two signs flipped,
# so each has determinant +1 whatever the handedness of the eigenvectors).
_SYMMETRY_SIGNS = ((1.0, 1.0, 1.0), (1.0, -1.0, -1.0), (-1.0, 1.0, -1.0), (-1.0, -1.0, 1.0))


def inertia_symmetries(inertia_tensor: Float[Array, "3 3"]) -> Float[Array, "4 3 3"]:
    """The rotations ``S`` with ``S J S^T = J``: the identity and a half-turn about each principal axis.

    For distinct moments these are all of them; for a degenerate ``J`` (the uniform cube's
    isotropic one) they are four of infinitely many, about whichever eigenvectors
    ``eigh`` returns.

    Args:
      inertia_tensor: a symmetric ``J``, body frame.

    Returns:
      ``(4, 3, 3)`` body-frame rotations, the identity first.
    """
    _, axes = jnp.linalg.eigh(inertia_tensor)
    signs = jnp.asarray(_SYMMETRY_SIGNS, axes.dtype)
    return jnp.einsum("ij,kj,lj->kil", axes, signs, axes)


class SymmetryChoice(NamedTuple):
    """What `agree_by_symmetries` returns.

    Attributes:
      rotations: ``(n, 3, 3)`` each rotation times its chosen symmetry.
      turns: ``(n, 3, 3)`` those symmetries (``rotations = input @ turns``; the identity
        for the rotations left as they were).
    """

    rotations: Float[Array, "n 3 3"]
    turns: Float[Array, "n 3 3"]


def agree_by_symmetries(rotations: Float[Array, "n 3 3"], symmetries: Float[Array, "k 3 3"]) -> SymmetryChoice:
    """The rotations of a few frames of one trajectory turned, in the body frame, to agree with their majority.

    Frames a few hundredths of a radian apart are far nearer each other than a half-turn.
    So each rotation takes the symmetry that brings it nearest a reference one; the
    symmetry most of them took is the majority's (the reference's own on a tie, then the
    first), and every rotation is turned to agree with the majority: an encoding that
    agrees already is kept as it is. The reference is the window's medoid, the rotation
    with the largest summed ``tr(R_i^T R_j)`` over the others (the middle one on a tie):
    a reference that is itself a gross miss not near any half-turn would make every other
    rotation's choice arbitrary.

    The pixels do not choose. A half-turn can draw the body's frame nearly as the truth
    does (on the uniform prism, about its largest moment: a window's drawn error 47.3
    against 47.5), or better where the decoder is poor: letting the pixels turn the whole
    window made the 30-step error of ten of the 700 training trajectories worse, by up to
    105 x1e-3. The encoder, right on 99.5 % of the frames, judges better by majority.

    Args:
      rotations: ``(n, 3, 3)`` encodings of consecutive frames.
      symmetries: ``(k, 3, 3)`` a group of body-frame rotations, the identity first
        (`inertia_symmetries`).

    Returns:
      The `SymmetryChoice`.
    """
    count, options = rotations.shape[0], symmetries.shape[0]
    # tr(A^T B) = 1 + 2 cos(angle between A and B): the largest is the nearest.
    pairwise = jnp.einsum("nij,mij->nm", rotations, rotations)
    pairwise = jnp.where(jnp.eye(count, dtype=bool), 0.0, pairwise + pairwise.T)  # so two frames tie exactly
    summed = jnp.sum(pairwise, axis=1)
    order = jnp.asarray([(count // 2 + shift) % count for shift in range(count)])  # the middle first
    reference = order[jnp.argmax(summed[order])]
    candidates = jnp.einsum("nij,kjl->nkil", rotations, symmetries)
    nearness = jnp.einsum("ij,nkij->nk", rotations[reference], candidates)
    agreeing = jnp.argmax(nearness, axis=1)  # the reference's own is the identity
    votes = jnp.sum(jax.nn.one_hot(agreeing, options, dtype=jnp.int32), axis=0)
    # The majority is at R_ref S_g^T; the first maximum of the votes, the identity first.
    majority = jnp.argmax(votes)
    turns = symmetries[agreeing] @ symmetries[majority].T
    return SymmetryChoice(rotations=rotations @ turns, turns=turns)


class Consensus(NamedTuple):
    """What `replace_by_consensus` returns.

    Attributes:
      rotations: ``(n, 3, 3)`` the window with each outlier replaced by the consensus line.
      outliers: ``(n,)`` True where a rotation was replaced.
    """

    rotations: Float[Array, "n 3 3"]
    outliers: Bool[Array, " n"]


def window_pairs(count: int) -> np.ndarray:
    """``(p, 2)`` every pair ``(a, b)``, ``a < b``, of a window of ``count`` frames, in row order (static)."""
    return np.array([(a, b) for a in range(count) for b in range(a + 1, count)]).reshape(-1, 2)


def pair_lines(rotations: Float[Array, "n 3 3"]) -> Float[Array, "p n 3 3"]:
    """For every pair ``(a, b)`` of a window (`window_pairs`), the window drawn as the path of
    constant body rate through its two rotations, ``R_a exp((j - a) log(R_a^T R_b) / (b - a))``.

    Each line passes through its pair exactly and extrapolates the others; the line of a
    pair that are both right is the path to first order over a few frames, whatever the
    rest of the window says (`replace_by_consensus` counts each line's inliers;
    `so3jax.evaluate` scores them by the pixels).

    Args:
      rotations: ``(n, 3, 3)`` encodings of consecutive frames, ``n >= 2``.

    Returns:
      ``(n (n - 1) / 2, n, 3, 3)`` the lines, pair by pair.
    """
    pairs = window_pairs(rotations.shape[0])
    frames = jnp.arange(rotations.shape[0], dtype=rotations.dtype)
    firsts, seconds = rotations[pairs[:, 0]], rotations[pairs[:, 1]]
    rates = so3.log(jnp.swapaxes(firsts, -1, -2) @ seconds) / (pairs[:, 1] - pairs[:, 0])[:, None]  # (p, 3)
    steps = (frames[None, :] - pairs[:, :1])[..., None] * rates[:, None, :]  # (p, n, 3)
    return firsts[:, None] @ so3.exp(steps)


def replace_by_consensus(rotations: Float[Array, "n 3 3"], threshold: float) -> Consensus:
    """A window's gross misses replaced by the constant-rate line through the rotations that agree.

    A miss that is no symmetry of ``J`` is no turn away from the truth (`agree_by_symmetries`
    leaves it), and the line fit of `so3jax.model.initial_state_from_encodings` averages it
    in. So, as RANSAC does: every pair ``(a, b)`` of the window proposes the path of constant
    body rate through its two rotations, ``R_a exp((j - a) log(R_a^T R_b) / (b - a))``; the
    rotations within ``threshold`` rad of it are its inliers, and the pair with the most
    inliers wins (then the smallest summed inlier angle). The least-squares line through the
    winner's inliers, in the tangent space at ``R_a``, replaces every other rotation; the
    inliers are kept as they are, so a window that agrees with itself comes back unchanged.
    Over a few frames the body rate changes little, so the line is the path to first order.

    Args:
      rotations: ``(n, 3, 3)`` encodings of consecutive frames, ``n >= 2`` (two frames always
        agree with their own line).
      threshold: the angle, in radians, within which a rotation agrees with a line.

    Returns:
      The `Consensus`.
    """
    count = rotations.shape[0]
    pairs = window_pairs(count)
    frames = jnp.arange(count, dtype=rotations.dtype)
    firsts = rotations[pairs[:, 0]]
    proposed = pair_lines(rotations)  # (p, n, 3, 3)
    angles = so3.rotation_angle(jnp.swapaxes(proposed, -1, -2) @ rotations[None])  # (p, n)
    agree = angles < threshold
    counts = jnp.sum(agree, axis=1)
    spread = jnp.sum(jnp.where(agree, angles, 0.0), axis=1)
    best = jnp.argmax(jnp.where(counts == jnp.max(counts), -spread, -jnp.inf))
    inliers, anchor = agree[best], firsts[best]
    # The least-squares line x_j = x_mean + (j - j_mean) slope through the inliers' tangents.
    tangents = so3.log(jnp.swapaxes(anchor, -1, -2)[None] @ rotations)  # (n, 3)
    weights = inliers.astype(rotations.dtype)
    frame_mean = jnp.sum(weights * frames) / jnp.sum(weights)
    tangent_mean = jnp.sum(weights[:, None] * tangents, axis=0) / jnp.sum(weights)
    centred = weights * (frames - frame_mean)
    slope = jnp.sum(centred[:, None] * (tangents - tangent_mean), axis=0) / jnp.sum(centred * (frames - frame_mean))
    line = anchor[None] @ so3.exp(tangent_mean + (frames - frame_mean)[:, None] * slope)
    return Consensus(rotations=jnp.where(inliers[:, None, None], rotations, line), outliers=~inliers)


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
    rolls: int = 1,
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
      rolls: 1, 2 or 4: the cost sums over the frames rolled by ``k`` quarter turns,
        ``k < rolls``, each against the renders of ``R_z(k pi/2) R_j`` (module docstring;
        1: the frames alone). The frames must be square.

    Returns:
      The `StateFit`.
    """
    if int(steps) != steps or steps < 0:
        raise ValueError(f"steps must be a non-negative int, got {steps!r}")
    if rolls not in (1, 2, 4):
        raise ValueError(f"rolls must be 1, 2 or 4 (quarter turns of the frames), got {rolls!r}")
    if rolls > 1 and frames.shape[1] != frames.shape[2]:
        raise ValueError(
            f"rolls={rolls} needs square frames (a quarter turn maps the frame onto itself), got {frames.shape[1:3]}"
        )
    count = frames.shape[0]
    if count < 2:
        raise ValueError(f"the fit needs at least 2 frames (a rotation and a rate), got {count}")
    inertia_tensor = jnp.linalg.inv(inverse_inertia)
    rotation = so3.quaternion_to_rotation(start.q)
    # k quarter turns of the frames (np.rot90 on the image axes, counter-clockwise with row 0
    # at the top) against the renders of R_z(k pi/2) R: (rolls, n, h, w, c), (rolls, 3, 3).
    targets = jnp.stack([jnp.rot90(frames, k, axes=(1, 2)) for k in range(rolls)])
    turns = jnp.round(augment.rotation_about_z(jnp.arange(rolls, dtype=frames.dtype) * (jnp.pi / 2)))  # exact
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
        rotations = (turns[:, None] @ so3.quaternion_to_rotation(path.q)[None]).reshape(-1, 3, 3)
        return (render(rotations) - targets.reshape(-1, *frames.shape[1:])).ravel()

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
