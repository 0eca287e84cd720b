"""Pose-first training: find the poses from pixels, then start the paper's model from them.

The model at test time is the paper's (encoder -> Gram-Schmidt -> Lie-Poisson rollout with
a learned ``J`` -> decoder that sees only the predicted rotation). What this module
changes is how it is started, in stages that each use pixels only (no ground-truth
rotation, momentum or inertia is read):

1. **search** (`so3jax.pose_search.discover_poses`): a splat body and a grid pose for
   every frame of a few training trajectories, by hard EM with a Viterbi path per
   trajectory;
2. **fit** (`so3jax.trajectory_fit.fit_trajectories`): rigid-body rollouts and one ``J``
   through those poses, then **refine** (`so3jax.pose_search.refine_trajectories`): the
   rollouts' parameters, ``J`` and the body together against the pixels;
3. **label**: the other training trajectories' poses from the refined body (E-step and
   a trajectory fit with ``J`` held, or, with ``label_fit_inertia``, ``J`` fitted afresh
   to all of them, which then becomes the model's);
4. **amortise**: the paper's encoder regressed onto the fitted rotations (with the
   camera-roll augmentation of `so3jax.augment`), and the decoder trained to draw each
   frame from its fitted rotation; then, for ``amortise_encoder_steps``, the encoder's
   regression alone;
5. **relabel** (``relabel_rounds``, off by default): the amortised encoder encodes every
   labelled trajectory, a rigid-body rollout is fitted through its encodings (``J`` held,
   or fitted with ``label_fit_inertia``), and the encoder regresses alone onto those
   rollouts for ``relabel_encoder_steps``. The encoder, trained on all the trajectories
   at once, does not share one trajectory's grid-path errors, and the fit smooths its own
   jumps at views one image cannot tell (`relabel`).

The result is a set of model variables (encoder, decoder, ``J``) in the splat body's
frame; `so3jax.train` then fine-tunes them with the paper's five losses. Every stage's
result is written to ``cache_dir`` when it finishes (atomically), and a rerun starts
after the last finished stage.
"""

import dataclasses
import hashlib
import io
import json
import pathlib
import time
from collections.abc import Callable
from typing import NamedTuple

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from so3jax import atomic, augment, inertia, model, pose_search, so3, splats, trajectory_fit


@dataclasses.dataclass(frozen=True)
class PoseInitSpec:
    """Sizes of the stages (module docstring).

    Attributes:
      search: the EM's settings.
      fit: the trajectory fit's settings.
      search_trajectories: training trajectories the EM and the refinement use.
      label_trajectories: training trajectories labelled for the encoder (0: all).
      label_fit_inertia: fit ``J`` afresh to every labelled trajectory's grid path,
        starting from the refinement's (else it is held there); the labels and the
        model's ``J`` are then that fit's.
      refine_steps: Adam steps of the photometric refinement.
      refine_batch: frames a refinement step.
      refine_learning_rate: Adam's step size on the rollouts' parameters and ``J``.
      refine_body_learning_rate: Adam's step size on the splats.
      amortise_steps: steps of encoder regression and decoder training.
      amortise_encoder_steps: further steps of the encoder's regression alone, after
        those (its cosine decay spans both phases, the decoder's the first).
      amortise_batch: frames a step.
      amortise_learning_rate: Adam's peak step size (cosine decay to 1 % of it).
      roll_augmentation: roll each frame the encoder learns (and its target) by a random
        angle.
      relabel_rounds: rounds of the relabel stage (0: none).
      relabel_encoder_steps: the encoder's regression steps on each round's labels.
      relabel_learning_rate: Adam's peak step size of each round (cosine decay to 1 % of
        it): a restart below the amortisation's peak, from an encoder already near its
        new targets.
    """

    search: pose_search.SearchSpec = pose_search.SearchSpec()
    fit: trajectory_fit.FitSpec = trajectory_fit.FitSpec()
    search_trajectories: int = 10
    label_trajectories: int = 0
    label_fit_inertia: bool = False
    refine_steps: int = 600
    refine_batch: int = 96
    refine_learning_rate: float = 3e-3
    refine_body_learning_rate: float = 3e-3
    amortise_steps: int = 6000
    amortise_encoder_steps: int = 0
    amortise_batch: int = 64
    amortise_learning_rate: float = 1e-3
    roll_augmentation: bool = False
    relabel_rounds: int = 0
    relabel_encoder_steps: int = 12000
    relabel_learning_rate: float = 3e-4


def _save_arrays(path: pathlib.Path, **arrays) -> None:
    buffer = io.BytesIO()
    np.savez(buffer, **{name: np.asarray(value) for name, value in arrays.items()})
    atomic.write_bytes(path, buffer.getvalue())


def _load_arrays(path: pathlib.Path) -> dict[str, np.ndarray] | None:
    if not path.is_file():
        return None
    with np.load(path) as stored:
        return {name: stored[name] for name in stored.files}


def _body_arrays(body: splats.SplatBody, prefix: str = "body_") -> dict:
    return {prefix + name: np.asarray(value) for name, value in body._asdict().items()}


def body_from_arrays(arrays, prefix: str = "body_") -> splats.SplatBody:
    """The splat body a stage cache holds (``search.npz``, ``refine.npz``: ``body_<field>`` arrays)."""
    return splats.SplatBody(*(jnp.asarray(arrays[prefix + name]) for name in splats.SplatBody._fields))


def final_labels(spec: PoseInitSpec, cache_dir: pathlib.Path) -> np.ndarray | None:
    """The last labels `run_pose_init` trained the encoder on, from its cache.

    ``(L, T, 3, 3)`` float32 rotations of the first ``L`` training trajectories (all ``T``
    frames): the relabel stage's (``relabel.npz``) when ``spec.relabel_rounds > 0``, else the
    label stage's (``label.npz``). Each is a rigid-body rollout with the ``J`` the model
    starts from. None when that stage's cache is missing.
    """
    stored = _load_arrays(pathlib.Path(cache_dir) / ("relabel.npz" if spec.relabel_rounds > 0 else "label.npz"))
    return None if stored is None else np.asarray(stored["rotations"], np.float32)


def stage_settings(spec: PoseInitSpec, train_images: np.ndarray, *, encoder_context: int = 1) -> dict[str, dict]:
    """``{stage: settings}``: what each stage's cached result depends on, JSON-ready.

    A stage depends on its own settings and on every earlier stage's, and on the training
    frames: ``data`` is the SHA-1 of every training trajectory's first frame (a changed
    split or dataset changes it).

    Args:
      spec: sizes of the stages.
      train_images: ``(N, T, H, W, 3)`` the training split's frames.
      encoder_context: the model's `so3jax.model.ModelSpec.encoder_context` (the
        amortise stage trains that encoder).
    """
    first_frames = np.ascontiguousarray(np.asarray(train_images[:, 0]))
    data = {"data": hashlib.sha1(first_frames.tobytes()).hexdigest(), "train_shape": list(train_images.shape)}
    search = {**data, "search": dataclasses.asdict(spec.search), "search_trajectories": spec.search_trajectories}
    refine = {
        **search, "fit": dataclasses.asdict(spec.fit), "refine_steps": spec.refine_steps,
        "refine_batch": spec.refine_batch, "refine_learning_rate": spec.refine_learning_rate,
        "refine_body_learning_rate": spec.refine_body_learning_rate,
    }  # fmt: skip
    label = {**refine, "label_trajectories": spec.label_trajectories}
    if spec.label_fit_inertia:  # recorded only when set, so older caches still match
        label["label_fit_inertia"] = True
    amortise = {
        **label, "amortise_steps": spec.amortise_steps, "amortise_batch": spec.amortise_batch,
        "amortise_learning_rate": spec.amortise_learning_rate, "roll_augmentation": spec.roll_augmentation,
    }  # fmt: skip
    # Recorded only when not their defaults, so older caches still match.
    if spec.amortise_encoder_steps:
        amortise["amortise_encoder_steps"] = spec.amortise_encoder_steps
    if encoder_context != 1:
        amortise["encoder_context"] = encoder_context
    relabel = {
        **amortise, "relabel_rounds": spec.relabel_rounds, "relabel_encoder_steps": spec.relabel_encoder_steps,
        "relabel_learning_rate": spec.relabel_learning_rate,
    }  # fmt: skip
    settings = {"search": search, "refine": refine, "label": label, "amortise": amortise, "relabel": relabel}
    return json.loads(json.dumps(settings))  # tuples as lists, as read back from report.json


def _changed_fields(recorded: dict, current: dict) -> list[str]:
    names = []
    for name in sorted(set(recorded) | set(current)):
        old, new = recorded.get(name), current.get(name)
        if isinstance(old, dict) and isinstance(new, dict):
            names += [f"{name}.{field}" for field in _changed_fields(old, new)]
        elif old != new:
            names.append(name)
    return names


def physical_inertia(matrix: np.ndarray, *, floor: float = 0.02) -> np.ndarray:
    """The nearest unit-trace ``J`` (same axes) whose moments are physical and not degenerate.

    Each moment is raised to at least ``floor`` times the trace, and the largest is
    lowered to the sum of the other two (the triangle inequality every mass distribution
    meets), then the trace is renormalised. A fit from few or short trajectories can
    leave a nearly singular ``J``, whose inverse would make the first rollout blow up.

    Args:
      matrix: ``(3, 3)`` symmetric.
      floor: smallest moment as a fraction of the trace.

    Returns:
      ``(3, 3)`` float64 with unit trace.
    """
    eigenvalues, axes = np.linalg.eigh(0.5 * (matrix + matrix.T))
    eigenvalues = np.maximum(eigenvalues / eigenvalues.sum(), floor)
    eigenvalues[2] = min(eigenvalues[2], eigenvalues[0] + eigenvalues[1])
    eigenvalues /= eigenvalues.sum()
    return (axes * eigenvalues) @ axes.T


class AmortiseBatch(NamedTuple):
    """One batch of the amortise step.

    Attributes:
      images: ``(B, H, W, 3)`` float frames in [0, 1]: the decoder's targets.
      rotations: ``(B, 3, 3)`` their rotations: the decoder's inputs.
      encoder_images: the encoder's inputs: ``(B, H, W, 3 k)`` each frame with the
        ``k - 1`` before it (`so3jax.model.context_stacks`; ``images`` itself for the
        one-frame encoder), rolled with ``roll_augmentation``.
      encoder_rotations: the encoder's targets (``rotations``, rolled likewise).
    """

    images: jax.Array
    rotations: jax.Array
    encoder_images: jax.Array
    encoder_rotations: jax.Array


@dataclasses.dataclass(frozen=True)
class AmortiseStep:
    """The amortise stage's optimisers, batch, losses and jitted steps (`make_amortise_step`).

    Attributes:
      optimizers: ``{"encoder", "decoder"}``: Adam on a cosine decay from
        ``spec.amortise_learning_rate`` to 1 % of it, over ``spec.amortise_steps +
        spec.amortise_encoder_steps`` for the encoder and ``spec.amortise_steps`` for the
        decoder.
      sample: ``key -> AmortiseBatch``: ``spec.amortise_batch`` frames drawn uniformly
        with replacement from those with an encoder context (and their roll angles).
      loss: ``(params, batch_stats, batch) -> (loss, (batch_stats, mean angle, MSE))``;
        ``params`` is ``{"encoder", "decoder"}``.
      step: jitted ``(params, batch_stats, opt_state, key) -> (params, batch_stats,
        opt_state, mean angle, MSE)``: `sample`, then one Adam step of each network on `loss`.
      encoder_step: jitted ``(params, batch_stats, opt_state, key) -> (params,
        batch_stats, opt_state, mean angle)``: `sample`, then one Adam step of the encoder
        on the regression term of `loss` alone; the decoder, its statistics and its
        optimiser state are left as they are.
    """

    optimizers: dict[str, optax.GradientTransformation]
    sample: Callable[[jax.Array], AmortiseBatch]
    loss: Callable
    step: Callable
    encoder_step: Callable

    def start(self, variables: model.Variables) -> tuple[dict, dict, dict]:
        """``(params, batch_stats, opt_state)`` of `step` from model variables.

        Args:
          variables: model variables; their encoder and decoder are trained.

        Returns:
          The encoder and decoder parameters, the batch statistics and fresh optimiser
          states, ``{"encoder", "decoder"}``.
        """
        params = {"encoder": variables["params"]["encoder"], "decoder": variables["params"]["decoder"]}
        opt_state = {name: self.optimizers[name].init(params[name]) for name in params}
        return params, variables["batch_stats"], opt_state


def make_amortise_step(
    spec: PoseInitSpec,
    model_spec: model.ModelSpec,
    variables: model.Variables,
    frames: np.ndarray,
    targets: np.ndarray,
) -> AmortiseStep:
    """The step `amortise` trains with (its docstring gives the loss).

    Args:
      spec: sizes (``amortise_batch``, ``amortise_steps``, ``amortise_learning_rate``,
        ``roll_augmentation``).
      model_spec: the model's spec.
      variables: model variables; their parameters other than the encoder's and the
        decoder's (``J``) enter the loss as they are.
      frames: ``(N, T, H, W, 3)`` uint8 trajectories; frame ``t`` is drawn for
        ``t >= model_spec.context_frames`` (the ones before give context only).
      targets: ``(N, T, 3, 3)`` their rotations.

    Returns:
      The `AmortiseStep`.
    """
    lengths = {"encoder": spec.amortise_steps + spec.amortise_encoder_steps, "decoder": spec.amortise_steps}
    optimizers = {
        name: optax.adam(optax.cosine_decay_schedule(spec.amortise_learning_rate, max(1, length), alpha=0.01))
        for name, length in lengths.items()
    }
    frames = jnp.asarray(frames)
    targets = jnp.asarray(targets, jnp.float32)
    context = model_spec.context_frames
    if frames.ndim != 5 or targets.shape != (*frames.shape[:2], 3, 3) or frames.shape[1] <= context:
        raise ValueError(
            f"amortise needs (N, T, H, W, 3) trajectories of more than {context} frames and (N, T, 3, 3) rotations, "
            f"got {frames.shape} and {targets.shape}"
        )
    drawable = frames.shape[1] - context  # frames of a trajectory with their encoder context
    base_params = variables["params"]

    def sample(step_key: jax.Array) -> AmortiseBatch:
        index_key, angle_key = jax.random.split(step_key)
        index = jax.random.randint(index_key, (spec.amortise_batch,), 0, frames.shape[0] * drawable)
        trajectory, step = index // drawable, index % drawable + context
        # Each drawn frame with the frames before it: (B, context + 1, H, W, 3), the frame last.
        windows = jax.vmap(lambda i, t: jax.lax.dynamic_slice_in_dim(frames[i], t - context, context + 1))(
            trajectory, step
        )
        windows = windows.astype(jnp.float32) / 255.0
        images, rotations = windows[:, -1], targets[trajectory, step]
        encoder_images = model.context_stacks(windows, context + 1)[:, 0]
        if not spec.roll_augmentation:
            return AmortiseBatch(images, rotations, encoder_images, rotations)
        angles = jax.random.uniform(angle_key, (spec.amortise_batch,), minval=-jnp.pi, maxval=jnp.pi)
        return AmortiseBatch(
            images, rotations, augment.roll_images(encoder_images, angles), augment.roll_rotations(rotations, angles)
        )

    def regression(encoder_params, batch_stats, batch: AmortiseBatch):
        """The encoder's chordal distances to its targets, and its batch statistics."""
        full = {"params": {**base_params, "encoder": encoder_params}, "batch_stats": batch_stats}
        encoded, encoder_stats = model.encode(model_spec, full, batch.encoder_images, train=True)
        return jnp.sqrt(jnp.sum((encoded - batch.encoder_rotations) ** 2, axis=(-2, -1)) + 1e-8), encoder_stats

    def mean_angle(chordal):
        # chord = 2 sqrt(2) sin(theta / 2), reported as the angle.
        return jnp.mean(2.0 * jnp.arcsin(jnp.clip(chordal / (2.0 * jnp.sqrt(2.0)), 0.0, 1.0)))

    def loss(params, batch_stats, batch: AmortiseBatch):
        chordal, encoder_stats = regression(params["encoder"], batch_stats, batch)
        full = {"params": {**base_params, **params}, "batch_stats": batch_stats}
        decoded, decoder_stats = model.decode(model_spec, full, batch.rotations, train=True)
        reconstruction = jnp.mean((decoded - batch.images) ** 2)
        stats = {"encoder": encoder_stats, "decoder": decoder_stats}
        return jnp.mean(chordal) + reconstruction, (stats, mean_angle(chordal), reconstruction)

    def adam(name, grads, opt_state, params):
        updates, state = optimizers[name].update(grads, opt_state[name], params[name])
        return optax.apply_updates(params[name], updates), state

    @jax.jit
    def step(params, batch_stats, opt_state, step_key):
        (_, (stats, rotation_loss, reconstruction)), grads = jax.value_and_grad(loss, has_aux=True)(
            params, batch_stats, sample(step_key)
        )
        moved, opt_state = {}, dict(opt_state)
        for name in params:
            moved[name], opt_state[name] = adam(name, grads[name], opt_state, params)
        return moved, stats, opt_state, rotation_loss, reconstruction

    @jax.jit
    def encoder_step(params, batch_stats, opt_state, step_key):
        def encoder_loss(encoder_params):
            chordal, encoder_stats = regression(encoder_params, batch_stats, sample(step_key))
            return jnp.mean(chordal), (encoder_stats, mean_angle(chordal))

        (_, (encoder_stats, rotation_loss)), grads = jax.value_and_grad(encoder_loss, has_aux=True)(params["encoder"])
        encoder_params, encoder_state = adam("encoder", grads, opt_state, params)
        return (
            {**params, "encoder": encoder_params},
            {**batch_stats, "encoder": encoder_stats},
            {**opt_state, "encoder": encoder_state},
            rotation_loss,
        )

    return AmortiseStep(optimizers=optimizers, sample=sample, loss=loss, step=step, encoder_step=encoder_step)


def amortise(
    spec: PoseInitSpec,
    model_spec: model.ModelSpec,
    variables: model.Variables,
    frames: np.ndarray,
    targets: np.ndarray,
    *,
    key: jax.Array,
    show_progress: bool = True,
) -> tuple[model.Variables, dict]:
    """Trains the encoder to regress ``targets`` and the decoder to draw ``frames`` from them.

    ``loss = mean sqrt(|R_enc(I) - R*|_F^2 + eps) + mean (D(R*) - I)^2``. The encoder's
    term is the chordal distance (``2 sqrt(2) sin(theta / 2)``), an L1 loss in the angle:
    a frame whose pose one image cannot tell (a cube seen face-on, up to its four-fold
    symmetry) costs the regression its angle, not its square, so it pulls the other
    frames' fit less (BUILD_NOTES.md, "Learning: pose discovery", measured with the
    geodesic angle itself, whose gradient is unbounded at zero; the chord is smooth).
    Both learning rates decay on a cosine from ``spec.amortise_learning_rate`` to 1 % of
    it. After ``spec.amortise_steps`` of that loss the encoder regresses alone for
    ``spec.amortise_encoder_steps`` more (at about 1.6 times the steps a second: the
    decoder is most of a step's cost), its decay spanning both phases, the decoder's
    the first; the fine-tuning trains the decoder further. With
    ``spec.roll_augmentation`` the encoder's frames (and targets) are rolled by a random
    angle (`so3jax.augment`); the decoder always learns unrolled frames, since a bilinear
    roll is a render only to about 1e-3 of pixel MSE. The step is
    `make_amortise_step`'s (``step``, then ``encoder_step``); step ``i`` of either phase
    draws its batch with ``fold_in(key, i)``.

    Args:
      spec: sizes.
      model_spec: the model's spec.
      variables: initial model variables (`so3jax.model.init_variables`).
      frames: ``(N, T, H, W, 3)`` uint8 trajectories (`make_amortise_step`).
      targets: ``(N, T, 3, 3)`` their rotations.
      key: PRNG key of the batches and the roll angles.
      show_progress: progress bar.

    Returns:
      ``(variables, {"rotation_loss_rad", "reconstruction_mse"})``: the last 100 steps'
      mean angle between encoded and target rotations, and the decoder's mean MSE over
      the last 100 steps that trained it (absent without such steps).
    """
    amortise_step = make_amortise_step(spec, model_spec, variables, frames, targets)
    params, batch_stats, opt_state = amortise_step.start(variables)
    joint, total = spec.amortise_steps, spec.amortise_steps + spec.amortise_encoder_steps
    angles, errors = [], []  # (step, value), every 50th step and the last 100 of each phase
    progress = tqdm(range(total), desc="amortise", unit="step", disable=not show_progress)
    for index in progress:
        step_key = jax.random.fold_in(key, index)
        logged = index % 50 == 0 or joint - 100 <= index < joint or index >= total - 100
        if index < joint:
            params, batch_stats, opt_state, rotation_loss, reconstruction = amortise_step.step(
                params, batch_stats, opt_state, step_key
            )
            if logged:
                errors.append((index, float(reconstruction)))
        else:
            params, batch_stats, opt_state, rotation_loss = amortise_step.encoder_step(
                params, batch_stats, opt_state, step_key
            )
        if logged:
            angles.append((index, float(rotation_loss)))
            progress.set_postfix(angle=f"{angles[-1][1]:.3f}", **({"mse": f"{errors[-1][1]:.4f}"} if errors else {}))
    figures = {"rotation_loss_rad": _tail_mean(angles, total)}
    if errors:
        figures["reconstruction_mse"] = _tail_mean(errors, joint)
    return {"params": {**variables["params"], **params}, "batch_stats": batch_stats}, figures


def _tail_mean(history: list[tuple[int, float]], end: int) -> float:
    """The mean of ``history``'s values over its steps in ``[end - 100, end)`` (else its last; nan if empty)."""
    tail = [value for step, value in history if end - 100 <= step < end] or [value for _, value in history[-1:]]
    return float(np.mean(tail)) if tail else float("nan")


def _fit_labels(
    spec: PoseInitSpec, observed: np.ndarray, inertia_matrix: np.ndarray, *, show_progress: bool = False
) -> trajectory_fit.TrajectoryFit:
    """Rigid-body rollouts through ``observed`` poses, ``J`` held at ``inertia_matrix`` or,
    with ``spec.label_fit_inertia``, fitted from it (one start): the label and relabel fits."""
    fit_spec = dataclasses.replace(spec.fit, fit_inertia=spec.label_fit_inertia, inertia_starts=1)
    start = trajectory_fit.initial_params(observed, inertia_matrix)
    return trajectory_fit.fit_trajectories(observed, fit_spec, params=start, show_progress=show_progress)


def encode_trajectories(
    model_spec: model.ModelSpec, variables: model.Variables, frames: np.ndarray, *, chunk: int = 8
) -> np.ndarray:
    """The encoder's rotation of every frame that has its context, trajectory by trajectory.

    Args:
      model_spec: the model's spec (its ``encoder_context``).
      variables: model variables (the encoder's statistics in inference mode).
      frames: ``(N, T, H, W, 3)`` uint8 trajectories.
      chunk: trajectories an encoder call.

    Returns:
      ``(N, T - c, 3, 3)`` float32 rotations of frames ``c .. T - 1``, ``c =
      model_spec.context_frames`` (`so3jax.model.encode_sequence`).
    """

    @jax.jit
    def encode(variables, block):
        return model.encode_sequence(model_spec, variables, block.astype(jnp.float32) / 255.0)[0]

    return np.concatenate(
        [
            np.asarray(encode(variables, jnp.asarray(frames[begin : begin + chunk])))
            for begin in range(0, len(frames), chunk)
        ]
    ).astype(np.float32)


def relabel(
    spec: PoseInitSpec,
    model_spec: model.ModelSpec,
    variables: model.Variables,
    frames: np.ndarray,
    labels: np.ndarray,
    inertia_matrix: np.ndarray,
    *,
    kept: int = 0,
    key: jax.Array,
    show_progress: bool = True,
) -> tuple[model.Variables, np.ndarray, np.ndarray, dict]:
    """Rounds of self-training: the encoder's own rigid-body fits become its labels.

    Each of ``spec.relabel_rounds`` rounds encodes every trajectory (`encode_trajectories`;
    the ``c`` frames before the encoder's context keep their labels), fits a rigid-body
    rollout through each with `so3jax.trajectory_fit` (a Cauchy loss, ``J`` held at
    ``inertia_matrix``, or fitted from it with ``spec.label_fit_inertia``), and regresses
    the encoder alone onto those rollouts for ``spec.relabel_encoder_steps`` (`amortise`
    with no joint phase, peak ``spec.relabel_learning_rate``; round ``r``'s batches from
    ``fold_in(key, r)``). The encoder learns from every trajectory at once, so a
    trajectory whose grid path went astray in places is encoded from what the others
    taught it; the fit through its encodings smooths the encoder's own jumps where one
    frame cannot tell the pose. The decoder is left as it is.

    Args:
      spec: sizes (``relabel_*``, ``fit``, ``label_fit_inertia``, ``amortise_batch``).
      model_spec: the model's spec.
      variables: the amortised model variables.
      frames: ``(N, T, H, W, 3)`` uint8 labelled trajectories.
      labels: ``(N, T, 3, 3)`` their current labels.
      inertia_matrix: ``(3, 3)`` the ``J`` the fits hold (or start from).
      kept: the first ``kept`` trajectories keep their labels (the searched ones, which
        the photometric refinement fitted better) but are still learnt from; with none
        left to relabel the stage does nothing.
      key: PRNG key of the batches.
      show_progress: progress bars.

    Returns:
      ``(variables, labels, J, figures)``: the variables after the last round (``J``
      written into them when fitted), its labels, the ``J`` they obey, and
      ``{"rounds": [...]}``, each round's ``{"fit_median_rad", "label_change_median_rad",
      "rotation_loss_rad"}``: the median angle of the encodings to their fit, of the new
      labels to the old, and the regression's mean angle over its last 100 steps.
    """
    labels = np.asarray(labels, np.float32)
    inertia_matrix = np.asarray(inertia_matrix, np.float64)
    context = model_spec.context_frames
    phase = dataclasses.replace(
        spec, amortise_steps=0, amortise_encoder_steps=spec.relabel_encoder_steps,
        amortise_learning_rate=spec.relabel_learning_rate,
    )  # fmt: skip
    rounds = []
    if kept >= len(labels):  # every trajectory was searched: nothing to relabel
        return variables, labels, inertia_matrix, {"rounds": rounds}
    for index in range(spec.relabel_rounds):
        observed = labels.copy()
        observed[kept:, context:] = encode_trajectories(model_spec, variables, frames[kept:])
        fit = _fit_labels(spec, observed[kept:], inertia_matrix, show_progress=show_progress)
        change = np.swapaxes(fit.rotations, -1, -2) @ labels[kept:]
        labels = np.concatenate([labels[:kept], fit.rotations]).astype(np.float32)
        if spec.label_fit_inertia:
            inertia_matrix = physical_inertia(fit.inertia)
            variables = {**variables, "params": {**variables["params"],
                         "inertia": inertia.params_from_spd(jnp.asarray(inertia_matrix, jnp.float32))}}  # fmt: skip
        variables, figures = amortise(
            phase, model_spec, variables, frames, labels, key=jax.random.fold_in(key, index),
            show_progress=show_progress,
        )  # fmt: skip
        rounds.append({
            "fit_median_rad": float(np.median(fit.residual_rad[:, context:])),
            "label_change_median_rad": float(np.median(np.asarray(so3.rotation_angle(jnp.asarray(change))))),
            "rotation_loss_rad": figures["rotation_loss_rad"],
        })  # fmt: skip
    return variables, labels, inertia_matrix, {"rounds": rounds}


def run_pose_init(
    spec: PoseInitSpec,
    model_spec: model.ModelSpec,
    variables: model.Variables,
    train_images: np.ndarray,
    camera: splats.Camera,
    *,
    key: jax.Array,
    cache_dir: pathlib.Path,
    show_progress: bool = True,
    log: Callable[[str], None] = print,
) -> tuple[model.Variables, dict]:
    """Stages 1-5 of the module docstring, each cached in ``cache_dir``.

    ``report.json`` records the settings each cached stage was made with
    (`stage_settings`); a stage whose settings differ from ``spec``'s (or from the
    training frames') is computed again, and so is every later one, with a line to
    ``log`` naming the changed fields. A cache from before settings were recorded is
    reused as it is.

    Args:
      spec: sizes of the stages.
      model_spec: the model's spec (time in frames or seconds: ``J`` is scale-free).
      variables: freshly initialised model variables.
      train_images: ``(N, T, H, W, 3)`` uint8 frames of the training split.
      camera: the datasets' camera.
      key: PRNG key; split into one key a stage.
      cache_dir: where each stage's result is kept.
      show_progress: progress bars.
      log: called with one line per finished stage.

    Returns:
      ``(variables, report)``: the model variables to fine-tune (``params["inertia"]``
      holds the fitted ``J``), and a JSON-ready summary of every stage.
    """
    cache_dir = pathlib.Path(cache_dir)
    search_key, refine_key, amortise_key = jax.random.split(key, 3)
    num_train, num_frames = train_images.shape[:2]
    searched = min(spec.search_trajectories, num_train)
    report_path = cache_dir / "report.json"
    report = json.loads(report_path.read_text()) if report_path.is_file() else {}
    settings = stage_settings(spec, train_images, encoder_context=model_spec.encoder_context)
    recompute = False  # once a stage is computed, every later stage is too

    def finish(stage: str, seconds: float, **figures):
        nonlocal recompute
        recompute = True
        report[stage] = {"seconds": round(seconds, 1), **figures, "settings": settings[stage]}
        atomic.write_bytes(report_path, (json.dumps(report, indent=2) + "\n").encode())
        log(f"pose init: {stage} done in {seconds:.0f} s " + json.dumps(figures))

    def cached(stage: str, load: Callable[[], object]):
        """The stage's cached result, or None when it is missing or out of date."""
        if recompute:
            return None
        result = load()
        recorded = report.get(stage, {}).get("settings")
        if result is not None and recorded is not None and recorded != settings[stage]:
            log(
                f"pose init: {stage} in {cache_dir} was made with other settings "
                f"({', '.join(_changed_fields(recorded, settings[stage]))}); computing it and every later stage again"
            )
            return None
        return result

    frames = np.asarray(train_images[:searched], np.float32) / 255.0
    stage = cached("search", lambda: _load_arrays(cache_dir / "search.npz"))
    if stage is None:
        tick = time.perf_counter()
        found = pose_search.discover_poses(
            frames, camera, spec.search, key=search_key, show_progress=show_progress, log=log
        )
        stage = {"rotations": found.rotations, "fit_mse": found.fit_mse, **_body_arrays(found.body)}
        _save_arrays(cache_dir / "search.npz", **stage)
        finish("search", time.perf_counter() - tick, trajectories=searched, fit_mse=float(found.fit_mse[-1]))

    refined = cached("refine", lambda: _load_arrays(cache_dir / "refine.npz"))
    if refined is None:
        tick = time.perf_counter()
        fit = trajectory_fit.fit_trajectories(stage["rotations"], spec.fit, show_progress=show_progress)
        result = pose_search.refine_trajectories(
            body_from_arrays(stage), fit.params, stage["rotations"][:, 0], frames, camera,
            steps=spec.refine_steps, batch=spec.refine_batch, learning_rate=spec.refine_learning_rate,
            body_learning_rate=spec.refine_body_learning_rate, key=refine_key, show_progress=show_progress,
        )  # fmt: skip
        refined = {
            "rotations": result.rotations, "inertia": result.inertia, "fit_mse": result.fit_mse,
            **_body_arrays(result.body),
        }  # fmt: skip
        _save_arrays(cache_dir / "refine.npz", **refined)
        finish(
            "refine", time.perf_counter() - tick, pose_fit_median_rad=float(np.median(fit.residual_rad)),
            fit_mse=float(result.fit_mse), normalised_moments=np.linalg.eigvalsh(result.inertia).tolist(),
        )  # fmt: skip
    body, fitted_inertia = body_from_arrays(refined), physical_inertia(refined["inertia"])

    labelled = cached("label", lambda: _load_arrays(cache_dir / "label.npz"))
    if labelled is None:
        tick = time.perf_counter()
        count = num_train if spec.label_trajectories <= 0 else min(spec.label_trajectories, num_train)
        rotations, labelled = [refined["rotations"]], {"count": np.asarray(count)}
        if count > searched:
            search = pose_search.PoseSearch(spec.search, camera, train_images.shape[2])
            grid_rotations, templates = [], search.templates(body)
            chunk = 32
            for begin in tqdm(range(searched, count, chunk), desc="label", unit="chunk", disable=not show_progress):
                block = jnp.asarray(train_images[begin : min(begin + chunk, count)], jnp.float32) / 255.0
                indices = search.assign(body, block, templates=templates)
                grid_rotations.append(search.grid.rotations[np.asarray(indices)])
            observed = np.concatenate(grid_rotations).astype(np.float32)
            fit = _fit_labels(spec, observed, fitted_inertia)  # J held at the refinement's, or fitted from it
            rotations.append(fit.rotations)
            if spec.label_fit_inertia:
                labelled["inertia"] = fit.inertia
        labelled["rotations"] = np.concatenate(rotations).astype(np.float32)
        _save_arrays(cache_dir / "label.npz", **labelled)
        figures = (
            {"normalised_moments": np.linalg.eigvalsh(labelled["inertia"]).tolist()} if "inertia" in labelled else {}
        )
        finish("label", time.perf_counter() - tick, trajectories=int(count), **figures)
    count = int(labelled["count"])
    if "inertia" in labelled:  # the label stage's own fit of J
        fitted_inertia = physical_inertia(labelled["inertia"])

    amortised_path = cache_dir / "amortised.msgpack"
    amortised = cached("amortise", lambda: amortised_path.read_bytes() if amortised_path.is_file() else None)
    if amortised is not None:
        variables = flax.serialization.from_bytes(variables, amortised)
    else:
        tick = time.perf_counter()
        labelled_frames = np.asarray(train_images[:count])
        variables, figures = amortise(
            spec,
            model_spec,
            variables,
            labelled_frames,
            labelled["rotations"],
            key=amortise_key,
            show_progress=show_progress,
        )
        # physical_inertia has unit trace: in frames, pi = J Omega stays O(0.1).
        variables["params"]["inertia"] = inertia.params_from_spd(jnp.asarray(fitted_inertia, jnp.float32))
        variables = jax.tree.map(np.asarray, variables)
        atomic.write_bytes(amortised_path, flax.serialization.to_bytes(variables))
        drawn = labelled_frames.shape[0] * (labelled_frames.shape[1] - model_spec.context_frames)
        finish("amortise", time.perf_counter() - tick, frames=int(drawn), **figures)
    if spec.relabel_rounds <= 0:
        return variables, report

    relabelled_path = cache_dir / "relabelled.msgpack"
    relabelled = cached("relabel", lambda: relabelled_path.read_bytes() if relabelled_path.is_file() else None)
    if relabelled is not None:
        return flax.serialization.from_bytes(variables, relabelled), report
    tick = time.perf_counter()
    variables, rotations, relabel_inertia, figures = relabel(
        spec, model_spec, variables, np.asarray(train_images[:count]), labelled["rotations"], fitted_inertia,
        kept=min(searched, count), key=jax.random.fold_in(key, 3), show_progress=show_progress,
    )  # fmt: skip
    variables = jax.tree.map(np.asarray, variables)
    # The labels first, the variables last: a cache is whole when its variables exist.
    _save_arrays(cache_dir / "relabel.npz", rotations=rotations, inertia=relabel_inertia, count=np.asarray(count))
    atomic.write_bytes(relabelled_path, flax.serialization.to_bytes(variables))
    finish("relabel", time.perf_counter() - tick, **figures)
    return variables, report
