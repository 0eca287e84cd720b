"""Evaluation of a trained model: rollout pixel MSE against reference rows, vmapped.

Protocol (the paper's table, "average pixel MSE over a 30 step unroll"), the same for
every method so that their rows compare: for each trajectory, the scored frames are
``first_scored_frame .. first_scored_frame + horizon - 1`` (frames 9 .. 38 by default).
A method conditions on the frames just before them and on nothing else:

- the Lie-Poisson model on 2 frames, ``first - 2`` and ``first - 1``: ``q_0`` and
  ``pi_0 = J log(R_{first-2}^T R_{first-1}) / dt`` at frame ``first - 2``, rolled out
  ``horizon + 1`` frames; the states of frames ``first ..`` are decoded. With an
  initial state of ``k`` frames (`so3jax.model.ModelSpec.initial_state_frames`) it
  conditions on ``first - k .. first - 1``: the state at ``first - k`` is fitted to
  their encodings (`so3jax.model.initial_state_from_encodings`) and rolled out
  ``horizon + k - 1`` frames; an encoder with a context of ``m`` frames
  (`so3jax.model.ModelSpec.encoder_context`) also reads the ``m - 1`` frames before
  each (`conditioning_frames`). With ``ModelSpec.initial_state_symmetry_check`` those
  encodings are first turned by symmetries of ``J`` to agree with their majority
  (`so3jax.state_fit.agree_by_symmetries`). With ``ModelSpec.initial_state_fit_steps`` the state is
  rolled back to the first of those conditioning frames and fitted to the pixels of all
  of them through the decoder (`so3jax.state_fit`), then rolled out from there;
- the LSTM on 9 frames, ``first - 9 .. first - 1``, then recursively on its own output;
- the Neural ODE on 1 frame, ``first - 1``, integrated ``horizon`` frames;
- reference rows: "repeat last frame" answers frame ``first - 1`` at every scored step,
  "mean training image" the mean frame of the training split, and "autoencoder" the
  reconstruction ``D(E(I_t))`` of each scored frame from the frame itself (a floor for
  any method that decodes through this autoencoder, not a prediction).

Predicted frames are decoded from predicted rotations alone, except under the leaky
decoder (``ModelSpec.unpool_with_ground_truth_indices``), which unpools a predicted
frame with the pooling indices of the ground-truth frame of the same step, as the
paper's public code did. The pixel MSE of one frame is the mean over its pixels and
channels of the squared difference in [0, 1]; a trajectory's figure is the mean over its
scored frames; tables report mean and standard deviation over trajectories, x 1e3.

One function handles one trajectory (`rollout_trajectory`); `evaluate_split` jits its
``jax.vmap`` over chunks of trajectories.
"""

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from so3jax import baselines, dynamics, inertia, model, so3, state_fit

# The paper's conditioning frames per method (appendix "Baselines"; the model needs 2,
# or ModelSpec.initial_state_frames).
CONDITIONING_FRAMES = {"lie_poisson": 2, "lstm": 9, "neural_ode": 1}
MSE_SCALE = 1e3  # the paper's tables multiply pixel MSE by 1e3


def method_frames(dynamics: str, initial_state_frames: int = 2) -> int:
    """Frames a method conditions on, not counting the encoder's context."""
    return initial_state_frames if dynamics == "lie_poisson" else CONDITIONING_FRAMES[dynamics]


def conditioning_frames(spec: model.ModelSpec) -> int:
    """Frames before the first scored one that a model reads: its method's and its encoder's context."""
    return method_frames(spec.dynamics, spec.initial_state_frames) + spec.context_frames


@dataclasses.dataclass(frozen=True)
class Protocol:
    """Which frames condition and which are scored (module docstring).

    Attributes:
      first_scored_frame: index of the first scored frame; at least every method's
        conditioning count.
      horizon: number of scored frames.
    """

    first_scored_frame: int = 9
    horizon: int = 30

    def check(self, num_frames: int, conditioning: int) -> None:
        """Raises ValueError when trajectories or conditioning do not fit the protocol."""
        if self.horizon < 1:
            raise ValueError(f"eval horizon must be at least 1, got {self.horizon}")
        if self.first_scored_frame < conditioning:
            raise ValueError(
                f"eval first_scored_frame ({self.first_scored_frame}) must be at least the {conditioning} conditioning frames"
            )
        if self.first_scored_frame + self.horizon > num_frames:
            raise ValueError(
                f"trajectories of {num_frames} frames are too short to score frames {self.first_scored_frame}.."
                f"{self.first_scored_frame + self.horizon - 1}"
            )

    @property
    def num_frames(self) -> int:
        """Frames of a trajectory the protocol reads."""
        return self.first_scored_frame + self.horizon


class TrajectoryRollout(NamedTuple):
    """One trajectory's evaluation (``F = first_scored_frame``, ``H = horizon``).

    Attributes:
      predictions: ``(H, h, w, 3)`` predicted frames ``F .. F+H-1``.
      reconstructions: ``(H, h, w, 3)`` ``D(E(I_t))`` of the same frames.
      encoded_rotations: ``(F+H-c, 3, 3)`` encodings of frames ``c .. F+H-1``, ``c =
        spec.context_frames`` (0 for the paper's one-frame encoder).
      predicted_rotations: ``(H, 3, 3)`` predicted rotations of frames ``F ..``.
      predicted_momenta: ``(H+k, 3)`` Lie-Poisson rollout momenta of frames
        ``F-k .. F+H-1`` (model units; ``k = spec.initial_state_frames``); zeros for
        the baselines.
      chosen_start: which start the rollout's state was fitted from: 0 the window's own,
        ``i`` the consensus at ``spec.initial_state_consensus_starts[i - 1]``, then the
        pairs' lines (``spec.initial_state_pair_starts`` of them, the best unfitted first).
    """

    predictions: jax.Array
    reconstructions: jax.Array
    encoded_rotations: jax.Array
    predicted_rotations: jax.Array
    predicted_momenta: jax.Array
    chosen_start: jax.Array | int = 0


def rollout_trajectory(spec: model.ModelSpec, variables, frames: jax.Array, protocol: Protocol) -> TrajectoryRollout:
    """Predicts the scored frames of one trajectory from its conditioning frames.

    Args:
      spec: the model spec (its ``dynamics`` picks the method).
      variables: ``{"params", "batch_stats"}`` of a trained state.
      frames: ``(T, h, w, 3)`` float frames in [0, 1], ``T >= protocol.num_frames``.
      protocol: the scored frames.

    Returns:
      The `TrajectoryRollout`.
    """
    first, horizon = protocol.first_scored_frame, protocol.horizon
    frames = frames[: protocol.num_frames]
    params = variables["params"]
    # Encodings of frames c .. F+H-1 (c = spec.context_frames): frame t is encoded[t - c].
    encoded, masks, _ = model.encode_sequence_for_decoding(spec, variables, frames)
    frame_of = lambda t: t - spec.context_frames  # noqa: E731
    k = spec.initial_state_frames
    momenta = jnp.zeros((horizon + k, 3), frames.dtype)
    chosen = jnp.zeros((), jnp.int32)
    if spec.dynamics == "lie_poisson":
        inertia_tensor = inertia.spd_from_params(params["inertia"])
        inverse_inertia = jnp.linalg.inv(inertia_tensor)
        # The fit starts at the first conditioning frame; without it the state is at frame first - k.
        begin = first - conditioning_frames(spec) if spec.initial_state_fit_steps else first - k
        window = encoded[frame_of(first - k) : frame_of(first)]
        if spec.initial_state_symmetry_check:
            window = state_fit.agree_by_symmetries(window, state_fit.inertia_symmetries(inertia_tensor)).rotations
        if spec.initial_state_consensus_angle:
            window = state_fit.replace_by_consensus(window, spec.initial_state_consensus_angle).rotations
        state_from = functools.partial(
            model.initial_state_from_encodings, inertia_tensor=inertia_tensor, frame_dt=spec.frame_dt,
            solver=spec.solver, substeps=spec.rk4_substeps, frames_before=first - k - begin,
        )  # fmt: skip
        fit = functools.partial(
            _fit_to_conditioning_frames, spec, variables, frames[begin:first], inverse_inertia=inverse_inertia
        )
        if spec.initial_state_consensus_starts or spec.initial_state_pair_starts:
            # The window's own start first, then one for each consensus angle, then the pairs'
            # lines that draw the conditioning frames best unfitted; the lowest fitted pixel
            # cost wins. A consensus that replaced no encoding is the window's own start
            # again, and stands aside (so rounding between the fits' lanes cannot pick it).
            consensus = [state_fit.replace_by_consensus(window, a) for a in spec.initial_state_consensus_starts]
            starts = [window, *(c.rotations for c in consensus)]
            distinct = [jnp.asarray(True), *(jnp.any(c.outliers) for c in consensus)]
            if spec.initial_state_pair_starts:
                lines = state_fit.pair_lines(window)
                unfitted = jax.vmap(functools.partial(fit, steps=0))(state_from(lines)).cost
                best = jnp.argsort(jnp.where(jnp.isfinite(unfitted), unfitted, jnp.inf))
                starts += list(lines[best[: spec.initial_state_pair_starts]])
                distinct += [jnp.asarray(True)] * spec.initial_state_pair_starts
            fits = jax.vmap(fit)(state_from(jnp.stack(starts)))
            costs = jnp.where(jnp.stack(distinct) & jnp.isfinite(fits.cost), fits.cost, jnp.inf)
            chosen = jnp.argmin(costs)  # the first of equal costs: the window's own start on a tie
            start = jax.tree.map(lambda x: x[chosen], fits.state)
        else:
            start = state_from(window)
            if spec.initial_state_fit_steps:
                start = fit(start).state
        if spec.initial_state_fit_rolls > 1:
            # The kept start fitted again with the frames' quarter-turn rolls (so3jax/state_fit.py).
            start = fit(start, rolls=spec.initial_state_fit_rolls).state
        states = dynamics.rollout(
            start.q,
            start.pi,
            inverse_inertia,
            spec.frame_dt,
            first + horizon - 1 - begin,
            solver=spec.solver,
            substeps=spec.rk4_substeps,
        )
        predicted = so3.quaternion_to_rotation(states.q[first - begin :])
        momenta = states.pi[first - k - begin :]
    elif spec.dynamics == "lstm":
        conditioning = baselines.latent_from_rotation(
            encoded[frame_of(first - CONDITIONING_FRAMES["lstm"]) : frame_of(first)]
        )
        predicted = baselines.rotation_from_latent(baselines.lstm_rollout(params["lstm"], conditioning, horizon))
    else:
        latents = baselines.neural_ode_rollout(
            params["neural_ode"], baselines.latent_from_rotation(encoded[frame_of(first - 1)]), horizon
        )
        predicted = baselines.rotation_from_latent(latents[1:])
    # Predicted and reconstructed scored frames in one decoder call; under the leaky
    # decoder both unpool with the ground-truth frame's indices (the paper's leak).
    to_decode = jnp.concatenate([predicted, encoded[frame_of(first) :]], axis=0)
    pool_masks = None if masks is None else jax.tree.map(lambda m: jnp.concatenate([m[first:]] * 2), masks)
    decoded, _ = model.decode(spec, variables, to_decode, train=False, pool_masks=pool_masks)
    return TrajectoryRollout(
        predictions=decoded[:horizon],
        reconstructions=decoded[horizon:],
        encoded_rotations=encoded,
        predicted_rotations=predicted,
        predicted_momenta=momenta,
        chosen_start=chosen,
    )


def forward_mode_renderer(spec: model.ModelSpec, variables) -> state_fit.Renderer:
    """The decoder in inference mode as a `so3jax.state_fit.Renderer`, rotations to frames.

    It renders with XLA's own layers (the same mathematics as the fast layers, whose
    custom VJPs have no forward mode, which the pixel fits' Jacobians need).
    """
    plain = dataclasses.replace(spec, conv_impl="xla", pool_impl="xla", conv_chunk_size=0)
    return lambda rotations: model.decode(plain, variables, rotations, train=False)[0]


def _fit_to_conditioning_frames(spec, variables, frames, start, *, inverse_inertia, steps=None, rolls=1):
    """``start``, the state at the first of the conditioning ``frames``, fitted to the
    pixels of all of them (`so3jax.state_fit`) through `forward_mode_renderer`: the
    `so3jax.state_fit.StateFit` (``steps``: default ``spec.initial_state_fit_steps``; 0
    scores ``start`` unfitted; ``rolls``: with the frames' quarter-turn rolls)."""
    return state_fit.fit_initial_state(
        forward_mode_renderer(spec, variables),
        frames, start, inverse_inertia, spec.frame_dt,
        steps=spec.initial_state_fit_steps if steps is None else steps, solver=spec.solver, substeps=spec.rk4_substeps,
        rolls=rolls,
    )  # fmt: skip


def frame_mse(a: jax.Array, b: jax.Array) -> jax.Array:
    """Pixel MSE of each frame: mean over the last three axes ``(h, w, 3)``."""
    return jnp.mean((a - b) ** 2, axis=(-3, -2, -1))


class SplitEvaluation(NamedTuple):
    """`evaluate_split` of ``N`` trajectories (numpy; ``F``, ``H`` as `TrajectoryRollout`).

    Attributes:
      per_step_mse: row name -> ``(N, H)`` pixel MSE of each scored frame; rows
        ``"prediction"`` (the method), ``"repeat_last_frame"``, ``"mean_training_image"``
        and ``"autoencoder"``.
      encoded_rotations: ``(N, F+H-c, 3, 3)``, frames ``c .. F+H-1`` (`TrajectoryRollout`).
      predicted_rotations: ``(N, H, 3, 3)``.
      predicted_momenta: ``(N, H+k, 3)`` (`TrajectoryRollout`).
      chosen_starts: ``(N,)`` each trajectory's `TrajectoryRollout.chosen_start`.
    """

    per_step_mse: dict[str, np.ndarray]
    encoded_rotations: np.ndarray
    predicted_rotations: np.ndarray
    predicted_momenta: np.ndarray
    chosen_starts: np.ndarray | None = None


def split_function(spec: model.ModelSpec, protocol: Protocol):
    """The jitted ``vmap`` of one trajectory's rollout and rows, ``(variables, frames, mean_image)``.

    `evaluate_split` builds one a call; a caller that scores several splits of one run
    passes one to each (``batched``), so that they share one compiled program (the chunks
    have one shape) rather than compile it once a split.
    """
    first, count = protocol.first_scored_frame, protocol.num_frames

    def one(variables, raw_frames, mean_image):
        frames = raw_frames.astype(jnp.float32) / 255.0
        rollout = rollout_trajectory(spec, variables, frames, protocol)
        scored = frames[first:count]
        errors = {
            "prediction": frame_mse(rollout.predictions, scored),
            "repeat_last_frame": frame_mse(frames[first - 1], scored),
            "mean_training_image": frame_mse(mean_image, scored),
            "autoencoder": frame_mse(rollout.reconstructions, scored),
        }
        rotations = rollout.encoded_rotations, rollout.predicted_rotations, rollout.predicted_momenta
        return errors, *rotations, rollout.chosen_start

    return jax.jit(jax.vmap(one, in_axes=(None, 0, None)))


def evaluate_split(
    spec: model.ModelSpec,
    variables,
    images: np.ndarray,
    mean_image: np.ndarray,
    protocol: Protocol,
    *,
    chunk: int = 32,
    description: str = "evaluate",
    show_progress: bool = True,
    batched=None,
) -> SplitEvaluation:
    """`rollout_trajectory` on every trajectory of a split, with the reference rows.

    Args:
      spec: the model spec.
      variables: ``{"params", "batch_stats"}``.
      images: ``(N, T, h, w, 3)`` uint8 frames (a memmap is read chunk by chunk).
      mean_image: ``(h, w, 3)`` mean training frame in [0, 1].
      protocol: the scored frames; checked against ``T`` and the method.
      chunk: trajectories per jitted call; the last chunk is padded, so one compile.
      description: progress-bar label.
      show_progress: draw a progress bar.
      batched: `split_function` of this ``spec`` and ``protocol``, shared between calls
        (default: built for this call).

    Returns:
      The `SplitEvaluation`.
    """
    protocol.check(images.shape[1], conditioning_frames(spec))
    batched = split_function(spec, protocol) if batched is None else batched
    mean_image = jnp.asarray(mean_image, jnp.float32)
    errors, encoded, predicted, momenta, chosen = chunked_map(
        lambda block: batched(variables, block, mean_image), [images[:, : protocol.num_frames]], chunk,
        description=description, show_progress=show_progress,
    )  # fmt: skip
    return SplitEvaluation(
        per_step_mse=errors, encoded_rotations=encoded, predicted_rotations=predicted, predicted_momenta=momenta,
        chosen_starts=chosen,
    )  # fmt: skip


def decoder_mse_at_rotations(
    spec: model.ModelSpec, variables, images: np.ndarray, rotations: np.ndarray, protocol: Protocol, *, chunk: int = 32
) -> np.ndarray:
    """Pixel MSE of the decoder drawing the scored frames from given rotations, ``D(R_t)``.

    With the aligned true rotations (``C R_true B^T``, `so3jax.alignment.align_latent_frame`)
    this is what the decoder draws with the pose exactly right: beside the autoencoder's
    ``D(E(I_t))``, it splits the floor into the decoder's own error and the encoder's.

    Args:
      spec: the model spec; a decoder that max-unpools with the encoder's indices has no
        image of a rotation alone, and is refused.
      variables: ``{"params", "batch_stats"}``.
      images: ``(N, T, h, w, 3)`` uint8 frames.
      rotations: ``(N, H, 3, 3)``, one for each scored frame ``first .. first + H - 1``.
      protocol: the scored frames.
      chunk: trajectories per jitted call; the last chunk is padded, so one compile.

    Returns:
      ``(N, H)`` per-frame pixel MSE.
    """
    if spec.unpool_with_ground_truth_indices:
        raise ValueError(
            "a decoder that max-unpools with the encoder's pooling indices draws no frame from a rotation alone"
        )
    first, count = protocol.first_scored_frame, protocol.num_frames
    if rotations.shape != (images.shape[0], protocol.horizon, 3, 3):
        raise ValueError(
            f"rotations must be (N, {protocol.horizon}, 3, 3) for {images.shape[0]} trajectories, got {rotations.shape}"
        )

    def one(variables, raw_frames, trajectory_rotations):
        decoded, _ = model.decode(spec, variables, trajectory_rotations, train=False)
        return frame_mse(decoded, raw_frames[first:count].astype(jnp.float32) / 255.0)

    batched = jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))
    return chunked_map(
        functools.partial(batched, variables), [images[:, :count], np.asarray(rotations, np.float32)], chunk
    )


def chunked_map(batched, arrays, chunk: int, *, description: str = "", show_progress: bool = False):
    """``batched`` over chunks of ``chunk`` rows of each of ``arrays``, one compile.

    Args:
      batched: a jitted function of one block of each array, ``(chunk, ...)``, returning
        a pytree of arrays with a leading axis of ``chunk`` rows, each row depending on
        its own rows of the blocks alone (a ``jax.vmap``).
      arrays: arrays with the same leading size ``N`` (a memmap is read chunk by chunk).
      chunk: rows a call; the last chunk is padded to it by repeating its last row.
      description: progress-bar label.
      show_progress: draw a progress bar.

    Returns:
      The pytree of numpy arrays of ``N`` rows, the padding cut off.
    """
    outputs = []
    for begin in tqdm(range(0, len(arrays[0]), chunk), desc=description, unit="chunk", disable=not show_progress):
        blocks = [np.asarray(array[begin : begin + chunk]) for array in arrays]
        size = len(blocks[0])
        blocks = [np.concatenate([block, np.repeat(block[-1:], chunk - size, axis=0)]) for block in blocks]
        outputs.append(jax.tree.map(lambda x, size=size: np.asarray(x)[:size], batched(*blocks)))
    return jax.tree.map(lambda *xs: np.concatenate(xs), *outputs)


def summarise(per_step_mse: np.ndarray) -> dict:
    """Mean and spread of an ``(N, H)`` per-step MSE, x `MSE_SCALE` as the paper's tables.

    Returns:
      ``mean`` (over trajectories of each trajectory's mean over scored steps), ``std``
      (over trajectories of that mean), ``per_step_mean`` and ``per_step_std`` (``H``
      lists over trajectories), ``per_trajectory`` (each trajectory's mean, in split
      order, so two runs on one split can be compared trajectory by trajectory) and
      ``num_trajectories``.
    """
    scaled = np.asarray(per_step_mse, np.float64) * MSE_SCALE
    per_trajectory = scaled.mean(axis=1)
    return {
        "mean": float(per_trajectory.mean()),
        "std": float(per_trajectory.std()),
        "per_step_mean": scaled.mean(axis=0).tolist(),
        "per_step_std": scaled.std(axis=0).tolist(),
        "per_trajectory": per_trajectory.tolist(),
        "num_trajectories": int(scaled.shape[0]),
    }


def _trajectory_reconstruction_mse(spec: model.ModelSpec, variables, frames: jax.Array) -> jax.Array:
    """Per-frame MSE of ``D(E(I_t))`` for one trajectory ``(T, H, W, 3)`` in [0, 1].

    Frames ``spec.context_frames ..``: the ones before have no encoder context.
    """
    rotations, masks, _ = model.encode_sequence_for_decoding(spec, variables, frames)
    decoded, _ = model.decode(spec, variables, rotations, train=False, pool_masks=masks)
    return frame_mse(decoded, frames[spec.context_frames :])


def reconstruction_report(
    spec: model.ModelSpec, variables, images: np.ndarray, mean_image: np.ndarray, *, chunk: int = 16
) -> dict:
    """Autoencoder MSE of every frame of a split, next to the mean-image MSE.

    Args:
      spec: the model spec.
      variables: ``{"params", "batch_stats"}`` of a trained state.
      images: ``(N, T, H, W, 3)`` uint8 frames of the split.
      mean_image: ``(H, W, 3)`` float mean training frame in [0, 1].
      chunk: trajectories per jitted call (bounds memory).

    Returns:
      ``{"reconstruction_mse", "reconstruction_mse_std", "mean_image_mse", "num_frames"}``;
      means over frames, the std over trajectories of their mean.
    """
    batched = jax.jit(jax.vmap(lambda frames: _trajectory_reconstruction_mse(spec, variables, frames)))
    per_trajectory, baseline = [], []
    for begin in range(0, len(images), chunk):
        frames = jnp.asarray(images[begin : begin + chunk], jnp.float32) / 255.0
        per_trajectory.append(np.asarray(batched(frames)).mean(axis=-1))
        baseline.append(np.asarray(jnp.mean((frames - mean_image) ** 2, axis=(-4, -3, -2, -1))))
    per_trajectory, baseline = np.concatenate(per_trajectory), np.concatenate(baseline)
    return {
        "reconstruction_mse": float(per_trajectory.mean()),
        "reconstruction_mse_std": float(per_trajectory.std()),
        "mean_image_mse": float(baseline.mean()),
        "num_frames": int(images.shape[0] * (images.shape[1] - spec.context_frames)),
    }


def mean_training_image(images: np.ndarray, *, chunk: int = 64) -> np.ndarray:
    """The mean frame ``(H, W, 3)`` in [0, 1] of ``(N, T, H, W, 3)`` uint8 images."""
    total = np.zeros(images.shape[2:], np.float64)
    for begin in range(0, len(images), chunk):
        total += np.asarray(images[begin : begin + chunk], np.float64).sum(axis=(0, 1))
    return (total / (images.shape[0] * images.shape[1]) / 255.0).astype(np.float32)
