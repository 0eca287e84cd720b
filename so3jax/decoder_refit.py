"""The decoder alone after the fine-tuning: the reconstruction loss at the encoder's own rotations.

The fine-tuning trains the decoder on the paper's five losses, where a decoded frame is
one of three things (an encoder round trip, a one-step and a longer rollout), each with
its own error in the rotation, and `so3jax.pose_init` trained it before on the fitted
labels. At evaluation the autoencoder floor (every frame decoded at its own encoding) is
what the decoder does at the encoder's rotations alone. This stage fits it there: the
encoder (inference mode) encodes every training frame once, and the decoder alone
minimises ``mean (D(E(I)) - I)^2`` over random frames, Adam from ``learning_rate`` on a
cosine decay to 1 % of it. The encoder and ``J`` are left as they are, so the latent and
the dynamics the fine-tuning found stay the same; only what is drawn at a rotation moves.

The stage works on host variables and a cache directory: ``encodings.npz`` (the
encodings), ``state.msgpack`` (the decoder, its statistics, Adam's state and the next
step, every ``checkpoint_every`` steps) and ``report.json`` (the settings it depends on,
and when finished the figures and ``decoder.msgpack``'s fingerprint). Every write is
atomic; a rerun continues from the last saved step to the same result as one without a
break, and a changed setting or a changed start (another fine-tuned checkpoint) starts
the stage afresh, but for more rigid-body rounds after a finished refit (below): those
continue from its decoder, to the result of a run that had them from the start. `apply`
puts a finished refit's decoder onto the variables of the checkpoint it started from, and
onto no other.

**Rigid-body rounds.** A decoder fitted at the encoder's rotations learns the encoder's
systematic errors with the frames: where the encoder reads a view ``b`` radians off, the
decoder draws that view at the rotation ``b`` off. Measured on the uniform prism's
validation split (``experiments.state_oracle``), the fit of the evaluation's state to nine
frames' pixels (`so3jax.state_fit`), started from the aligned true state, moves 0.060 rad
away from it, and the 30-step error from that state rises from 2.94 to 5.59 (x1e-3). So
``rigid_rounds`` rounds can follow the refit. Each cuts
every training trajectory into windows of ``rigid_window`` frames (the last one ending at
the trajectory's end, overlapping its neighbour), takes each window's state from the five
encodings at its middle (`so3jax.state_fit.agree_by_symmetries`, then
`so3jax.model.initial_state_from_encodings`, rolled back to its first frame) or, with
``rigid_start = "trajectory"``, from a rigid-body rollout fitted through all of its
encodings (`so3jax.trajectory_fit`, a Cauchy loss, ``J`` held at the model's) or, with
``rigid_start = "labels"``, from the pose-first stage's last labels, rigid-body paths with
the model's ``J`` that the encoder was regressed onto (`label_starts`), refines it
against the pixels of every ``rigid_stride``-th of its frames through the current decoder
(``rigid_fit_steps`` iterations of `so3jax.state_fit.fit_initial_state`, ``J`` the
model's), and trains the decoder ``rigid_steps`` steps (peak ``rigid_learning_rate``) on
the rolled-out windows' rotations in place of the encodings. Only those five are turned to
agree by the symmetries: the frames of a window can turn further than a half-turn from
each other (the custom box's 24 frames turn up to 10 rad), so a window turned as one by
its medoid broke the start of a fast body. A window whose path ends on median further
than ``rigid_max_angle`` from its encodings, a fit outside its basin, keeps its encodings.
A rigid-body path over a window cannot follow a bias that changes with the view, so each
round's labels are nearer the rigid-body motion the frames show than the encodings are,
and the decoder moves with them (bundle adjustment, alternated). The longer the window, the
less of the bias its six numbers can follow; but the five middle encodings' rate, carried
to the ends of a long window, leaves the pixel fit's basin (the custom box's windows of 96
frames: a tenth of their frames ended over 0.16 rad off), which the fit through every
encoding does not, nor the labels' path, at a small part of that fit's cost. Each round's
labels are cached (``rigid_K.npz``, K from 0) before its first step, so a resumed refit
continues the same round; the last round's stay when the refit finishes.

**The encoder's regression onto the last round's paths.** The rounds' labels are nearer the
truth than the encodings are (on the custom box 0.012 rad on average, where its encoder's
are 0.046 rad off), and the decoder the rounds train draws each view at its label, while
the evaluation decodes, and starts its state from, the encodings. So ``encoder_steps``
steps can follow the rounds: the encoder alone regresses onto the last round's labels with
the chordal loss of `so3jax.pose_init.amortise` (``encoder_step`` of
`so3jax.pose_init.make_amortise_step`, ``batch`` frames a step, Adam from
``encoder_learning_rate`` on a cosine decay to 1 % of it), starting from the fine-tuned
encoder, which is also what the rounds' encodings are of. The decoder and ``J`` are left as
the rounds leave them. The regression is a few minutes: interrupted, it starts again from
its first step, to the same result (the decoder's phases before it are saved).
"""

import dataclasses
import hashlib
import json
import pathlib
import time
from collections.abc import Callable

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from so3jax import alignment, atomic, dynamics, evaluate, inertia, model, pose_init, so3, state_fit, trajectory_fit

REFIT_DIR = "decoder_refit"
_ENCODINGS, _STATE, _DECODER, _REPORT = "encodings.npz", "state.msgpack", "decoder.msgpack", "report.json"
_ENCODER = "encoder.msgpack"  # the encoder after its regression onto the last round's labels
_FIGURES = ("steps", "seconds", "mse", "start", "decoder")  # a finished refit's entries of report.json
_ROUNDS = "rigid_rounds"  # and, with rigid-body rounds, each round's figures
_ENCODER_FIGURES = "encoder_regression"  # and, with encoder steps, the regression's
_ENCODER_SETTINGS = ("encoder_steps", "encoder_learning_rate")
STATE_FRAMES = 5  # encodings at a window's middle that its start is taken from
RIGID_STARTS = ("middle", "trajectory", "labels")  # where a window's state starts (module docstring)
LABEL_FIT_STRIDE, LABEL_FIT_STEPS = 4, 6  # `label_starts`' fit to the labels' rotations
# `label_starts`: labels further from their encodings than the larger of these (radians, and
# a multiple of the median window's) are not a start.
LABEL_MAX_DISAGREEMENT, LABEL_DISAGREEMENT_FACTOR = 0.1, 2.5


def _rigid_labels_path(cache_dir: pathlib.Path, index: int) -> pathlib.Path:
    return cache_dir / f"rigid_{index}.npz"


@dataclasses.dataclass(frozen=True)
class RefitSpec:
    """Sizes of the decoder refit (module docstring).

    Attributes:
      steps: Adam steps (0: no refit).
      batch: frames a step, drawn uniformly with replacement from the training frames
        that have their encoder context.
      learning_rate: Adam's peak step size (cosine decay to 1 % of it over ``steps``).
      checkpoint_every: steps between saves of the stage's state.
      rigid_rounds: rigid-body rounds after the refit (module docstring; 0: none).
      rigid_steps: Adam steps a round (a cosine decay of its own).
      rigid_learning_rate: a round's peak step size.
      rigid_window: frames a window (clipped to the trajectories' length).
      rigid_stride: every ``rigid_stride``-th frame of a window enters its fit.
      rigid_fit_steps: Levenberg-Marquardt iterations of a window's fit.
      rigid_max_angle: a window whose fitted path ends further than this from its
        encodings (radians, the median over its frames) keeps its encodings.
      rigid_start: a window's start, from its five middle encodings (``"middle"``), a
        rigid-body rollout through all of them (``"trajectory"``) or the pose-first
        stage's labels (``"labels"``).
      encoder_steps: Adam steps of the encoder's regression onto the last round's labels
        after the rounds (module docstring; 0: none; needs ``rigid_rounds >= 1``).
      encoder_learning_rate: its peak step size (cosine decay to 1 % of it).
    """

    steps: int = 3000
    batch: int = 64
    learning_rate: float = 3e-4
    checkpoint_every: int = 500
    rigid_rounds: int = 0
    rigid_steps: int = 4000
    rigid_learning_rate: float = 1e-3
    rigid_window: int = 24
    rigid_stride: int = 3
    rigid_fit_steps: int = 3
    rigid_max_angle: float = 0.3
    rigid_start: str = "middle"
    encoder_steps: int = 0
    encoder_learning_rate: float = 3e-4

    def __post_init__(self):
        for name in ("steps", "rigid_rounds", "rigid_fit_steps", "encoder_steps"):
            value = getattr(self, name)
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= 0):
                raise ValueError(f"RefitSpec.{name} must be a non-negative integer, got {value!r}")
        for name in ("batch", "checkpoint_every", "rigid_steps", "rigid_stride"):
            value = getattr(self, name)
            if not (isinstance(value, int) and not isinstance(value, bool) and value > 0):
                raise ValueError(f"RefitSpec.{name} must be a positive integer, got {value!r}")
        if not (isinstance(self.rigid_window, int) and self.rigid_window >= STATE_FRAMES):
            raise ValueError(f"RefitSpec.rigid_window must be an integer >= {STATE_FRAMES}, got {self.rigid_window!r}")
        for name in ("learning_rate", "rigid_learning_rate", "encoder_learning_rate"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"RefitSpec.{name} must be finite and positive, got {value!r}")
        if self.encoder_steps and not self.rigid_rounds:
            raise ValueError(
                "RefitSpec.encoder_steps regresses the encoder onto the last rigid-body round's labels: "
                "it needs rigid_rounds >= 1"
            )
        if not 0 < self.rigid_max_angle <= np.pi:
            raise ValueError(f"RefitSpec.rigid_max_angle must be in (0, pi] radians, got {self.rigid_max_angle!r}")
        if self.rigid_start not in RIGID_STARTS:
            raise ValueError(f"RefitSpec.rigid_start must be one of {RIGID_STARTS}, got {self.rigid_start!r}")

    @property
    def total_steps(self) -> int:
        """The decoder's steps: the refit's and every round's (the encoder's regression follows them)."""
        return self.steps + self.rigid_rounds * self.rigid_steps


def fingerprint(variables: model.Variables) -> str:
    """A SHA-1 of every leaf's path, dtype, shape and bytes, in sorted path order.

    Args:
      variables: host or device variables.

    Returns:
      40 hex digits, equal for equal variables however their dicts are ordered.
    """
    digest = hashlib.sha1()
    leaves = jax.tree_util.tree_flatten_with_path(jax.device_get(variables))[0]
    for path, leaf in sorted(leaves, key=lambda item: jax.tree_util.keystr(item[0])):
        array = np.ascontiguousarray(leaf)
        digest.update(f"{jax.tree_util.keystr(path)}|{array.dtype}|{array.shape}|".encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


def _with_decoder(variables: model.Variables, decoder_params, decoder_stats) -> model.Variables:
    """``variables`` with the decoder's parameters and batch statistics replaced."""
    return {
        "params": {**variables["params"], "decoder": decoder_params},
        "batch_stats": {**variables["batch_stats"], "decoder": decoder_stats},
    }


def _optimizer(steps: int, peak: float) -> optax.GradientTransformation:
    """Adam on a cosine decay from ``peak`` to 1 % of it over ``steps``."""
    return optax.adam(optax.cosine_decay_schedule(peak, max(1, steps), alpha=0.01))


def make_refit_step(
    spec: RefitSpec, model_spec: model.ModelSpec, variables: model.Variables, frames: np.ndarray, rotations: np.ndarray
) -> tuple[optax.GradientTransformation, Callable]:
    """The refit's optimiser and jitted step.

    Args:
      spec: the refit's sizes.
      model_spec: the model's spec.
      variables: model variables; all but the decoder's enter as they are.
      frames: ``(N, T, H, W, 3)`` uint8 frames, each drawn with ``rotations``'s entry.
      rotations: ``(N, T, 3, 3)`` the decoder's inputs.

    Returns:
      ``(optimizer, step)``; ``step(decoder_params, decoder_stats, opt_state, key) ->
      (decoder_params, decoder_stats, opt_state, mse)`` draws ``spec.batch`` frames with
      ``key`` and takes one Adam step of the decoder on their mean squared error.
    """
    frames, rotations = jnp.asarray(frames), jnp.asarray(rotations, jnp.float32)
    if frames.ndim != 5 or rotations.shape != (*frames.shape[:2], 3, 3):
        raise ValueError(
            f"the refit needs (N, T, H, W, 3) frames and (N, T, 3, 3) rotations, got {frames.shape} and {rotations.shape}"
        )
    count = frames.shape[1]
    optimizer = _optimizer(spec.steps, spec.learning_rate)

    def loss(decoder_params, decoder_stats, images, inputs):
        decoded, stats = model.decode(
            model_spec, _with_decoder(variables, decoder_params, decoder_stats), inputs, train=True
        )
        return jnp.mean((decoded - images) ** 2), stats

    @jax.jit
    def step(decoder_params, decoder_stats, opt_state, key):
        index = jax.random.randint(key, (spec.batch,), 0, frames.shape[0] * count)
        images = frames[index // count, index % count].astype(jnp.float32) / 255.0
        (mse, stats), grads = jax.value_and_grad(loss, has_aux=True)(
            decoder_params, decoder_stats, images, rotations[index // count, index % count]
        )
        updates, opt_state = optimizer.update(grads, opt_state, decoder_params)
        return optax.apply_updates(decoder_params, updates), stats, opt_state, mse

    return optimizer, step


def window_starts(count: int, window: int) -> list[int]:
    """First frames of the windows that cover ``count`` frames: every ``window`` frames, the
    last one ending at the end (overlapping its neighbour where ``window`` does not divide
    ``count``); one window of all the frames where ``window >= count``."""
    if window >= count:
        return [0]
    starts = list(range(0, count - window + 1, window))
    if starts[-1] + window < count:
        starts.append(count - window)
    return starts


def rigid_window_labels(
    render: state_fit.Renderer,
    encodings: np.ndarray,
    frames: np.ndarray,
    inertia_tensor: np.ndarray,
    *,
    window: int,
    stride: int,
    fit_steps: int,
    max_angle: float = np.pi,
    start: str = "middle",
    starts: dynamics.RigidBodyState | None = None,
    frame_dt: float = 1.0,
    solver: dynamics.SolverName = "rk4",
    substeps: int = 1,
    chunk: int = 32,
    show_progress: bool = False,
) -> tuple[np.ndarray, dict]:
    """Rigid-body windows through the frames' pixels: one round's labels (module docstring).

    Args:
      render: rotations ``(n, 3, 3)`` to float frames ``(n, h, w, c)`` in [0, 1],
        differentiable in forward mode.
      encodings: ``(N, T, 3, 3)`` the frames' encoded rotations.
      frames: ``(N, T, h, w, c)`` uint8 frames.
      inertia_tensor: ``(3, 3)`` ``J`` of the rollouts.
      window: frames a window (clipped to ``T``; at least `STATE_FRAMES`).
      stride: every ``stride``-th frame of a window enters its fit.
      fit_steps: Levenberg-Marquardt iterations a window.
      max_angle: a window whose fitted path is further than this (radians, the median over
        its frames) from its encodings keeps its encodings: a fit that left the basin.
      start: each window's state before its pixel fit: from its five middle encodings
        (``"middle"``), from a rigid-body rollout fitted through all of its encodings
        (``"trajectory"``, `so3jax.trajectory_fit` with ``J`` held), or from given
        rigid-body paths (``"labels"``, `label_starts`).
      starts: with ``"trajectory"``, those rollouts' states if already made
        (`trajectory_starts` of the same encodings, ``J`` and window): a later round's;
        with ``"labels"``, the windows' states (`label_starts`), required.
      frame_dt: time between frames.
      solver: `so3jax.dynamics.rollout` solver.
      substeps: RK4 steps a frame.
      chunk: windows a jitted call.
      show_progress: progress bar.

    Returns:
      ``(labels, figures)``: ``(N, T, 3, 3)`` float32 rotations of the fitted windows (a
      frame in two windows takes the later's), and ``{"windows", "cost_before",
      "cost_after"}``, the mean squared pixel error summed over a window's fitted frames
      at its start and after its fit, and ``"kept"``, the windows that kept their
      encodings (``max_angle``).
    """
    encodings = np.asarray(encodings, np.float32)
    count, length = encodings.shape[:2]
    if frames.shape[:2] != (count, length):
        raise ValueError(f"encodings {encodings.shape} and frames {frames.shape} must share (N, T)")
    window = min(window, length)
    if window < STATE_FRAMES:
        raise ValueError(f"the windows need at least {STATE_FRAMES} frames, got trajectories of {length}")
    if start not in RIGID_STARTS:
        raise ValueError(f"start must be one of {RIGID_STARTS}, got {start!r}")
    firsts = window_starts(length, window)
    inertia_tensor = jnp.asarray(inertia_tensor, jnp.float32)
    inverse_inertia = jnp.linalg.inv(inertia_tensor)
    symmetries = state_fit.inertia_symmetries(inertia_tensor)
    middle = (window - STATE_FRAMES) // 2

    def one(window_encodings, window_frames, given):
        if given is None:
            # The five alone: frames a window apart may be further apart than a half-turn.
            agreed = state_fit.agree_by_symmetries(
                window_encodings[middle : middle + STATE_FRAMES], symmetries
            ).rotations
            given = model.initial_state_from_encodings(
                agreed, inertia_tensor, frame_dt,
                solver=solver, substeps=substeps, frames_before=middle,
            )  # fmt: skip
        # Every stride-th frame: the same rollout, ``stride`` frames a step.
        fit = state_fit.fit_initial_state(
            render, window_frames.astype(jnp.float32)[::stride] / 255.0, given, inverse_inertia, frame_dt * stride,
            steps=fit_steps, solver=solver, substeps=substeps * stride,
        )  # fmt: skip
        path = dynamics.rollout(
            fit.state.q, fit.state.pi, inverse_inertia, frame_dt, window - 1, solver=solver, substeps=substeps
        )
        rotations = so3.quaternion_to_rotation(path.q)
        moved = jnp.median(so3.rotation_angle(jnp.swapaxes(window_encodings, -1, -2) @ rotations))
        keep = moved > max_angle
        return jnp.where(keep, window_encodings, rotations), fit.initial_cost, fit.cost, keep

    fit_chunk = jax.jit(jax.vmap(one))
    pairs = [(n, begin) for n in range(count) for begin in firsts]
    given = None
    if start == "labels" and starts is None:
        raise ValueError("start 'labels' needs the windows' states (label_starts)")
    if start != "middle":
        given = starts
        if given is None:
            given = trajectory_starts(
                encodings, inertia_tensor, window=window, frame_dt=frame_dt, show_progress=show_progress
            )
        if given.q.shape != (len(pairs), 4):
            raise ValueError(f"starts hold {given.q.shape[0]} windows' states, the windows are {len(pairs)}")
    labels = np.array(encodings)
    before, after, kept = [], [], 0
    progress = tqdm(total=len(pairs), desc="rigid-body windows", unit="window", disable=not show_progress)
    chunk = min(chunk, len(pairs))
    for first in range(0, len(pairs), chunk):
        # The last block padded with its first window to a whole chunk: one compiled program.
        indices = list(range(first, min(first + chunk, len(pairs))))
        real = len(indices)
        indices += [first] * (chunk - real)
        block = [pairs[i] for i in indices]
        rotations, cost_before, cost_after, keep = fit_chunk(
            jnp.asarray(np.stack([encodings[n, b : b + window] for n, b in block])),
            jnp.asarray(np.stack([frames[n, b : b + window] for n, b in block])),
            None if given is None else dynamics.RigidBodyState(*(leaf[np.asarray(indices)] for leaf in given)),
        )
        for (n, b), path in zip(block[:real], np.asarray(rotations)[:real], strict=True):
            labels[n, b : b + window] = path
        before.append(np.asarray(cost_before)[:real])
        after.append(np.asarray(cost_after)[:real])
        kept += int(np.sum(np.asarray(keep)[:real]))
        progress.update(real)
    progress.close()
    figures = {
        "windows": len(pairs),
        "cost_before": float(np.mean(np.concatenate(before))),
        "cost_after": float(np.mean(np.concatenate(after))),
        "kept": kept,
    }
    return labels.astype(np.float32), figures


def trajectory_starts(
    encodings: np.ndarray,
    inertia_tensor: np.ndarray,
    *,
    window: int,
    frame_dt: float = 1.0,
    show_progress: bool = False,
) -> dynamics.RigidBodyState:
    """The ``"trajectory"`` starts of `rigid_window_labels`' windows, in its order.

    Args:
      encodings: ``(N, T, 3, 3)`` the frames' encoded rotations.
      inertia_tensor: ``(3, 3)`` ``J``, held.
      window: frames a window (clipped to ``T``).
      frame_dt: time between frames.
      show_progress: progress bar.

    Returns:
      ``(P,)`` states at each window's first frame, ``P`` the windows (trajectory by
      trajectory, `window_starts` within each): a rigid-body rollout through the window's
      encodings (`so3jax.trajectory_fit`, ``J`` held; its time is in frames, so its rate
      is divided by ``frame_dt``).
    """
    encodings = np.asarray(encodings, np.float32)
    length = encodings.shape[1]
    window = min(window, length)
    windows = np.stack([e[b : b + window] for e in encodings for b in window_starts(length, window)])
    return _rollout_starts(windows, inertia_tensor, frame_dt=frame_dt, show_progress=show_progress)


def _rollout_starts(
    windows: np.ndarray, inertia_tensor: np.ndarray, *, frame_dt: float, show_progress: bool
) -> dynamics.RigidBodyState:
    """States at the first frames of ``(P, w, 3, 3)`` windows of encodings: a rigid-body
    rollout through each (`so3jax.trajectory_fit`, ``J`` held; its rate in frames, divided
    by ``frame_dt``)."""
    inertia_tensor = jnp.asarray(inertia_tensor, jnp.float32)
    spec = trajectory_fit.FitSpec(fit_inertia=False, inertia_starts=1)
    fit = trajectory_fit.fit_trajectories(
        windows, spec, params=trajectory_fit.initial_params(windows, np.asarray(inertia_tensor)),
        show_progress=show_progress,
    )  # fmt: skip
    first = jnp.asarray(windows[:, 0]) @ so3.exp(fit.params.delta)
    return dynamics.RigidBodyState(
        q=so3.rotation_to_quaternion(first), pi=(fit.params.omega / frame_dt) @ inertia_tensor.T
    )


def label_starts(
    labels: np.ndarray,
    encodings: np.ndarray,
    inertia_tensor: np.ndarray,
    *,
    window: int,
    frame_dt: float = 1.0,
    solver: dynamics.SolverName = "rk4",
    substeps: int = 1,
    show_progress: bool = False,
) -> tuple[dynamics.RigidBodyState, int]:
    """The ``"labels"`` starts of `rigid_window_labels`' windows, in its order.

    The pose-first stage's last labels (`so3jax.pose_init.final_labels`) are rigid-body
    rollouts with the model's ``J`` (the fine-tuning holds it), which the encoder was
    regressed onto: a window started on its labels' path starts its pixel fit on a
    rigid-body path near its encodings, at a small part of `trajectory_starts`' cost. The
    state at a window's first frame is the line through the five labels at its middle
    (`so3jax.model.initial_state_from_encodings`, rolled back), then `LABEL_FIT_STEPS`
    Levenberg-Marquardt iterations of `so3jax.state_fit.fit_initial_state` against every
    `LABEL_FIT_STRIDE`-th label's rotation matrix (the "frames" the rotations themselves).
    The line alone is not enough for a fast body: on four Euler tops at 0.3 rad a frame its
    path was up to 0.28 rad off the labels 24 frames from the middle, where the iterations
    retrace them to 6e-6 rad (`tests/test_state_fit.py`). No symmetry check is needed: one
    rollout's frames agree.

    Where the labels went astray the encoder, which learnt from every trajectory, may not
    have followed them: a window whose labels are on median further from its encodings
    than `LABEL_MAX_DISAGREEMENT` radians, or `LABEL_DISAGREEMENT_FACTOR` times the median
    window's figure if that is larger (an encoder's own noise), starts from the rollout
    through its encodings instead (`trajectory_starts`' fit), as do the windows of
    trajectories past the labels' (a label stage over fewer trajectories). On the custom
    box's 700 training trajectories (a median of 0.041 rad) the threshold singles out the
    10 whose labels are on median over 0.1 rad from the truth and no other: the others'
    labels and encodings agree to 0.063 rad at the 98th percentile, the 10 disagree by
    0.13-1.6.

    Args:
      labels: ``(L, T, 3, 3)`` rigid-body paths of the first ``L <= N`` trajectories, frame
        for frame with ``encodings``.
      encodings: ``(N, T, 3, 3)`` the frames' encoded rotations.
      inertia_tensor: ``(3, 3)`` ``J`` of the paths.
      window: frames a window (clipped to ``T``).
      frame_dt: time between frames.
      solver: `so3jax.dynamics.rollout` solver of the roll back.
      substeps: RK4 steps a frame.
      show_progress: progress bar of the rollouts through the encodings.

    Returns:
      ``(starts, through_encodings)``: ``(P,)`` states at each window's first frame,
      trajectory by trajectory, and how many of them are rollouts through the encodings.
    """
    labels = np.asarray(labels, np.float32)
    encodings = np.asarray(encodings, np.float32)
    count, length = encodings.shape[:2]
    if labels.ndim != 4 or labels.shape[0] > count or labels.shape[1:] != encodings.shape[1:]:
        raise ValueError(f"labels {labels.shape} must be (L, T, 3, 3) for L <= N with the encodings' {encodings.shape}")
    window = min(window, length)
    middle = (window - STATE_FRAMES) // 2
    firsts = window_starts(length, window)
    inertia_tensor = jnp.asarray(inertia_tensor, jnp.float32)
    inverse_inertia = jnp.linalg.inv(inertia_tensor)

    def one(path, encoded):
        line = model.initial_state_from_encodings(
            path[middle : middle + STATE_FRAMES], inertia_tensor, frame_dt,
            solver=solver, substeps=substeps, frames_before=middle,
        )  # fmt: skip
        state = state_fit.fit_initial_state(
            lambda rotations: rotations[..., None], path[::LABEL_FIT_STRIDE, ..., None], line, inverse_inertia,
            frame_dt * LABEL_FIT_STRIDE, steps=LABEL_FIT_STEPS, solver=solver, substeps=substeps * LABEL_FIT_STRIDE,
        ).state  # fmt: skip
        return state, jnp.median(so3.rotation_angle(jnp.swapaxes(path, -1, -2) @ encoded))

    labelled = [(n, b) for n in range(len(labels)) for b in firsts]
    state, disagreement = jax.jit(jax.vmap(one))(
        jnp.asarray(np.stack([labels[n, b : b + window] for n, b in labelled])),
        jnp.asarray(np.stack([encodings[n, b : b + window] for n, b in labelled])),
    )
    q = np.concatenate([np.asarray(state.q), np.zeros(((count - len(labels)) * len(firsts), 4), np.float32)])
    pi = np.concatenate([np.asarray(state.pi), np.zeros(((count - len(labels)) * len(firsts), 3), np.float32)])
    pairs = [(n, b) for n in range(count) for b in firsts]
    disagreement = np.asarray(disagreement)
    threshold = max(LABEL_MAX_DISAGREEMENT, LABEL_DISAGREEMENT_FACTOR * float(np.median(disagreement)))
    astray = np.flatnonzero(np.concatenate([disagreement > threshold, np.ones(len(pairs) - len(labelled), bool)]))
    if len(astray):
        rest = _rollout_starts(
            np.stack([encodings[pairs[i][0], pairs[i][1] : pairs[i][1] + window] for i in astray]), inertia_tensor,
            frame_dt=frame_dt, show_progress=show_progress,
        )  # fmt: skip
        q[astray], pi[astray] = np.asarray(rest.q), np.asarray(rest.pi)
    return dynamics.RigidBodyState(q=jnp.asarray(q), pi=jnp.asarray(pi)), len(astray)


def _settings(spec: RefitSpec, start: str, train_images: np.ndarray) -> dict:
    return {**dataclasses.asdict(spec), "start": start, "train_shape": list(train_images.shape)}


# The settings of the refit's own phase: a finished refit that shares them, and whose rounds
# (if any) are the first of the new settings', is continued, not redone.
_BASE_SETTINGS = ("steps", "batch", "learning_rate", "checkpoint_every", "start", "train_shape")


def _continues(finished: dict, settings: dict, cache_dir: pathlib.Path) -> bool:
    """Whether a refit finished under ``finished`` is the start of one under ``settings``.

    The decoder's phases never see the encoder's regression (it follows them, from the
    fine-tuned encoder), so a finished refit continues with more rounds whatever its
    regression was, and with the same rounds when only the regression differs, if the last
    round's labels it regresses onto are still there.
    """
    if any(finished.get(name) != settings[name] for name in _BASE_SETTINGS):
        return False
    if finished.get("rigid_rounds", 0) == 0:
        return True
    rounds = [name for name in settings if name.startswith("rigid_") and name != "rigid_rounds"]
    if not all(finished.get(name) == settings[name] for name in rounds):
        return False
    if finished["rigid_rounds"] < settings["rigid_rounds"]:
        return True
    return (
        finished["rigid_rounds"] == settings["rigid_rounds"]
        and any(finished.get(name) != settings[name] for name in _ENCODER_SETTINGS)
        and _rigid_labels_path(cache_dir, settings["rigid_rounds"] - 1).is_file()
    )


def _read_decoder(path: pathlib.Path, variables: model.Variables) -> dict:
    """``{"params", "batch_stats"}`` of the decoder saved at ``path``, shaped as ``variables``'."""
    target = {"params": variables["params"]["decoder"], "batch_stats": variables["batch_stats"]["decoder"]}
    return flax.serialization.from_state_dict(target, flax.serialization.msgpack_restore(path.read_bytes()))


# Settings added after reports were first written, with the value that reports without
# them were made under: such a report reads as made under that value.
_ADDED_SETTINGS = {"rigid_start": "middle", "encoder_steps": 0, "encoder_learning_rate": 3e-4}


def _read_report(cache_dir: pathlib.Path) -> dict:
    path = cache_dir / _REPORT
    report = json.loads(path.read_text()) if path.is_file() else {}
    if "settings" in report:
        report["settings"] = {**_ADDED_SETTINGS, **report["settings"]}
    return report


def refit_decoder(
    spec: RefitSpec,
    model_spec: model.ModelSpec,
    variables: model.Variables,
    train_images: np.ndarray,
    *,
    key: jax.Array,
    cache_dir: pathlib.Path,
    labels: np.ndarray | None = None,
    write: bool = True,
    show_progress: bool = True,
    log: Callable[[str], None] = print,
) -> tuple[model.Variables, dict]:
    """Fits the decoder alone to the training frames at the encoder's rotations (module docstring).

    Args:
      spec: the refit's sizes.
      model_spec: the model's spec.
      variables: the fine-tuned model variables (host or device).
      train_images: ``(N, T, H, W, 3)`` uint8 frames of the training split.
      key: PRNG key; step ``i`` draws its frames with ``fold_in(key, i)``.
      cache_dir: the stage's directory.
      labels: ``(L, T, 3, 3)`` rigid-body paths of the first ``L`` training trajectories,
        all ``T`` frames (`so3jax.pose_init.final_labels`): the windows' starts with
        ``spec.rigid_start = "labels"`` (`label_starts`), required there.
      write: write the cache (False on all but one process of a multi-process run: each
        computes the same, one writes).
      show_progress: progress bar.
      log: receives a line when the stage resumes, restarts or finishes.

    Returns:
      ``(variables, report)``: the variables with the refitted decoder and its batch
      statistics, and ``{"steps", "seconds", "mse", "start", "decoder"}`` (the last 100
      steps' mean MSE, the fingerprints of the start and the result).
    """
    cache_dir = pathlib.Path(cache_dir)
    if spec.rigid_rounds and spec.rigid_start == "labels" and labels is None:
        raise ValueError("RefitSpec.rigid_start 'labels' needs the pose-first stage's labels (labels=None)")
    variables = jax.tree.map(np.asarray, jax.device_get(variables))
    settings = _settings(spec, fingerprint(variables), train_images)
    report = _read_report(cache_dir)
    decoder_path = cache_dir / _DECODER
    if report.get("settings") == settings and (applied := apply(cache_dir, variables)) is not None:
        return applied
    resumable = report.get("settings") == settings
    if not resumable and "decoder" in report and _continues(report["settings"], settings, cache_dir) and write:
        # More rounds after a finished refit: its decoder at its last step is where the new
        # rounds start (a round starts Adam afresh), so the result is a straight run's.
        finished = report["settings"]
        done = finished["steps"] + finished.get("rigid_rounds", 0) * finished.get("rigid_steps", 0)
        decoder = _read_decoder(decoder_path, variables)
        saved = {
            "step": done,
            "params": decoder["params"],
            "batch_stats": decoder["batch_stats"],
            "opt_state": _optimizer(1, 1.0).init(decoder["params"]),
        }
        payload = {
            "state": flax.serialization.to_state_dict(saved),
            "seconds": float(report["seconds"]),
            "rounds": json.dumps(report.get(_ROUNDS, [])).encode(),
            **({} if report.get("mse") is None else {"mse": float(report["mse"])}),
        }
        atomic.write_bytes(cache_dir / _STATE, flax.serialization.msgpack_serialize(payload))
        atomic.write_text(cache_dir / _REPORT, json.dumps({"settings": settings}, indent=2) + "\n")
        more = "rigid-body rounds" if done < spec.total_steps else "the encoder's regression"
        log(f"decoder refit: continuing the finished refit of {cache_dir} ({done} steps) with {more}")
        resumable = True
    if report and not resumable:
        log(f"decoder refit: {cache_dir} was made from other settings or another checkpoint; starting it afresh")
    tick = time.perf_counter()
    context = model_spec.context_frames
    encodings_path = cache_dir / _ENCODINGS
    if resumable and encodings_path.is_file():
        with np.load(encodings_path) as stored:
            rotations = stored["rotations"]
    else:
        rotations = pose_init.encode_trajectories(model_spec, variables, train_images)
        if write:
            # A fresh start: nothing of an earlier refit may be resumed under the new settings.
            for stale in (_STATE, _DECODER, _REPORT):
                (cache_dir / stale).unlink(missing_ok=True)
            for stale in cache_dir.glob("rigid_*.npz"):
                stale.unlink()
            atomic.write_with(encodings_path, lambda stream: np.savez(stream, rotations=rotations))
            atomic.write_text(cache_dir / _REPORT, json.dumps({"settings": settings}, indent=2) + "\n")
    frames = train_images[:, context:]
    decoder_params, decoder_stats = variables["params"]["decoder"], variables["batch_stats"]["decoder"]
    template_optimizer = _optimizer(1, 1.0)  # every phase's Adam state has this structure
    state = {
        "step": 0,
        "params": decoder_params,
        "batch_stats": decoder_stats,
        "opt_state": template_optimizer.init(decoder_params),
    }
    seconds_before, rounds, saved_mse = 0.0, [], None
    state_path = cache_dir / _STATE
    if resumable and state_path.is_file():
        saved = flax.serialization.msgpack_restore(state_path.read_bytes())
        state = flax.serialization.from_state_dict(state, saved["state"])
        state["step"] = int(saved["state"]["step"])
        seconds_before = float(saved["seconds"])
        rounds = list(json.loads(saved.get("rounds", b"[]")))
        saved_mse = saved.get("mse")
        log(f"decoder refit: resumed from step {state['step']} of {spec.total_steps}")
    losses = []
    params, stats, opt_state, done = state["params"], state["batch_stats"], state["opt_state"], state["step"]
    progress = tqdm(total=spec.total_steps, initial=done, desc="decoder refit", unit="step", disable=not show_progress)
    # Phases: the refit at the encodings, then each rigid-body round at its labels.
    phases = [(0, spec.steps, spec.learning_rate, None)] + [
        (spec.steps + index * spec.rigid_steps, spec.rigid_steps, spec.rigid_learning_rate, index)
        for index in range(spec.rigid_rounds)
    ]
    last_labels = None  # the last round's labels, once its phase runs here
    starts = None  # the rounds' windows' starts: the encodings are the same every round
    through_encodings = 0  # of the "labels" starts, those taken from the encodings instead
    for begin, length, peak, round_index in phases:
        if done >= begin + length:
            continue
        inputs = rotations
        if round_index is not None:
            labels_path = _rigid_labels_path(cache_dir, round_index)
            if resumable and labels_path.is_file():  # made from the decoder at this round's first step
                with np.load(labels_path) as stored:
                    inputs = stored["rotations"]
                    if len(rounds) <= round_index:
                        rounds = [*rounds[:round_index], json.loads(str(stored["figures"]))]
            else:
                round_tick = time.perf_counter()
                current = _with_decoder(variables, jax.device_get(params), jax.device_get(stats))
                inertia_tensor = np.asarray(inertia.spd_from_params(variables["params"]["inertia"]))
                start_seconds = 0.0
                if spec.rigid_start == "trajectory" and starts is None:
                    starts = trajectory_starts(
                        rotations, inertia_tensor,
                        window=spec.rigid_window, frame_dt=model_spec.frame_dt, show_progress=show_progress,
                    )  # fmt: skip
                    start_seconds = round(time.perf_counter() - round_tick, 1)
                if spec.rigid_start == "labels" and starts is None:
                    starts, through_encodings = label_starts(
                        np.asarray(labels)[:, context:], rotations, inertia_tensor, window=spec.rigid_window,
                        frame_dt=model_spec.frame_dt, solver=model_spec.solver, substeps=model_spec.rk4_substeps,
                        show_progress=show_progress,
                    )  # fmt: skip
                    start_seconds = round(time.perf_counter() - round_tick, 1)
                inputs, round_figures = rigid_window_labels(
                    evaluate.forward_mode_renderer(model_spec, current), rotations, frames, inertia_tensor,
                    window=spec.rigid_window, stride=spec.rigid_stride, fit_steps=spec.rigid_fit_steps,
                    max_angle=spec.rigid_max_angle, start=spec.rigid_start, starts=starts,
                    frame_dt=model_spec.frame_dt, solver=model_spec.solver, substeps=model_spec.rk4_substeps,
                    show_progress=show_progress,
                )  # fmt: skip
                round_figures["start_seconds"] = start_seconds  # 0: made by an earlier round
                if spec.rigid_start == "labels":
                    round_figures["starts_through_encodings"] = through_encodings
                round_figures["fit_seconds"] = round(time.perf_counter() - round_tick, 1)
                rounds = [*rounds[:round_index], round_figures]
                if write:
                    text = np.asarray(json.dumps(round_figures))
                    atomic.write_with(
                        labels_path,
                        lambda stream, labels=inputs, text=text: np.savez(stream, rotations=labels, figures=text),
                    )
                log(
                    f"decoder refit: rigid-body round {round_index + 1} of {spec.rigid_rounds}: "
                    f"{round_figures['windows']} windows fitted in {round_figures['fit_seconds']:.0f} s, pixel cost "
                    f"{round_figures['cost_before']:.2f} -> {round_figures['cost_after']:.2f}, "
                    f"{round_figures['kept']} kept their encodings"
                )
        phase = dataclasses.replace(spec, steps=length, learning_rate=peak)
        optimizer, step_fn = make_refit_step(phase, model_spec, variables, frames, inputs)
        if done == begin:
            opt_state = optimizer.init(params)
        for index in range(done, begin + length):
            params, stats, opt_state, mse = step_fn(params, stats, opt_state, jax.random.fold_in(key, index))
            if index >= begin + length - 100 or index % 50 == 0:
                losses.append((index, float(mse)))
                progress.set_postfix(mse=f"{losses[-1][1]:.5f}")
            done = index + 1
            if write and (done % spec.checkpoint_every == 0 and done < spec.total_steps):
                saved = {"step": done, "params": params, "batch_stats": stats, "opt_state": opt_state}
                payload = {
                    "state": flax.serialization.to_state_dict(jax.device_get(saved)),
                    "seconds": seconds_before + time.perf_counter() - tick,
                    "rounds": json.dumps(rounds).encode(),
                }
                atomic.write_bytes(state_path, flax.serialization.msgpack_serialize(payload))
            progress.update(1)
        if round_index is not None:
            tail = [value for step, value in losses if step >= begin + length - 100 and step < begin + length]
            rounds[round_index]["mse"] = float(np.mean(tail)) if tail else None
            last_labels = inputs
            if spec.encoder_steps and write and done == spec.total_steps:
                # The decoder's phases are done: saved, so an interrupted regression starts from here.
                saved = {"step": done, "params": params, "batch_stats": stats, "opt_state": opt_state}
                payload = {
                    "state": flax.serialization.to_state_dict(jax.device_get(saved)),
                    "seconds": seconds_before + time.perf_counter() - tick,
                    "rounds": json.dumps(rounds).encode(),
                    "mse": rounds[round_index]["mse"],
                }
                atomic.write_bytes(state_path, flax.serialization.msgpack_serialize(payload))
    progress.close()
    refitted = _with_decoder(variables, jax.device_get(params), jax.device_get(stats))
    regression = None
    if spec.encoder_steps:
        if last_labels is None:  # the rounds were done before: their last labels are on disk
            with np.load(_rigid_labels_path(cache_dir, spec.rigid_rounds - 1)) as stored:
                last_labels = stored["rotations"]
        refitted, regression = regress_encoder(
            spec, model_spec, refitted, train_images, last_labels, rotations,
            key=jax.random.fold_in(key, spec.total_steps), show_progress=show_progress,
        )  # fmt: skip
    tail = [value for step, value in losses if step >= spec.total_steps - 100]
    figures = {
        "steps": spec.steps,
        "seconds": round(seconds_before + time.perf_counter() - tick, 1),
        # Resumed (or continued) after the decoder's last step: its saved figure.
        "mse": float(np.mean(tail)) if tail else saved_mse,
        "start": settings["start"],
        "decoder": fingerprint(refitted),
    }
    if spec.rigid_rounds:
        figures[_ROUNDS] = rounds
    if regression is not None:
        figures[_ENCODER_FIGURES] = regression
    if write:
        decoder = {"params": refitted["params"]["decoder"], "batch_stats": refitted["batch_stats"]["decoder"]}
        atomic.write_bytes(
            decoder_path, flax.serialization.msgpack_serialize(flax.serialization.to_state_dict(decoder))
        )
        encoder_path = cache_dir / _ENCODER
        if regression is not None:
            encoder = {"params": refitted["params"]["encoder"], "batch_stats": refitted["batch_stats"]["encoder"]}
            atomic.write_bytes(
                encoder_path, flax.serialization.msgpack_serialize(flax.serialization.to_state_dict(encoder))
            )
        else:
            encoder_path.unlink(missing_ok=True)
        atomic.write_text(cache_dir / _REPORT, json.dumps({**figures, "settings": settings}, indent=2) + "\n")
        state_path.unlink(missing_ok=True)
        for index in range(spec.rigid_rounds - 1):  # the last round's stay: a regression may read them
            _rigid_labels_path(cache_dir, index).unlink(missing_ok=True)
    log(f"decoder refit: {spec.total_steps} steps in {figures['seconds']:.0f} s, MSE {figures['mse']}")
    return refitted, figures


def regress_encoder(
    spec: RefitSpec,
    model_spec: model.ModelSpec,
    variables: model.Variables,
    train_images: np.ndarray,
    labels: np.ndarray,
    encodings: np.ndarray,
    *,
    key: jax.Array,
    show_progress: bool = False,
) -> tuple[model.Variables, dict]:
    """The encoder alone regressed onto a round's labels (module docstring).

    Args:
      spec: ``encoder_steps``, ``encoder_learning_rate`` and ``batch``.
      model_spec: the model's spec.
      variables: model variables; the encoder starts from theirs, the rest stay.
      train_images: ``(N, T, H, W, 3)`` uint8 training frames.
      labels: ``(N, T - c, 3, 3)`` rotations of frames ``c ..`` (``c =
        model_spec.context_frames``, as the refit's encodings).
      encodings: ``(N, T - c, 3, 3)`` the encoder's rotations of the same frames before
        the regression.
      key: PRNG key; step ``i`` draws its frames with ``fold_in(key, i)``.
      show_progress: progress bar.

    Returns:
      ``(variables, figures)``: the variables with the regressed encoder and its batch
      statistics, and ``{"steps", "seconds", "rotation_loss_rad", "to_labels_before_rad",
      "to_labels_after_rad"}``: the last 100 steps' mean angle to the targets (training
      mode), and the mean angle between every frame's encoding (inference mode) and its
      label before and after.
    """
    tick = time.perf_counter()
    context = model_spec.context_frames
    if labels.shape != encodings.shape or labels.shape[:2] != (train_images.shape[0], train_images.shape[1] - context):
        raise ValueError(
            f"labels {labels.shape} and encodings {encodings.shape} must be those of frames {context}.. of the "
            f"training frames {train_images.shape}"
        )
    # The amortise step draws frames c.. only: the first c targets are placeholders.
    targets = np.concatenate([np.repeat(labels[:, :1], context, axis=1), labels], axis=1)
    amortise_spec = pose_init.PoseInitSpec(
        amortise_steps=0, amortise_encoder_steps=spec.encoder_steps, amortise_batch=spec.batch,
        amortise_learning_rate=spec.encoder_learning_rate,
    )  # fmt: skip
    step = pose_init.make_amortise_step(amortise_spec, model_spec, variables, train_images, targets)
    params, batch_stats, opt_state = step.start(variables)
    angles = []
    for index in tqdm(range(spec.encoder_steps), desc="encoder regression", unit="step", disable=not show_progress):
        params, batch_stats, opt_state, angle = step.encoder_step(
            params, batch_stats, opt_state, jax.random.fold_in(key, index)
        )
        if index >= spec.encoder_steps - 100:
            angles.append(float(angle))
    regressed = {
        "params": {**variables["params"], "encoder": jax.device_get(params["encoder"])},
        "batch_stats": {**variables["batch_stats"], "encoder": jax.device_get(batch_stats["encoder"])},
    }
    after = pose_init.encode_trajectories(model_spec, regressed, train_images)
    figures = {
        "steps": spec.encoder_steps,
        "seconds": round(time.perf_counter() - tick, 1),
        "rotation_loss_rad": float(np.mean(angles)),
        "to_labels_before_rad": float(np.mean(alignment.angles_between(encodings, labels))),
        "to_labels_after_rad": float(np.mean(alignment.angles_between(after, labels))),
    }
    return regressed, figures


def apply(cache_dir: pathlib.Path, variables: model.Variables) -> tuple[model.Variables, dict] | None:
    """A finished refit's decoder on ``variables``, if the refit started from these variables.

    Args:
      cache_dir: the stage's directory (``WORKDIR/decoder_refit``).
      variables: variables restored from a checkpoint.

    Returns:
      ``(variables, figures)``: the variables with the refitted decoder and its
      statistics, and the refit's figures (`refit_decoder`'s report); None when there is
      no finished refit, or it started from other variables (another checkpoint).
    """
    cache_dir = pathlib.Path(cache_dir)
    figures = finished_report(cache_dir)
    decoder_path = cache_dir / _DECODER
    if figures is None or not decoder_path.is_file():
        return None
    variables = jax.tree.map(np.asarray, jax.device_get(variables))
    if figures["start"] != fingerprint(variables):
        return None
    decoder = _read_decoder(decoder_path, variables)
    refitted = _with_decoder(variables, decoder["params"], decoder["batch_stats"])
    if _ENCODER_FIGURES in figures:
        encoder_path = cache_dir / _ENCODER
        if not encoder_path.is_file():
            return None
        target = {"params": variables["params"]["encoder"], "batch_stats": variables["batch_stats"]["encoder"]}
        encoder = flax.serialization.from_state_dict(
            target, flax.serialization.msgpack_restore(encoder_path.read_bytes())
        )
        refitted = {
            "params": {**refitted["params"], "encoder": encoder["params"]},
            "batch_stats": {**refitted["batch_stats"], "encoder": encoder["batch_stats"]},
        }
    if fingerprint(refitted) != figures["decoder"]:
        return None
    return refitted, figures


def finished_report(cache_dir: pathlib.Path) -> dict | None:
    """A finished refit's figures (`refit_decoder`'s report), or None."""
    report = _read_report(pathlib.Path(cache_dir))
    if "decoder" not in report:
        return None
    return {name: report[name] for name in _FIGURES + (_ROUNDS, _ENCODER_FIGURES) if name in report}
