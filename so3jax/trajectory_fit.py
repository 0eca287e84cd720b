"""Rigid-body trajectories and one inertia tensor fitted to noisy orientation sequences.

Given orientations ``R_obs[n, t]`` of ``N`` trajectories (e.g. `so3jax.pose_search`'s
grid poses, up to 0.1-0.2 rad off and with a few outliers), find for every trajectory
an initial orientation and body rate, and one ``J`` shared by all, whose Lie-Poisson
rollouts (`so3jax.dynamics.rollout`, time in frames) match them::

    R_fit[n, 0] = R_obs[n, 0] exp(hat(delta_n)),   pi_n = J omega_n,
    (R_fit[n, t], .) = rollout(R_fit[n, 0], pi_n, J^-1),
    loss = mean_{n,t} rho(|R_fit[n, t] - R_obs[n, t]|_F^2 / 2),   rho(d) = c^2 log(1 + d / c^2)

``|R_a - R_b|_F^2 / 2 = 2 (1 - cos theta)`` is the squared angle for small angles; the
Cauchy ``rho`` keeps a frame the search got wrong from pulling the fit. ``J`` is
normalised to unit trace: Euler's equation for ``Omega`` is unchanged by ``J -> c J``,
so only the normalised moments and the axes are identifiable (BUILD_NOTES.md, "The paper's errata").

Six numbers a trajectory and five for ``J`` explain a hundred frames, so the fitted
rotations are the observed ones with the grid's quantisation and the search's outliers
averaged out, and they obey Euler's equations by construction. The fit starts on the first
frames of each trajectory and extends the window, so the rates are right before the
inertia has to explain how they change. The loss over ``J`` has local minima (a fit from
an isotropic start can settle on moments 20 % and axes 80 degrees off while the poses it
fits are 0.2 rad from the truth), so ``J`` is fitted from several starts at once (the
isotropic one and random unit-trace tensors, vectorised) and the start with the lowest
full-length loss is kept.
"""

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from so3jax import dynamics, inertia, so3


class TrajectoryParams(NamedTuple):
    """Free parameters of the fit (module docstring).

    Attributes:
      delta: ``(N, 3)`` rotation vector of each trajectory's first orientation,
        relative to its first observed one.
      omega: ``(N, 3)`` each trajectory's body rate at frame 0, radians a frame.
      inertia: ``(6,)`` `so3jax.inertia.spd_from_params` parameters of ``J`` before
        the trace is normalised.
    """

    delta: jax.Array
    omega: jax.Array
    inertia: jax.Array


@dataclasses.dataclass(frozen=True)
class FitSpec:
    """Optimisation settings of `fit_trajectories`.

    Attributes:
      windows: frames fitted in each stage (the last is clipped to the trajectories'
        length); each stage runs ``steps_per_window`` Adam steps.
      steps_per_window: Adam steps a stage.
      learning_rate: Adam's step size.
      robust_scale: ``c`` of the Cauchy loss, radians.
      fit_inertia: learn ``J`` (else it stays at ``initial_inertia``).
      inertia_starts: starts of ``J`` fitted side by side when ``fit_inertia``: the
        given (or isotropic) one and ``inertia_starts - 1`` random ones
        (`random_inertia_starts`); the lowest final loss wins.
      seed: seed of the random starts.
    """

    windows: tuple[int, ...] = (8, 14, 20, 30, 50, 70, 100)
    steps_per_window: int = 300
    learning_rate: float = 1e-2
    robust_scale: float = 0.2
    fit_inertia: bool = True
    inertia_starts: int = 4
    seed: int = 0


def inertia_of(params: TrajectoryParams) -> jax.Array:
    """``J`` with unit trace."""
    matrix = inertia.spd_from_params(params.inertia)
    return matrix / jnp.trace(matrix)


def rollout_rotations(
    first_observed: jax.Array, delta: jax.Array, omega: jax.Array, inertia_tensor: jax.Array, num_frames: int
) -> jax.Array:
    """``(num_frames, 3, 3)`` rotations of one fitted trajectory (time in frames).

    Args:
      first_observed: ``(3, 3)`` the trajectory's first observed orientation.
      delta: ``(3,)`` correction of the first orientation.
      omega: ``(3,)`` body rate at frame 0, radians a frame.
      inertia_tensor: ``(3, 3)`` ``J``.
      num_frames: frames to produce (the first included).
    """
    start = first_observed @ so3.exp(delta)
    states = dynamics.rollout(
        so3.rotation_to_quaternion(start), inertia_tensor @ omega, jnp.linalg.inv(inertia_tensor), 1.0, num_frames - 1
    )
    return so3.quaternion_to_rotation(states.q)


def fit_loss(
    params: TrajectoryParams, observed: jax.Array, num_frames: int | jax.Array, robust_scale: float
) -> jax.Array:
    """The robust mean misfit of the first ``num_frames`` frames (module docstring).

    Args:
      params: the fit's parameters.
      observed: ``(N, T, 3, 3)`` observed orientations.
      num_frames: frames of each trajectory compared (may be traced: one compiled
        function serves every window).
      robust_scale: ``c``, radians.
    """
    inertia_tensor = inertia_of(params)
    length = observed.shape[1]
    fitted = jax.vmap(lambda r, d, w: rollout_rotations(r, d, w, inertia_tensor, length))(
        observed[:, 0], params.delta, params.omega
    )
    squared = 0.5 * jnp.sum((fitted - observed) ** 2, axis=(-2, -1))
    scale = robust_scale**2
    weights = (jnp.arange(length) < num_frames).astype(squared.dtype)
    return jnp.sum(weights * scale * jnp.log1p(squared / scale)) / (squared.shape[0] * jnp.sum(weights))


def initial_params(
    observed: np.ndarray, initial_inertia: np.ndarray | None = None, *, lag: int = 3
) -> TrajectoryParams:
    """A start: the first observed pose, the mean rate over the first ``lag`` frames, isotropic ``J``.

    Args:
      observed: ``(N, T, 3, 3)`` observed orientations.
      initial_inertia: ``(3, 3)`` starting ``J`` (default: isotropic).
      lag: frames over which the initial rate is averaged.
    """
    observed = jnp.asarray(observed, jnp.float32)
    lag = min(lag, observed.shape[1] - 1)
    omega = so3.log(jnp.swapaxes(observed[:, 0], -1, -2) @ observed[:, lag]) / lag
    start = np.eye(3) if initial_inertia is None else np.asarray(initial_inertia, np.float64)
    return TrajectoryParams(
        delta=jnp.zeros_like(omega), omega=omega, inertia=inertia.params_from_spd(jnp.asarray(start, jnp.float32))
    )


def random_inertia_starts(count: int, *, seed: int = 0) -> np.ndarray:
    """``(count, 3, 3)`` random physical unit-trace ``J``: random axes, moments away from degenerate.

    The moments are Dirichlet(2, 2, 2) draws raised to at least 0.05 and cut to the
    triangle inequality (the largest at most the sum of the other two), then renormalised.

    Args:
      count: how many.
      seed: numpy seed.
    """
    rng = np.random.default_rng(seed)
    starts = []
    for _ in range(count):
        moments = np.maximum(rng.dirichlet([2.0, 2.0, 2.0]), 0.05)
        moments = np.sort(moments)
        moments[2] = min(moments[2], moments[0] + moments[1])
        moments /= moments.sum()
        axes, upper = np.linalg.qr(rng.normal(size=(3, 3)))
        axes = axes * np.sign(np.diag(upper))
        starts.append((axes * moments) @ axes.T)
    return np.asarray(starts).reshape(count, 3, 3)


class TrajectoryFit(NamedTuple):
    """The result of `fit_trajectories`.

    Attributes:
      params: the fitted parameters.
      inertia: ``(3, 3)`` fitted ``J`` (unit trace), float64.
      rotations: ``(N, T, 3, 3)`` the fitted trajectories.
      angular_velocity: ``(N, T, 3)`` their body rates, radians a frame.
      residual_rad: ``(N, T)`` angle between fitted and observed orientations.
      start_losses: ``(S,)`` final full-length loss of each ``J`` start (the kept one is
        the smallest).
    """

    params: TrajectoryParams
    inertia: np.ndarray
    rotations: np.ndarray
    angular_velocity: np.ndarray
    residual_rad: np.ndarray
    start_losses: np.ndarray


def fit_trajectories(
    observed: np.ndarray,
    spec: FitSpec = FitSpec(),
    *,
    params: TrajectoryParams | None = None,
    show_progress: bool = False,
) -> TrajectoryFit:
    """Fits rigid-body rollouts and one ``J`` to ``(N, T, 3, 3)`` orientations (module docstring).

    Args:
      observed: observed orientations.
      spec: optimisation settings.
      params: a start (default `initial_params`).
      show_progress: progress bar over stages.

    Returns:
      The `TrajectoryFit`.
    """
    observed = jnp.asarray(observed, jnp.float32)
    num_frames = observed.shape[1]
    params = initial_params(observed) if params is None else params
    optimizer = optax.adam(spec.learning_rate)
    windows = sorted({min(w, num_frames) for w in spec.windows})
    starts = [params]
    if spec.fit_inertia and spec.inertia_starts > 1:
        for matrix in random_inertia_starts(spec.inertia_starts - 1, seed=spec.seed):
            starts.append(params._replace(inertia=inertia.params_from_spd(jnp.asarray(matrix, jnp.float32))))
    stacked = jax.tree.map(lambda *leaves: jnp.stack(leaves), *starts)

    def loss(p, window):
        if not spec.fit_inertia:
            p = p._replace(inertia=jax.lax.stop_gradient(p.inertia))
        return fit_loss(p, observed, window, spec.robust_scale)

    def run_one(p, window):
        def step(carry, _):
            p, state = carry
            value, grads = jax.value_and_grad(loss)(p, window)
            updates, state = optimizer.update(grads, state, p)
            return (optax.apply_updates(p, updates), state), value

        (p, _), _ = jax.lax.scan(step, (p, optimizer.init(p)), None, length=spec.steps_per_window)
        return p

    run = jax.jit(jax.vmap(run_one, in_axes=(0, None)))
    for window in tqdm(windows, desc="trajectory fit", unit="stage", disable=not show_progress):
        stacked = jax.block_until_ready(run(stacked, jnp.asarray(window)))  # so the bar shows the work
    start_losses = np.asarray(jax.jit(jax.vmap(lambda p: loss(p, num_frames)))(stacked))
    best = int(np.nanargmin(start_losses))
    params = jax.tree.map(lambda leaf: leaf[best], stacked)
    inertia_tensor = inertia_of(params)

    @jax.jit
    def summarise(params):
        fitted = jax.vmap(lambda r, d, w: rollout_rotations(r, d, w, inertia_of(params), num_frames))(
            observed[:, 0], params.delta, params.omega
        )
        rates = so3.log(jnp.swapaxes(fitted[:, :-1], -1, -2) @ fitted[:, 1:])
        return fitted, rates, so3.rotation_angle(jnp.swapaxes(fitted, -1, -2) @ observed)

    fitted, rates, residual = summarise(params)
    return TrajectoryFit(
        params=params,
        inertia=np.asarray(inertia_tensor, np.float64),
        rotations=np.asarray(fitted),
        angular_velocity=np.asarray(jnp.concatenate([rates, rates[:, -1:]], axis=1)),
        residual_rad=np.asarray(residual),
        start_losses=start_losses,
    )
