"""The training loop, and the one place where a ConfigDict is unpacked.

`train_and_evaluate(config, workdir)` loads the dataset, splits it by trajectory,
builds the model, the optimiser and the jitted steps from plain typed arguments, and
trains data-parallel over every device: a 1-D mesh ``("data",)``, each batch split over
it, parameters replicated (`jax.sharding`). The dataset's training frames live on the
devices; windows are cut out inside jit. Re-running with the same workdir resumes from
the newest checkpoint with the optimiser state, the inertia and the step restored; the
batch order is a function of the step (`so3jax.windows.WindowOrder`), so the resumed run
sees exactly the batches the uninterrupted one would.
"""

import contextlib
import dataclasses
import json
import logging
import math
import pathlib
import time
from collections.abc import Callable

import jax
import ml_collections
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P
from tqdm.auto import tqdm

from so3jax import (
    data,
    decoder_refit,
    evaluate,
    inertia,
    model,
    networks,
    pose_init,
    pose_search,
    splats,
    train_step,
    trajectory_fit,
    windows,
)
from so3jax.checkpoints import CheckpointError, RunCheckpoints
from so3jax.losses import LossWeights
from so3jax.metrics_log import MetricsLog
from so3jax.model import ModelSpec
from so3jax.networks import DECODER_KINDS
from so3jax.workdir_lock import hold_workdir

# Images per chunk of the convolution blocks on CPU (BUILD_NOTES.md, "Speed").
CPU_CONV_CHUNK_SIZE = 80


class NonFiniteLossError(FloatingPointError):
    """A loss term or the gradient was NaN or infinite; names the step and the culprits."""


@dataclasses.dataclass(frozen=True)
class LoopSpec:
    """Lengths and intervals of a training run (unpacked from ``config.training``).

    ``seq_len`` is the length of the windows cut: ``config.training.seq_len`` and the
    encoder's leading context frames (`so3jax.model.ModelSpec.context_frames`).
    """

    batch_size: int
    seq_len: int
    total_steps: int
    log_every: int
    eval_every: int
    checkpoint_every: int
    keep_checkpoints: int
    val_windows: int
    seed: int


_CHOICES = {
    "model.decoder_kind": DECODER_KINDS,
    "model.dynamics": ("lie_poisson", "lstm", "neural_ode"),
    "model.time_unit": ("seconds", "frames"),
    "model.solver": ("rk4", "tsit5", "dopri5"),
    "model.conv_impl": ("auto", "xla", "matmul_vjp"),
    "model.pool_impl": ("auto", "xla", "mask_vjp"),
    "optimizer.lr_schedule": ("constant", "cosine"),
}
_POSITIVE = (
    "training.batch_size", "training.log_every", "training.eval_every", "training.checkpoint_every",
    "training.keep_checkpoints", "optimizer.learning_rate_networks", "optimizer.learning_rate_dynamics",
    "model.ray_decoder_width", "model.ray_decoder_depth",
)  # fmt: skip
_NON_NEGATIVE = (
    "training.val_windows",
    "recipe.ae_warmup_steps",
    "recipe.dynamics_ramp_steps",
    "model.ray_decoder_octaves",
    "optimizer.lr_warmup_steps",
)


def validate_config(config: ml_collections.ConfigDict) -> None:
    """Checks every training field for a valid value, before any work starts.

    Raises:
      ValueError: naming the first bad field, its value and what it should be.
    """

    def get(path):
        section, field = path.split(".")
        return config[section][field]

    for path, choices in _CHOICES.items():
        if get(path) not in choices:
            raise ValueError(f"config.{path} must be one of {choices}, got {get(path)!r}")
    for path in _POSITIVE:
        if not (get(path) > 0 and math.isfinite(get(path))):
            raise ValueError(f"config.{path} must be positive and finite, got {get(path)!r}")
    for path in _NON_NEGATIVE:
        if not get(path) >= 0:
            raise ValueError(f"config.{path} must be non-negative, got {get(path)!r}")
    model.check_spec_fields(
        lambda field: config.model.get(field, model.SPEC_DEFAULTS[field]), name=lambda f: f"config.model.{f}"
    )
    substeps = config.model.get("rk4_substeps", 1)
    if not (isinstance(substeps, int) and substeps >= 1):
        raise ValueError(f"config.model.rk4_substeps must be a positive integer, got {substeps!r}")
    if substeps != 1 and config.model.solver != "rk4":
        raise ValueError(f"config.model.rk4_substeps applies to config.model.solver='rk4', got {config.model.solver!r}")
    state_frames = config.model.get("initial_state_frames", 2)
    if config.training.seq_len < state_frames + 1:
        raise ValueError(
            f"config.training.seq_len must be at least {state_frames + 1} ({state_frames} frames condition, 1 is "
            f"predicted), got {config.training.seq_len}"
        )
    windows.parse_curriculum(config.recipe.seq_len_curriculum, config.training.seq_len, conditioning=state_frames)
    num_steps = config.training.num_steps
    if not (num_steps > 0 or num_steps == -1):
        raise ValueError(
            f"config.training.num_steps must be positive, or -1 to train config.training.num_epochs epochs; got {num_steps!r}"
        )
    if num_steps == -1 and not (config.training.num_epochs > 0 and math.isfinite(config.training.num_epochs)):
        raise ValueError(
            "config.training.num_steps is -1 (train config.training.num_epochs epochs), so config.training.num_epochs "
            f"must be positive and finite; got {config.training.num_epochs!r}"
        )
    for name in LossWeights._fields:
        weight = config.loss_weights[name]
        if not (np.isfinite(weight) and weight >= 0):
            raise ValueError(f"config.loss_weights.{name} must be finite and non-negative, got {weight!r}")
    initial = np.asarray(config.model.initial_inertia, dtype=float)
    if initial.shape != (3,) or not np.all(initial > 0) or not np.all(np.isfinite(initial)):
        raise ValueError(
            f"config.model.initial_inertia must be 3 positive principal moments, got {config.model.initial_inertia!r}"
        )
    low, middle, high = np.sort(initial)
    if low + middle < high * (1 - 1e-6):
        raise ValueError(
            f"config.model.initial_inertia {tuple(config.model.initial_inertia)} breaks the triangle inequality "
            f"J1 + J2 >= J3 of every real body ({low:g} + {middle:g} < {high:g}); choose moments with each at most "
            "the sum of the other two, e.g. (1.0, 1.0, 1.0)"
        )
    context = config.model.get("encoder_context", 1)
    # The method's conditioning frames and the encoder's context before each (so3jax.evaluate).
    method_frames = evaluate.method_frames(config.model.dynamics, state_frames)
    if config.get("eval") is not None and method_frames + context - 1 > config.eval.first_scored_frame:
        with_state = f" with config.model.initial_state_frames={state_frames}" if state_frames != 2 else ""
        raise ValueError(
            f"config.model.encoder_context ({context}){with_state} needs {method_frames + context - 1} frames before "
            f"the first scored one with config.model.dynamics={config.model.dynamics!r}, but "
            f"config.eval.first_scored_frame is {config.eval.first_scored_frame}; use an encoder_context of at most "
            f"{config.eval.first_scored_frame - method_frames + 1}"
        )
    if config.get("pose_init") is not None and config.pose_init.enabled:
        for field in ("search_trajectories", "grid_size", "num_neighbours", "num_splats", "search_rounds",
                      "search_restarts", "amortise_batch"):  # fmt: skip
            if not int(config.pose_init[field]) > 0:
                raise ValueError(f"config.pose_init.{field} must be positive, got {config.pose_init[field]!r}")
        for field in ("label_trajectories", "refine_steps", "amortise_steps", "amortise_encoder_steps",
                      "search_restart_rounds", "relabel_rounds", "relabel_encoder_steps"):  # fmt: skip
            if not int(config.pose_init[field]) >= 0:
                raise ValueError(f"config.pose_init.{field} must be non-negative, got {config.pose_init[field]!r}")
        rate = config.pose_init.relabel_learning_rate
        if not (np.isfinite(rate) and rate > 0):
            raise ValueError(f"config.pose_init.relabel_learning_rate must be finite and positive, got {rate!r}")
        if not config.pose_init.num_neighbours <= config.pose_init.grid_size:
            raise ValueError("config.pose_init.num_neighbours must not exceed config.pose_init.grid_size")
        if not (np.isfinite(config.pose_init.smoothness_weight) and config.pose_init.smoothness_weight >= 0):
            raise ValueError(
                f"config.pose_init.smoothness_weight must be finite and non-negative, got {config.pose_init.smoothness_weight!r}"
            )
    refit = decoder_refit_spec_from_config(config)  # its own fields' checks
    pose_first = config.get("pose_init") is not None and bool(config.pose_init.enabled)
    if refit is not None and refit.rigid_rounds and refit.rigid_start == "labels" and not pose_first:
        raise ValueError(
            "config.decoder_refit.rigid_start='labels' starts the windows from the pose-first stage's labels, "
            "which needs config.pose_init.enabled; use 'middle' or 'trajectory' without it"
        )
    rolls = int(config.model.get("initial_state_fit_rolls", 1))
    if rolls > 1 and not pose_first:
        raise ValueError(
            f"config.model.initial_state_fit_rolls={rolls} draws the decoder at R_z(k pi/2) R, the frame rolled k "
            "quarter turns only where the latent's world frame is the camera's, which the pose-first stage's "
            "search through the scene's camera gives; needs config.pose_init.enabled"
        )
    size_problem = networks.image_size_problem(config.dataset.generation.image_size, config.model.decoder_kind)
    if size_problem:
        raise ValueError(
            f"config.dataset.generation.image_size={config.dataset.generation.image_size} does not suit "
            f"config.model.decoder_kind={config.model.decoder_kind!r}: {size_problem}; change one of them "
            "(config.model.decoder_kind='ray' takes any size)"
        )
    fractions = (config.dataset.test_fraction, config.dataset.val_fraction)
    if not (0 <= fractions[0] < 1 and 0 <= fractions[1] < 1 and sum(fractions) < 1):
        raise ValueError(
            f"config.dataset.test_fraction and val_fraction must be in [0, 1) with sum < 1, got {fractions}"
        )


def model_spec_from_config(config: ml_collections.ConfigDict, dataset: data.RigidBodyDataset) -> ModelSpec:
    """The `ModelSpec` of a config on a dataset (image size and dt come from the data)."""
    time_unit = config.model.time_unit
    if time_unit not in ("seconds", "frames"):
        raise ValueError(f"config.model.time_unit must be 'seconds' or 'frames', got {time_unit!r}")
    on_cpu = jax.default_backend() == "cpu"
    conv_impl = config.model.conv_impl if config.model.conv_impl != "auto" else ("matmul_vjp" if on_cpu else "xla")
    pool_impl = config.model.pool_impl if config.model.pool_impl != "auto" else ("mask_vjp" if on_cpu else "xla")
    chunk_size = int(config.model.conv_chunk_size)
    chunk_size = (CPU_CONV_CHUNK_SIZE if on_cpu else 0) if chunk_size < 0 else chunk_size
    return ModelSpec(
        conv_chunk_size=chunk_size,
        conv_impl=conv_impl,
        pool_impl=pool_impl,
        image_size=int(dataset.images.shape[2]),
        decoder_kind=config.model.decoder_kind,
        frame_dt=float(dataset.metadata["dt"]) if time_unit == "seconds" else 1.0,
        solver=config.model.solver,
        rk4_substeps=int(config.model.get("rk4_substeps", 1)),
        initial_inertia=tuple(float(x) for x in config.model.initial_inertia),
        dynamics=config.model.dynamics,
        unpool_with_ground_truth_indices=bool(config.model.unpool_with_ground_truth_indices),
        ray_decoder_width=int(config.model.ray_decoder_width),
        ray_decoder_depth=int(config.model.ray_decoder_depth),
        ray_decoder_octaves=int(config.model.ray_decoder_octaves),
        decoder_input_octaves=int(config.model.get("decoder_input_octaves", 0)),
        decoder_hidden=tuple(int(n) for n in config.model.get("decoder_hidden", networks.PAPER_DECODER_HIDDEN)),
        encoder_context=int(config.model.get("encoder_context", 1)),
        initial_state_frames=int(config.model.get("initial_state_frames", 2)),
        initial_state_fit_steps=int(config.model.get("initial_state_fit_steps", 0)),
        initial_state_symmetry_check=bool(config.model.get("initial_state_symmetry_check", False)),
        initial_state_consensus_angle=float(config.model.get("initial_state_consensus_angle", 0.0)),
        initial_state_consensus_starts=tuple(float(a) for a in config.model.get("initial_state_consensus_starts", ())),
        initial_state_pair_starts=int(config.model.get("initial_state_pair_starts", 0)),
        initial_state_fit_rolls=int(config.model.get("initial_state_fit_rolls", 1)),
    )


def pose_init_spec_from_config(config: ml_collections.ConfigDict) -> pose_init.PoseInitSpec:
    """The `so3jax.pose_init.PoseInitSpec` of ``config.pose_init``."""
    fields = config.pose_init
    search = pose_search.SearchSpec(
        grid_size=int(fields.grid_size), num_neighbours=int(fields.num_neighbours), num_splats=int(fields.num_splats),
        rounds=int(fields.search_rounds), smoothness_weight=float(fields.smoothness_weight),
        restarts=int(fields.search_restarts), restart_rounds=int(fields.search_restart_rounds),
    )  # fmt: skip
    return pose_init.PoseInitSpec(
        search=search, fit=trajectory_fit.FitSpec(), search_trajectories=int(fields.search_trajectories),
        label_trajectories=int(fields.label_trajectories), label_fit_inertia=bool(fields.label_fit_inertia),
        refine_steps=int(fields.refine_steps),
        amortise_steps=int(fields.amortise_steps), amortise_batch=int(fields.amortise_batch),
        amortise_encoder_steps=int(fields.amortise_encoder_steps),
        roll_augmentation=bool(fields.roll_augmentation), relabel_rounds=int(fields.relabel_rounds),
        relabel_encoder_steps=int(fields.relabel_encoder_steps),
        relabel_learning_rate=float(fields.relabel_learning_rate),
    )  # fmt: skip


def decoder_refit_spec_from_config(config: ml_collections.ConfigDict) -> decoder_refit.RefitSpec | None:
    """The `so3jax.decoder_refit.RefitSpec` of ``config.decoder_refit`` (None: no refit).

    Raises:
      ValueError: naming the first bad field of ``config.decoder_refit``.
    """
    fields = config.get("decoder_refit")
    if fields is None:
        return None
    values = {}
    defaults = decoder_refit.RefitSpec()
    for field, name, minimum in (
        ("steps", "steps", 0),
        ("batch_size", "batch", 1),
        ("checkpoint_every", "checkpoint_every", 1),
        ("rigid_rounds", "rigid_rounds", 0),
        ("rigid_steps", "rigid_steps", 1),
        ("rigid_window", "rigid_window", decoder_refit.STATE_FRAMES),
        ("rigid_stride", "rigid_stride", 1),
        ("rigid_fit_steps", "rigid_fit_steps", 0),
        ("encoder_steps", "encoder_steps", 0),
    ):
        value = fields.get(field, getattr(defaults, name))
        if not (isinstance(value, int) and not isinstance(value, bool) and value >= minimum):
            kind = {0: "a non-negative integer", 1: "a positive integer"}.get(minimum, f"an integer >= {minimum}")
            raise ValueError(f"config.decoder_refit.{field} must be {kind}, got {value!r}")
        values[name] = value
    for field in ("learning_rate", "rigid_learning_rate", "encoder_learning_rate"):
        rate = fields.get(field, getattr(defaults, field))
        if not (isinstance(rate, int | float) and not isinstance(rate, bool) and math.isfinite(rate) and rate > 0):
            raise ValueError(f"config.decoder_refit.{field} must be finite and positive, got {rate!r}")
        values[field] = float(rate)
    angle = fields.get("rigid_max_angle", defaults.rigid_max_angle)
    if not (isinstance(angle, int | float) and not isinstance(angle, bool) and 0 < angle <= math.pi):
        raise ValueError(f"config.decoder_refit.rigid_max_angle must be in (0, pi] radians, got {angle!r}")
    values["rigid_max_angle"] = float(angle)
    start = fields.get("rigid_start", defaults.rigid_start)
    if start not in decoder_refit.RIGID_STARTS:
        *others, last = (repr(name) for name in decoder_refit.RIGID_STARTS)
        choices = f"{', '.join(others)} or {last}"
        raise ValueError(f"config.decoder_refit.rigid_start must be {choices}, got {start!r}")
    values["rigid_start"] = start
    if values["encoder_steps"] and not values["rigid_rounds"]:
        raise ValueError(
            f"config.decoder_refit.encoder_steps={values['encoder_steps']} regresses the encoder onto the last "
            "rigid-body round's labels, but config.decoder_refit.rigid_rounds is 0: set rigid_rounds >= 1 or "
            "encoder_steps = 0"
        )
    if values["steps"] == 0 and values["rigid_rounds"] == 0:
        return None
    return decoder_refit.RefitSpec(**values)


def recipe_from_config(config: ml_collections.ConfigDict, total_steps: int) -> train_step.Recipe:
    """The `Recipe` (loss weights, warm-up, learning rates) of a config."""
    pose_first = config.get("pose_init") is not None and bool(config.pose_init.enabled)
    return train_step.Recipe(
        weights=LossWeights(**{name: float(config.loss_weights[name]) for name in LossWeights._fields}),
        ae_warmup_steps=int(config.recipe.ae_warmup_steps),
        dynamics_ramp_steps=int(config.recipe.dynamics_ramp_steps),
        learning_rate_networks=float(config.optimizer.learning_rate_networks),
        learning_rate_dynamics=float(config.optimizer.learning_rate_dynamics),
        lr_schedule=config.optimizer.lr_schedule,
        lr_warmup_steps=int(config.optimizer.lr_warmup_steps),
        total_steps=total_steps,
        hold_dynamics=pose_first and bool(config.pose_init.get("hold_inertia", False)),
        hold_encoder=pose_first and bool(config.pose_init.get("hold_encoder", False)),
    )


def _to_global(host_array: np.ndarray, sharding: NamedSharding) -> jax.Array:
    # One path for one process and many: each process supplies the shards it holds.
    host_array = np.asarray(host_array)
    return jax.make_array_from_callback(host_array.shape, sharding, lambda index: host_array[index])


def _host(value) -> np.ndarray:
    # Replicated values: any local shard is the whole value (also in multi-host runs).
    return np.asarray(value.addressable_data(0)) if isinstance(value, jax.Array) else np.asarray(value)


def _check_finite(state: train_step.TrainState) -> None:
    first_bad = int(_host(state.first_nonfinite_step))
    if first_bad >= 0:
        culprits = ", ".join(train_step.nonfinite_culprits(int(_host(state.nonfinite_mask))))
        raise NonFiniteLossError(
            f"non-finite {culprits} at step {first_bad}; training stopped, the parameters of step {first_bad} "
            "(before the bad update) are kept and the last checkpoint written before it is the last good one"
        )


def check_dataset_inertia(dataset: data.RigidBodyDataset, path: str, notify: Callable[[str], None]) -> None:
    """Warns when a dataset's J is not one of a real body (made with ``allow_nonphysical_inertia``).

    Args:
      dataset: the loaded dataset.
      path: its directory, for the message.
      notify: receives the warning.
    """
    true_inertia = np.linalg.inv(dataset.inverse_inertia)
    try:
        inertia.validate_inertia(0.5 * (true_inertia + true_inertia.T), name=f"the J of dataset {path}", strict=True)
    except ValueError as error:
        eigenvalues = np.linalg.eigvalsh(0.5 * (true_inertia + true_inertia.T))
        moments = eigenvalues / eigenvalues.sum()  # float64: the figures the log will show, rounded
        notify(
            f"warning: {error}. It was made with allow_nonphysical_inertia; the learned J is a physical one and "
            f"cannot match it, and the true_normalised_moments logged, {np.round(moments, 4).tolist()}, are those "
            "of this non-physical J"
        )


def train_and_evaluate(
    config: ml_collections.ConfigDict,
    workdir: str | pathlib.Path,
    *,
    notify: Callable[[str], None] = logging.warning,
) -> train_step.TrainState:
    """Trains (or resumes training of) the model a config describes.

    The workdir is locked for the run (`so3jax.workdir_lock`); a resumed run says from
    which step, a finished one that it only writes the autoencoder report.

    Args:
      config: a config from ``experiments/configs``; ``config.dataset.path`` must name a
        dataset directory on disk (``experiments.run`` generates it when missing).
      workdir: directory for checkpoints, ``metrics.jsonl`` and TensorBoard events.
      notify: receives the lines a user should read (resume point, skipped checkpoints,
        repaired metrics, warnings about the dataset).

    With ``config.decoder_refit.steps > 0`` the decoder is then refitted alone
    (`so3jax.decoder_refit`, cached and resumable in ``WORKDIR/decoder_refit``): the
    checkpoints keep the fine-tuning's state, and `so3jax.report.restore_variables` puts
    the refitted decoder onto the checkpoint it started from.

    Returns:
      The final train state (with the refitted decoder, if any).
    """
    validate_config(config)
    workdir = pathlib.Path(workdir)
    dataset = data.load_dataset(config.dataset.path)
    check_dataset_inertia(dataset, config.dataset.path, notify)
    size_problem = networks.image_size_problem(int(dataset.images.shape[2]), config.model.decoder_kind)
    if size_problem:
        raise ValueError(
            f"dataset {config.dataset.path} has {dataset.images.shape[2]}x{dataset.images.shape[3]} frames and "
            f"config.model.decoder_kind={config.model.decoder_kind!r}: {size_problem}; regenerate the data with another "
            "image_size or use config.model.decoder_kind='ray'"
        )
    num_trajectories, num_frames = dataset.images.shape[:2]
    splits = windows.split_trajectories(
        num_trajectories,
        test_fraction=config.dataset.test_fraction,
        val_fraction=config.dataset.val_fraction,
        seed=config.seed,
    )
    training = config.training
    state_frames = int(config.model.get("initial_state_frames", 2))
    stages = windows.parse_curriculum(config.recipe.seq_len_curriculum, training.seq_len, conditioning=state_frames)
    if len(stages) > 1 and training.num_steps <= 0:
        raise ValueError("config.recipe.seq_len_curriculum needs config.training.num_steps > 0 (not epochs)")
    # A window also carries the encoder's leading context frames (so3jax.model.predict_windows).
    context = int(config.model.get("encoder_context", 1)) - 1
    for _, length in stages:
        if length + context > num_frames:
            field = "config.recipe.seq_len_curriculum" if len(stages) > 1 else "config.training.seq_len"
            with_context = f" and {context} of encoder context" if context else ""
            raise ValueError(
                f"{field}: a window of {length} frames{with_context} is longer than the {num_frames} frames of each "
                f"trajectory of {config.dataset.path}; use at most {num_frames - context}"
            )
    stages = tuple((start, length + context) for start, length in stages)
    order = windows.CurriculumOrder(stages, len(splits["train"]), num_frames, training.batch_size, seed=config.seed)
    total_steps = (
        int(training.num_steps) if training.num_steps > 0 else math.ceil(training.num_epochs * order.steps_per_epoch())
    )
    loop = LoopSpec(
        batch_size=training.batch_size, seq_len=training.seq_len + context, total_steps=total_steps,
        log_every=training.log_every,
        eval_every=training.eval_every, checkpoint_every=training.checkpoint_every,
        keep_checkpoints=training.keep_checkpoints, val_windows=training.val_windows, seed=config.seed,
    )  # fmt: skip
    spec = model_spec_from_config(config, dataset)
    recipe = recipe_from_config(config, total_steps)
    is_chief = jax.process_index() == 0
    with hold_workdir(workdir, notify=notify) if is_chief else contextlib.nullcontext():
        initial_variables = None
        if config.get("pose_init") is not None and config.pose_init.enabled:
            initial_variables = _pose_init_variables(config, spec, dataset, splits, workdir)
        state = _train(spec, recipe, loop, order, dataset, splits, workdir, notify, initial_variables=initial_variables)
        refit = decoder_refit_spec_from_config(config)
        if refit is not None:
            labels = None
            if refit.rigid_rounds and refit.rigid_start == "labels":
                labels = pose_init.final_labels(pose_init_spec_from_config(config), workdir / POSE_INIT_DIR)
                if labels is None:
                    raise ValueError(
                        f"config.decoder_refit.rigid_start='labels' starts the windows from the pose-first "
                        f"stage's labels, but {workdir / POSE_INIT_DIR} holds none"
                    )
            variables, _ = decoder_refit.refit_decoder(
                refit, spec, {"params": state.params, "batch_stats": state.batch_stats}, dataset.images[splits["train"]],
                key=jax.random.fold_in(jax.random.key(config.seed), 2), cache_dir=workdir / decoder_refit.REFIT_DIR,
                labels=labels, write=is_chief, show_progress=is_chief, log=logging.warning if is_chief else (lambda line: None),
            )  # fmt: skip
            state = state.replace(params=variables["params"], batch_stats=variables["batch_stats"])
        if is_chief:
            report = autoencoder_report(spec, state, dataset, splits)
            (workdir / "autoencoder_report.json").write_text(json.dumps(report, indent=2) + "\n")
            for split, figures in report.items():
                logging.info(
                    "%s: reconstruction MSE %.5f (mean image %.5f)",
                    split,
                    figures["reconstruction_mse"],
                    figures["mean_image_mse"],
                )
    return state


POSE_INIT_DIR = "pose_init"


def _pose_init_variables(config, spec: ModelSpec, dataset, splits, workdir: pathlib.Path):
    """The pose-first start of `so3jax.pose_init` (None when the run resumes from a checkpoint)."""
    checkpoints = RunCheckpoints(workdir, keep=int(config.training.keep_checkpoints))
    try:
        if checkpoints.latest_step() is not None:
            return None
    finally:
        checkpoints.close()
    camera = splats.Camera.from_metadata(dataset.metadata)
    init_key, pose_key = jax.random.split(jax.random.fold_in(jax.random.key(config.seed), 1))
    # One compiled program (op by op, each initialiser would compile on its own).
    variables = jax.jit(lambda key: model.init_variables(spec, key=key))(init_key)
    variables, _ = pose_init.run_pose_init(
        pose_init_spec_from_config(config), spec, variables, dataset.images[splits["train"]], camera,
        key=pose_key, cache_dir=workdir / POSE_INIT_DIR, show_progress=jax.process_index() == 0,
        log=logging.warning if jax.process_index() == 0 else (lambda line: None),
    )  # fmt: skip
    return variables


def autoencoder_report(spec: ModelSpec, state: train_step.TrainState, dataset, splits) -> dict:
    """`so3jax.evaluate.reconstruction_report` of the val and test splits of a trained state."""
    variables = jax.tree.map(_host, {"params": state.params, "batch_stats": state.batch_stats})
    mean_image = evaluate.mean_training_image(dataset.images[splits["train"]])
    return {
        split: evaluate.reconstruction_report(spec, variables, dataset.images[splits[split]], mean_image)
        for split in ("val", "test")
        if len(splits[split])
    }


def _train(
    spec,
    recipe,
    loop: LoopSpec,
    order: windows.CurriculumOrder,
    dataset,
    splits,
    workdir: pathlib.Path,
    notify,
    *,
    initial_variables=None,
) -> train_step.TrainState:
    devices = jax.devices()
    if loop.batch_size % len(devices):
        raise ValueError(
            f"config.training.batch_size ({loop.batch_size}) must be divisible by the {len(devices)} devices"
        )
    # Auto axes: XLA propagates the batch sharding through the step (no explicit sharding types).
    mesh = jax.make_mesh((len(devices),), ("data",), axis_types=(jax.sharding.AxisType.Auto,), devices=devices)
    replicated, sharded = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
    is_chief = jax.process_index() == 0

    num_frames = dataset.images.shape[1]
    train_images = _to_global(dataset.images[splits["train"]], replicated)
    val_index = windows.all_windows(len(splits["val"]), num_frames, loop.seq_len, stride=loop.seq_len)[
        : loop.val_windows
    ]
    val_batch = min(loop.batch_size, len(val_index)) // len(devices) * len(devices)
    val_images = _to_global(dataset.images[splits["val"]], replicated) if val_batch else None

    optimizer = train_step.make_optimizer(recipe)
    init_key, train_key = jax.random.split(jax.random.key(loop.seed))
    state = jax.jit(lambda: train_step.init_train_state(spec, optimizer, key=init_key), out_shardings=replicated)()
    checkpoints = RunCheckpoints(workdir, keep=loop.keep_checkpoints, notify=notify)
    try:
        resumed = checkpoints.steps()
        if resumed:
            try:
                state = checkpoints.restore(state)
            except CheckpointError as error:
                raise ValueError(
                    f"cannot resume from {workdir / 'checkpoints'}: {error}. If this workdir was trained with another "
                    "config (or an older so3jax), use a fresh --workdir; if its checkpoints are damaged, move the "
                    "damaged step directories away and rerun"
                ) from None
        elif initial_variables is not None:
            # Pose-first start: the optimiser's moments are zeros of the same shapes, so
            # only the parameters and the batch statistics change.
            start = jax.device_put(initial_variables, replicated)
            state = state.replace(params=start["params"], batch_stats=start["batch_stats"])
        start_step = int(_host(state.step))
        if resumed and start_step < resumed[0] and is_chief:
            checkpoints.set_aside_after(start_step)
        if not resumed:
            notify(f"{workdir}: a fresh run, step 0 of {loop.total_steps}")
        elif start_step < loop.total_steps:
            notify(f"{workdir}: resumed from step {start_step} of {loop.total_steps}")
        else:
            notify(
                f"{workdir}: already finished at step {start_step} (of {loop.total_steps}); nothing to train, "
                "writing the autoencoder report only"
            )
        if start_step < loop.total_steps and is_chief:
            checkpoints.check_free_space(state)
        log = MetricsLog(workdir, enabled=is_chief, start_step=start_step, notify=notify)
    except BaseException:
        checkpoints.close()
        raise

    step_fn = jax.jit(train_step.make_train_step(spec, optimizer, recipe), donate_argnums=(0,))
    eval_fn = jax.jit(train_step.make_eval_step(spec, recipe))
    gather = jax.jit(windows.gather_windows, static_argnums=2, out_shardings=sharded)

    true_moments = np.asarray(inertia.normalised_principal_moments(np.linalg.inv(dataset.inverse_inertia)))
    true_speed = train_step.true_rad_per_frame(np.asarray(dataset.rotations[splits["train"][:64]]))
    pending, tick, last_logged = [], time.perf_counter(), start_step
    first_row_after = start_step if start_step > 0 else None  # marks the first row of a resumed run
    progress = tqdm(total=loop.total_steps, initial=start_step, desc="train", unit="step", disable=not is_chief)
    try:
        for step in range(start_step, loop.total_steps):
            batch = gather(train_images, _to_global(order.batch(step), sharded), order.seq_len(step))
            state, metrics = step_fn(state, batch, jax.random.fold_in(train_key, step))
            pending.append(metrics)
            done = step + 1
            is_last = done == loop.total_steps
            if done % loop.log_every == 0 or is_last:
                _check_finite(state)
                host = [jax.tree.map(_host, m) for m in pending]
                elapsed = time.perf_counter() - tick
                summary = {
                    name: float(np.mean([m[name] for m in host])) for name in host[0] if np.ndim(host[0][name]) == 0
                }
                summary["max_encoded_rad_per_frame"] = float(np.max([m["max_encoded_rad_per_frame"] for m in host]))
                if "normalised_moments" in host[-1]:
                    summary.update(
                        inverse_inertia=host[-1]["inverse_inertia"], normalised_moments=host[-1]["normalised_moments"]
                    )
                summary.update(
                    true_normalised_moments=true_moments, true_rad_per_frame=true_speed,
                    steps_per_second=(done - last_logged) / elapsed,
                    images_per_second=(done - last_logged) * loop.batch_size * order.seq_len(step) / elapsed,
                    seq_len=order.seq_len(step) - spec.context_frames, steps_averaged=len(host),
                )  # fmt: skip
                if first_row_after is not None:
                    summary["resumed_from_step"], first_row_after = first_row_after, None
                log.write(done, "train", summary)
                progress.set_postfix(
                    loss=f"{summary['total']:.4g}", ae=f"{summary['ae']:.4f}", dyn=f"{summary['dyn']:.4f}"
                )
                pending, tick, last_logged = [], time.perf_counter(), done
            val_total = None
            if val_batch and (done % loop.eval_every == 0 or is_last):
                val_total = _validate(
                    eval_fn, gather, state, val_images, val_index, val_batch, loop.seq_len, sharded, log, done
                )
            if done % loop.checkpoint_every == 0 or is_last:
                _check_finite(state)
                checkpoints.save(done, state, val_total=val_total)
            progress.update(1)
    finally:
        progress.close()
        try:
            checkpoints.close()
        finally:
            log.close()
    return state


def _validate(eval_fn, gather, state, val_images, val_index, val_batch, seq_len, sharded, log, step) -> float:
    """Mean validation losses over whole batches of the fixed validation windows."""
    results = []
    for begin in range(0, len(val_index) - val_batch + 1, val_batch):
        batch = gather(val_images, _to_global(val_index[begin : begin + val_batch], sharded), seq_len)
        results.append(jax.tree.map(_host, eval_fn(state, batch)))
    summary = {name: float(np.mean([r[name] for r in results])) for name in results[0]}
    log.write(step, "val", summary)
    return summary["total"]
