"""Finding every frame's orientation from pixels: hard EM between a splat body and a pose grid.

Nothing here sees a ground-truth rotation. Given the frames of a few trajectories and
the camera, it alternates (as ab initio cryo-EM reconstruction does):

* **E-step**: render the current body (`so3jax.splats`) at every rotation of an SO(3)
  grid (`so3jax.so3_grid`) at reduced resolution, score every frame against every
  template by pixel MSE (one matmul), and choose each trajectory's poses as the
  minimum-cost path over the grid (`viterbi_path`)::

      cost(path) = sum_t data_weight * MSE(I_t, template_{g_t})
                   + smoothness_weight * sum_t angle(g_{t-1}, g_t)^2

  with transitions only to each point's nearest grid neighbours. Single frames cannot
  tell a face from its opposite while the body is still a blur; the trajectory can,
  because consecutive frames of a free rigid body are a smooth path on SO(3).
* **M-step**: a few Adam steps on the splats with the assigned poses, at full resolution.

A free decoder (any function of the pose) would fit whatever poses it is given; one
rigid body cannot, which is why the EM moves toward the true poses (BUILD_NOTES.md,
"Learning: pose discovery"). The poses found are defined up to a constant body-side
rotation (the body's frame is the splats' frame) and are quantised to the grid;
`so3jax.trajectory_fit` smooths them into rigid-body trajectories.
"""

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from so3jax import so3_grid, splats, trajectory_fit


@dataclasses.dataclass(frozen=True)
class SearchSpec:
    """The EM's sizes and weights (defaults: measured on the uniform prism and nu cube).

    Attributes:
      grid_size: rotations of the super-Fibonacci grid.
      num_neighbours: transitions a grid point allows in the path (itself included).
      num_splats: splats of the body.
      search_downsample: the E-step scores frames downsampled by this factor.
      data_weight: weight of the template MSE in the path cost.
      smoothness_weight: weight of the squared transition angle in the path cost.
      rounds: EM rounds.
      m_steps: Adam steps of the M-step each round.
      m_batch: frames a step of the M-step.
      learning_rate: Adam's step size on the splats.
      init_extent: half side of the cube the initial splat means are drawn from.
      init_size: the splats' initial sigma.
      restarts: independent starts (random clouds) run for ``restart_rounds`` rounds
        each; the one whose body fits the frames best at its assigned poses (pixel MSE,
        `assignment_mse`) goes on for the remaining rounds. EM from a random cloud
        sometimes settles with every pose ~0.4 rad off; the fit tells which start did not.
      restart_rounds: rounds each start runs before the choice.
    """

    grid_size: int = 4608
    num_neighbours: int = 32
    num_splats: int = 128
    search_downsample: int = 2
    data_weight: float = 1e3
    smoothness_weight: float = 20.0
    rounds: int = 14
    m_steps: int = 60
    m_batch: int = 32
    learning_rate: float = 1e-2
    init_extent: float = 0.5
    init_size: float = 0.12
    restarts: int = 1
    restart_rounds: int = 6


def template_costs(frames: jax.Array, templates: jax.Array) -> jax.Array:
    """Pixel MSE of every frame against every template, as one matmul.

    Args:
      frames: ``(n, P)`` flattened frames.
      templates: ``(G, P)`` flattened templates.

    Returns:
      ``(n, G)`` mean squared differences.
    """
    cross = frames @ templates.T
    squared = jnp.sum(frames**2, axis=-1)[:, None] + jnp.sum(templates**2, axis=-1)[None, :] - 2.0 * cross
    return jnp.maximum(squared, 0.0) / frames.shape[-1]


def viterbi_path(costs: jax.Array, neighbours: jax.Array, transition_costs: jax.Array) -> jax.Array:
    """The minimum-cost path through a graph of states, one state a time step.

    ``cost(path) = sum_t costs[t, s_t] + sum_{t>0} c(s_{t-1} -> s_t)`` where ``s_t`` must be
    one of ``neighbours[s_{t-1}]``... precisely: state ``s`` at ``t`` may follow any state
    in ``neighbours[s]`` at ``t - 1``, at cost ``transition_costs[s, j]`` for the ``j``-th.

    Args:
      costs: ``(T, S)`` per-step state costs.
      neighbours: ``(S, k)`` int predecessors allowed for each state.
      transition_costs: ``(S, k)`` their costs.

    Returns:
      ``(T,)`` int32 states of a minimum-cost path.
    """

    def forward(total, step_costs):
        candidates = total[neighbours] + transition_costs
        best = jnp.argmin(candidates, axis=-1)
        pointer = jnp.take_along_axis(neighbours, best[:, None], axis=-1)[:, 0]
        return step_costs + jnp.take_along_axis(candidates, best[:, None], axis=-1)[:, 0], pointer

    total, pointers = jax.lax.scan(forward, costs[0], costs[1:])
    last = jnp.argmin(total).astype(jnp.int32)

    def backward(state, pointer_row):
        previous = pointer_row[state].astype(jnp.int32)
        return previous, state

    first, states = jax.lax.scan(backward, last, pointers, reverse=True)
    return jnp.concatenate([first[None], states])


class PoseSearchResult(NamedTuple):
    """What `discover_poses` found.

    Attributes:
      body: the fitted `so3jax.splats.SplatBody`.
      grid_indices: ``(N, T)`` the grid point of each frame.
      rotations: ``(N, T, 3, 3)`` float32 the grid rotations of each frame.
      fit_mse: ``(rounds,)`` the M-step's last-batch MSE of each round.
    """

    body: splats.SplatBody
    grid_indices: np.ndarray
    rotations: np.ndarray
    fit_mse: np.ndarray


def body_loss(body: splats.SplatBody, frames: jax.Array, rotations: jax.Array, camera: splats.Camera) -> jax.Array:
    """Mean pixel MSE of the body rendered at ``rotations`` against ``frames`` ``(n, H, W, 3)``."""
    rendered = jax.vmap(lambda r: splats.render(body, r, camera, frames.shape[1]))(rotations)
    return jnp.mean((rendered - frames) ** 2)


class PoseSearch:
    """The jitted pieces of the EM for one camera, frame size and `SearchSpec`.

    Args:
      spec: sizes and weights.
      camera: the datasets' camera.
      image_size: side of the frames.
    """

    def __init__(self, spec: SearchSpec, camera: splats.Camera, image_size: int):
        if image_size % spec.search_downsample:
            raise ValueError(f"search_downsample {spec.search_downsample} must divide the frames' size {image_size}")
        self.spec, self.camera, self.image_size = spec, camera, image_size
        self.grid = so3_grid.rotation_grid(spec.grid_size, spec.num_neighbours)
        self.grid_rotations = jnp.asarray(self.grid.rotations, jnp.float32)
        self.neighbours = jnp.asarray(self.grid.neighbours, jnp.int32)
        self.transition_costs = jnp.asarray(spec.smoothness_weight * self.grid.neighbour_angles**2, jnp.float32)
        self.optimizer = optax.adam(spec.learning_rate)
        small = image_size // spec.search_downsample

        def templates(body):
            images = splats.render_many(body, self.grid_rotations, camera, small)
            return images.reshape(images.shape[0], -1)

        def paths(small_frames, flat_templates):
            # small_frames: (n, T, P). One trajectory's costs, then its path.
            def one(trajectory):
                costs = spec.data_weight * template_costs(trajectory, flat_templates)
                return viterbi_path(costs, self.neighbours, self.transition_costs)

            return jax.lax.map(one, small_frames)

        def m_step(body, opt_state, frames, rotations, key):
            def step(carry, step_key):
                body, opt_state = carry
                index = jax.random.choice(
                    step_key, frames.shape[0], (min(spec.m_batch, frames.shape[0]),), replace=False
                )
                loss, grads = jax.value_and_grad(body_loss)(body, frames[index], rotations[index], camera)
                updates, opt_state = self.optimizer.update(grads, opt_state, body)
                return (optax.apply_updates(body, updates), opt_state), loss

            (body, opt_state), losses = jax.lax.scan(step, (body, opt_state), jax.random.split(key, spec.m_steps))
            return body, opt_state, losses[-1]

        self.templates = jax.jit(templates)
        self.paths = jax.jit(paths)
        self.m_step = jax.jit(m_step)

    def assign(self, body: splats.SplatBody, frames: jax.Array, *, templates: jax.Array | None = None) -> jax.Array:
        """The E-step: the grid path of every trajectory of ``(N, T, H, W, 3)`` frames.

        Args:
          body: the splat body.
          frames: the trajectories' frames.
          templates: ``self.templates(body)`` when the caller already rendered them (one
            body, many blocks of trajectories).

        Returns:
          ``(N, T)`` int32 grid indices.
        """
        small = splats.downsample(frames, self.spec.search_downsample)
        templates = self.templates(body) if templates is None else templates
        return self.paths(small.reshape(*small.shape[:2], -1), templates)


def assignment_mse(search: PoseSearch, body: splats.SplatBody, frames: jax.Array, stride: int) -> float:
    """Full-resolution pixel MSE of every ``stride``-th frame against the body at its E-step pose.

    Args:
      search: the jitted EM pieces.
      body: the splat body.
      frames: ``(N, T, H, W, 3)`` all frames (the E-step needs whole trajectories).
      stride: score frames ``0, stride, 2 stride, ...`` of the flattened ``frames``.
    """
    flat = frames.reshape(-1, *frames.shape[2:])[::stride]
    rotations = search.grid_rotations[search.assign(body, frames).reshape(-1)][::stride]
    return float(body_loss(body, flat, rotations, search.camera))


def discover_poses(
    frames: np.ndarray,
    camera: splats.Camera,
    spec: SearchSpec,
    *,
    key: jax.Array,
    monitor: Callable[[int, np.ndarray], None] | None = None,
    show_progress: bool = True,
    log: Callable[[str], None] | None = None,
) -> PoseSearchResult:
    """Hard EM from a random splat cloud (module docstring).

    Args:
      frames: ``(N, T, H, W, 3)`` float frames in [0, 1] of ``N`` trajectories.
      camera: the datasets' camera.
      spec: sizes and weights.
      key: PRNG key (the initial cloud and the M-step batches).
      monitor: called after every E-step with the round and the ``(N, T, 3, 3)``
        rotations assigned, e.g. to log a diagnostic; it cannot change the search.
      show_progress: progress bar over rounds.
      log: called with one line per restart (its score).

    Returns:
      The `PoseSearchResult`.
    """
    frames = jnp.asarray(frames, jnp.float32)
    num_trajectories, num_frames = frames.shape[:2]
    search = PoseSearch(spec, camera, frames.shape[2])
    flat_frames = frames.reshape(-1, *frames.shape[2:])
    stride = max(1, len(flat_frames) // 256)

    def run_rounds(body, opt_state, rounds, loop_key, fit, first_round):
        for offset in range(rounds):
            round_index = first_round + offset
            indices = search.assign(body, frames)
            rotations = search.grid_rotations[indices.reshape(-1)]
            if monitor is not None:
                monitor(round_index, np.asarray(rotations).reshape(num_trajectories, num_frames, 3, 3))
            body, opt_state, loss = search.m_step(
                body, opt_state, flat_frames, rotations, jax.random.fold_in(loop_key, round_index)
            )
            fit.append(float(loss))
            progress.update(1)
        return body, opt_state

    restarts = max(1, spec.restarts)
    probe = min(spec.restart_rounds, spec.rounds) if restarts > 1 else 0
    progress = tqdm(
        total=restarts * probe + spec.rounds - probe, desc="pose search", unit="round", disable=not show_progress
    )
    starts = []
    for restart in range(restarts):
        init_key, loop_key = jax.random.split(jax.random.fold_in(key, restart) if restarts > 1 else key)
        body = splats.init_splat_body(spec.num_splats, key=init_key, extent=spec.init_extent, size=spec.init_size)
        opt_state, fit = search.optimizer.init(body), []
        body, opt_state = run_rounds(body, opt_state, probe, loop_key, fit, 0)
        score = assignment_mse(search, body, frames, stride) if restarts > 1 else 0.0
        if log is not None and restarts > 1:
            log(f"pose search: start {restart} fits the frames at its poses to MSE {score:.5f} after {probe} rounds")
        starts.append((score, restart, body, opt_state, loop_key, fit))
    _, _, body, opt_state, loop_key, fit = min(starts, key=lambda start: (start[0], start[1]))
    body, opt_state = run_rounds(body, opt_state, spec.rounds - probe, loop_key, fit, probe)
    progress.close()
    indices = np.asarray(search.assign(body, frames))
    return PoseSearchResult(
        body=jax.tree.map(np.asarray, body),
        grid_indices=indices,
        rotations=np.asarray(search.grid.rotations[indices], np.float32),
        fit_mse=np.asarray(fit),
    )


class RefinedTrajectories(NamedTuple):
    """What `refine_trajectories` returns.

    Attributes:
      body: the refined splat body.
      params: the refined `so3jax.trajectory_fit.TrajectoryParams`.
      inertia: ``(3, 3)`` float64 ``J`` (unit trace).
      rotations: ``(N, T, 3, 3)`` float32 the refined rollouts.
      fit_mse: mean pixel MSE of the last 50 steps' batches.
    """

    body: splats.SplatBody
    params: trajectory_fit.TrajectoryParams
    inertia: np.ndarray
    rotations: np.ndarray
    fit_mse: float


def refine_trajectories(
    body: splats.SplatBody,
    params: trajectory_fit.TrajectoryParams,
    first_observed: np.ndarray,
    frames: np.ndarray,
    camera: splats.Camera,
    *,
    steps: int,
    batch: int,
    learning_rate: float,
    body_learning_rate: float,
    key: jax.Array,
    fit_inertia: bool = True,
    fit_body: bool = True,
    show_progress: bool = True,
) -> RefinedTrajectories:
    """Rigid-body trajectories, ``J`` and the body fitted together to the pixels.

    Each frame is rendered at its trajectory's rollout
    (`so3jax.trajectory_fit.rollout_rotations`), so every pose obeys Euler's equations
    with the one ``J``; the loss is the pixel MSE of a random batch of frames a step.
    Starting from `so3jax.trajectory_fit.fit_trajectories` (grid poses, 0.1 rad off),
    this removes what the grid's quantisation and the fit's robust loss left.

    Args:
      body: the splat body.
      params: the trajectory fit's parameters.
      first_observed: ``(N, 3, 3)`` the first observed pose of each trajectory (the
        reference of ``params.delta``).
      frames: ``(N, T, H, W, 3)`` float frames in [0, 1].
      camera: the camera.
      steps: Adam steps.
      batch: frames a step.
      learning_rate: step size on the trajectories' parameters and ``J``.
      body_learning_rate: step size on the splats.
      key: PRNG key of the batches.
      fit_inertia: learn ``J`` (else held).
      fit_body: learn the splats (else held).
      show_progress: progress bar.

    Returns:
      The `RefinedTrajectories`.
    """
    frames = jnp.asarray(frames, jnp.float32)
    num_trajectories, num_frames = frames.shape[:2]
    flat_frames = frames.reshape(-1, *frames.shape[2:])
    first_observed = jnp.asarray(first_observed, jnp.float32)

    def rollouts(trajectory_params):
        inertia_tensor = trajectory_fit.inertia_of(trajectory_params)
        return jax.vmap(lambda r, d, w: trajectory_fit.rollout_rotations(r, d, w, inertia_tensor, num_frames))(
            first_observed, trajectory_params.delta, trajectory_params.omega
        )

    def loss(variables, step_key):
        trajectory_params, splat_body = variables
        if not fit_inertia:
            trajectory_params = trajectory_params._replace(inertia=jax.lax.stop_gradient(trajectory_params.inertia))
        if not fit_body:
            splat_body = jax.lax.stop_gradient(splat_body)
        index = jax.random.choice(
            step_key, num_trajectories * num_frames, (min(batch, num_trajectories * num_frames),), replace=False
        )
        rotations = rollouts(trajectory_params).reshape(-1, 3, 3)[index]
        return body_loss(splat_body, flat_frames[index], rotations, camera)

    optimizer = optax.multi_transform(
        {"trajectories": optax.adam(learning_rate), "body": optax.adam(body_learning_rate)}, ("trajectories", "body")
    )
    chunk = 50

    @jax.jit
    def run(variables, opt_state, chunk_key):
        def step(carry, step_key):
            variables, opt_state = carry
            value, grads = jax.value_and_grad(loss)(variables, step_key)
            updates, opt_state = optimizer.update(grads, opt_state, variables)
            return (optax.apply_updates(variables, updates), opt_state), value

        (variables, opt_state), values = jax.lax.scan(step, (variables, opt_state), jax.random.split(chunk_key, chunk))
        return variables, opt_state, jnp.mean(values)

    variables = (params, body)
    opt_state = optimizer.init(variables)
    value = jnp.nan
    for index in tqdm(range(-(-steps // chunk)), desc="refine", unit=f"{chunk} steps", disable=not show_progress):
        variables, opt_state, value = run(variables, opt_state, jax.random.fold_in(key, index))
    params, body = variables
    return RefinedTrajectories(
        body=jax.tree.map(np.asarray, body),
        params=params,
        inertia=np.asarray(trajectory_fit.inertia_of(params), np.float64),
        rotations=np.asarray(jax.jit(rollouts)(params)),
        fit_mse=float(value),
    )
