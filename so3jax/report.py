"""Evaluates a trained workdir: ``eval.json`` and the figures of the paper's results.

The boundary between a run directory (``config.json``, checkpoints, ``metrics.jsonl``)
and the plain functions of `so3jax.evaluate`, `so3jax.alignment` and `so3jax.figures`.
`evaluate_workdir` restores a checkpoint, scores the train, validation and test splits
with the protocol of `so3jax.evaluate` (the docstring there says exactly which frames
condition and which are scored), reads the latent against the truth on the test split
(``latent``: frame alignment, latent speed, and for the Lie-Poisson model the inertia,
momenta and energy) and on the validation split (``latent_val``, the same keys: what
recipes and variants are chosen on), and writes ``WORKDIR/eval.json`` and
``WORKDIR/figures/`` (figures from the test split).

Units of the momentum and energy figures: the true body frame and the dataset's seconds.
The learned ``J`` is scaled to the true trace (its scale is not identifiable) and moved
into the true body frame with the alignment's ``B``.
"""

import functools
import json
import logging
import pathlib
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from so3jax import (
    alignment,
    atomic,
    baselines,
    data,
    decoder_refit,
    dynamics,
    evaluate,
    figures,
    inertia,
    model,
    networks,
    so3,
    splats,
    state_fit,
    train,
    train_step,
    windows,
)
from so3jax.checkpoints import CheckpointError, RunCheckpoints
from so3jax.metrics_log import read_metrics

EVAL_FILE = "eval.json"
FIGURES_DIR = "figures"
STRIP_TRAJECTORIES = 4
STRIP_EVERY = 3  # every third scored frame in the image strip

# Options older runs may have written to config.json, with the value that changed nothing.
REMOVED_OPTIONS = {
    "recipe.detach_latent_targets": False,
    "recipe.relative_latent_terms": False,
    "model.predictions_train_decoder": True,
}
# Values of fields that stay, removed for the same reason (BUILD_NOTES.md, "Speed").
REMOVED_VALUES = {"model.decoder_kind": ("upsample",)}

# The rows of the per-step figure, the method first (so3jax.evaluate.SplitEvaluation).
ROW_LABELS = {
    "prediction": "prediction (this run)",
    "repeat_last_frame": "repeat last conditioning frame",
    "mean_training_image": "mean training image",
    "autoencoder": "autoencoder D(E(I_t)) (floor)",
}


def drop_removed_options(stored: dict, path: pathlib.Path) -> dict:
    """``stored`` without the `REMOVED_OPTIONS` an older run's config.json may hold.

    A removed option at its old default changed nothing, so it is dropped with a logged
    note; at any other value, or with one of the `REMOVED_VALUES`, the run was trained by
    code that no longer exists, and its figures could not be told apart from today's, so
    it is refused.

    Args:
      stored: the parsed config.json.
      path: its path, for the messages.

    Returns:
      A copy of ``stored`` without the removed fields.

    Raises:
      ValueError: a removed option is set to other than its old default, or a field holds
        a removed value.
    """
    stored = json.loads(json.dumps(stored))
    for name, removed in REMOVED_VALUES.items():
        section, field = name.split(".")
        value = stored.get(section, {}).get(field)
        if value in removed:
            raise ValueError(
                f"{path}: {name}={value!r} was removed, so this version cannot evaluate or resume the run; use the "
                f"version that trained it, or train again in another workdir"
            )
    dropped = []
    for name, old_default in REMOVED_OPTIONS.items():
        section, field = name.split(".")
        if field not in stored.get(section, {}):
            continue
        value = stored[section].pop(field)
        if value != old_default:
            raise ValueError(
                f"{path}: {name}={value!r} is an option that was removed (it lost on validation; its figures are in "
                f'BUILD_NOTES.md, "Learning"), so this version cannot evaluate or resume the run; use the version '
                f"that trained it"
            )
        dropped.append(name)
    if dropped:
        logging.warning("%s: ignoring removed option(s) at their old defaults: %s", path, ", ".join(dropped))
    return stored


def load_config(workdir: pathlib.Path, defaults: ml_collections.ConfigDict | None = None) -> ml_collections.ConfigDict:
    """The resolved config a run wrote to ``WORKDIR/config.json``.

    Args:
      workdir: the run directory.
      defaults: a full config (``experiments/configs/default.py``) whose fields fill in
        what an older run's config.json lacks; stored values always win.

    Returns:
      The config, without removed options (`drop_removed_options`).

    Raises:
      FileNotFoundError: no config.json.
      ValueError: it sets a removed option.
    """
    path = workdir / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: is {workdir} a workdir written by experiments.run?")
    stored = drop_removed_options(json.loads(path.read_text()), path)
    if defaults is None:
        return ml_collections.ConfigDict(stored)
    config = ml_collections.ConfigDict(defaults.to_dict())
    config.update(stored)
    return config


class Run(NamedTuple):
    """A trained run opened for evaluation (`load_run`).

    Attributes:
      config: its resolved config.
      dataset: the dataset it trained on.
      splits: ``{"train", "val", "test"}`` trajectory indices (`so3jax.windows.split_trajectories`).
      spec: its model.
      protocol: its evaluation protocol.
      variables: the restored variables (`restore_variables`).
      step: the restored checkpoint's step.
      refit: the applied decoder refit's figures, or None.
    """

    config: ml_collections.ConfigDict
    dataset: data.RigidBodyDataset
    splits: dict
    spec: model.ModelSpec
    protocol: evaluate.Protocol
    variables: model.Variables
    step: int
    refit: dict | None


def load_run(
    workdir: pathlib.Path,
    config: ml_collections.ConfigDict | None = None,
    *,
    checkpoint: str = "latest",
    notify=logging.warning,
) -> Run:
    """A run's config, dataset, splits, model, protocol and variables, checked before any compute.

    Args:
      workdir: a directory written by ``experiments.run``.
      config: its config as read by `load_config` (default) and then changed by the caller
        (evaluation-only overrides).
      checkpoint: ``"latest"`` or ``"best"``.
      notify: receives a line for each damaged checkpoint skipped.

    Raises:
      ValueError: a missing or regenerated dataset (naming ``config.json``), a protocol the
        trajectories cannot hold, or no checkpoint that restores.
    """
    workdir = pathlib.Path(workdir)
    config = load_config(workdir) if config is None else config
    dataset = data.load_dataset(config.dataset.path)
    # The data the run trained on, or refuse: a dataset regenerated since is another one.
    # Only the fields config.json itself holds count (defaults are not what the run used).
    stored_generation = json.loads((workdir / "config.json").read_text()).get("dataset", {}).get("generation", {})
    data.check_generation(config.dataset.path, dataset.metadata, stored_generation, source=str(workdir / "config.json"))
    splits = windows.split_trajectories(
        dataset.images.shape[0],
        test_fraction=config.dataset.test_fraction,
        val_fraction=config.dataset.val_fraction,
        seed=config.seed,
    )
    spec = train.model_spec_from_config(config, dataset)
    protocol = evaluate.Protocol(int(config.eval.first_scored_frame), int(config.eval.horizon))
    protocol.check(dataset.images.shape[1], evaluate.conditioning_frames(spec))
    variables, step, refit = restore_variables(spec, config, workdir, checkpoint, notify=notify)
    return Run(config, dataset, splits, spec, protocol, variables, step, refit)


def restore_variables(spec: model.ModelSpec, config, workdir: pathlib.Path, checkpoint: str, *, notify=logging.warning):
    """The variables of the newest intact ``"latest"`` checkpoint, or of the ``"best"`` one.

    A finished decoder refit (`so3jax.decoder_refit`) that started from the restored
    checkpoint replaces its decoder and the decoder's statistics; on any other
    checkpoint the decoder is the checkpoint's.

    Args:
      spec: the model of the run.
      config: its config (the optimiser's shape of the state).
      workdir: the run directory.
      checkpoint: ``"latest"`` or ``"best"``.
      notify: receives a line for each damaged checkpoint skipped.

    Returns:
      ``({"params", "batch_stats"}, step, refit)``: ``refit`` is the applied refit's
      figures (`so3jax.decoder_refit.finished_report`), or None.

    Raises:
      ValueError: no checkpoint restores; the message lists each with its reason and
        names the other kind (``--checkpoint=best`` or ``latest``) where it exists.
    """
    if checkpoint not in ("latest", "best"):
        raise ValueError(f"checkpoint must be 'latest' or 'best', got {checkpoint!r}")
    optimizer = train_step.make_optimizer(train.recipe_from_config(config, 1))
    target = jax.eval_shape(lambda: train_step.init_train_state(spec, optimizer, key=jax.random.key(0)))
    checkpoints = RunCheckpoints(workdir, keep=int(config.training.keep_checkpoints), notify=notify)
    try:
        state = checkpoints.restore(target, best=checkpoint == "best")
    except CheckpointError as error:
        other = "latest" if checkpoint == "best" else "best"
        other_steps = checkpoints.steps(best=other == "best")
        hint = (
            f"--checkpoint={other} (step {other_steps[0]}) may still restore"
            if other_steps
            else f"there is no {other} checkpoint to fall back on"
        )
        raise ValueError(
            f"the {checkpoint} checkpoints of {workdir} do not restore into the model of its config.json "
            f"(damaged files, or written by an older so3jax): {error}; {hint}"
        ) from None
    finally:
        checkpoints.close()
    variables = {"params": state.params, "batch_stats": state.batch_stats}
    refit_dir = pathlib.Path(workdir) / decoder_refit.REFIT_DIR
    applied = decoder_refit.apply(refit_dir, variables)
    if applied is not None:
        return applied[0], int(state.step), applied[1]
    if decoder_refit.finished_report(refit_dir) is not None:
        notify(
            f"{refit_dir}: the decoder refit started from another checkpoint than step {int(state.step)}'s; "
            "its decoder is not used"
        )
    return variables, int(state.step), None


def _training_minutes(records: list[dict]) -> float:
    """Wall minutes of the logged training intervals (compilation included)."""
    train_records = sorted((r for r in records if r["split"] == "train"), key=lambda r: r["step"])
    minutes, previous = 0.0, 0
    for record in train_records:
        if record["step"] > previous and record.get("steps_per_second"):
            minutes += (record["step"] - previous) / record["steps_per_second"] / 60.0
        previous = record["step"]
    return minutes


def latent_report(spec, variables, dataset, test_index, result: evaluate.SplitEvaluation, protocol) -> tuple:
    """The interpretability figures of one split (module docstring for units).

    Args:
      spec, variables: the model.
      dataset: the whole dataset.
      test_index: the trajectories of the split (the test split's, or the validation's).
      result: `so3jax.evaluate.evaluate_split` of those trajectories.
      protocol: the evaluation protocol.

    Returns:
      ``(report, curves)``: the JSON-ready summary, and per-frame arrays of the split's
      first trajectory for the figures.
    """
    first, context = protocol.first_scored_frame, spec.context_frames
    # The encoder's frames: all read, less the leading context frames of a context encoder.
    all_true_rotations = np.asarray(dataset.rotations[test_index][:, : protocol.num_frames], np.float64)
    true_rotations = all_true_rotations[:, context:]
    encoded = result.encoded_rotations.astype(np.float64)
    frame_alignment = alignment.align_latent_frame(encoded, true_rotations)
    encoded_increments = alignment.body_increments(encoded)
    encoded_speed = np.linalg.norm(encoded_increments, axis=-1).mean()
    true_speed = np.linalg.norm(alignment.body_increments(true_rotations), axis=-1).mean()
    report = {
        "alignment": {
            "world_rotation": frame_alignment.world.tolist(),
            "body_rotation": frame_alignment.body.tolist(),
            "residual_rad": frame_alignment.residual_rad,
            "residual_median_rad": float(np.median(frame_alignment.angles_rad)),
            "fraction_within_0.2_rad": float(np.mean(frame_alignment.angles_rad < 0.2)),
        },
        "encoded_rad_per_frame": float(encoded_speed),
        "true_rad_per_frame": float(true_speed),
        "speed_ratio": float(encoded_speed / true_speed),
        "turn_rate": alignment.turn_rate(encoded, true_rotations),
    }
    if result.predicted_rotations is not None:
        # The rollout's angle to the aligned truth at each scored step: the pose error its
        # pixels' error grows from, with the decoder's share taken out.
        scored_truth = all_true_rotations[:, first:]
        aligned = frame_alignment.world @ scored_truth @ frame_alignment.body.T
        angles = alignment.angles_between(aligned, result.predicted_rotations)
        report["alignment"]["rollout_angle_rad"] = {
            "mean": float(angles.mean()),
            "median_trajectory": float(np.median(angles.mean(axis=1))),
            "per_step_mean": angles.mean(axis=0).tolist(),
        }
    view_axis = alignment.view_axis(dataset.metadata)
    if view_axis is not None:
        report["alignment"]["by_face_on_view"] = alignment.residual_by_view(
            frame_alignment.angles_rad, true_rotations, view_axis
        )
        report["speed_clear_of_face_on"] = alignment.speed_clear_of_face_on(encoded, true_rotations, view_axis)
    curves = {
        "aligned_true_rotations": frame_alignment.world @ all_true_rotations[0] @ frame_alignment.body.T,
    }
    if spec.dynamics != "lie_poisson":
        return report, curves
    learned = np.linalg.inv(np.asarray(model.inverse_inertia_of(variables["params"]), np.float64))
    true_inertia = np.linalg.inv(dataset.inverse_inertia)
    report["inertia"] = {
        **alignment.compare_inertia(learned, true_inertia, frame_alignment.body),
        "learned_inertia": learned.tolist(),
        "true_inertia": true_inertia.tolist(),
    }
    # Momenta in the true body frame and the dataset's units: J scaled to the true trace.
    dt, body = float(dataset.metadata["dt"]), frame_alignment.body
    scale = np.trace(true_inertia) / np.trace(learned)
    aligned_inertia = scale * body.T @ learned @ body
    true_momenta = np.asarray(dataset.angular_momentum[test_index][:, : protocol.num_frames], np.float64)
    # Two-frame rates are midpoint rates: compare with the mean of the end-point momenta.
    encoded_momenta = encoded_increments / dt @ body @ aligned_inertia.T
    midpoint_truth = 0.5 * (true_momenta[:, context:-1] + true_momenta[:, context + 1 :])
    predicted_momenta = scale * (spec.frame_dt / dt) * result.predicted_momenta.astype(np.float64) @ body
    predicted_truth = true_momenta[:, first - spec.initial_state_frames :]

    def relative_rms(estimate, truth):
        return float(np.sqrt(np.mean(np.sum((estimate - truth) ** 2, -1)) / np.mean(np.sum(truth**2, -1))))

    inverse = np.linalg.inv(aligned_inertia)
    true_inverse = dataset.inverse_inertia

    def energy(momenta, inverse_inertia):
        return 0.5 * np.einsum("...i,ij,...j->...", momenta, inverse_inertia, momenta)

    predicted_energy = energy(predicted_momenta, inverse)
    report["momentum"] = {
        "encoded_relative_rms_error": relative_rms(encoded_momenta, midpoint_truth),
        "predicted_relative_rms_error": relative_rms(predicted_momenta, predicted_truth),
        "predicted_energy_relative_drift": float(
            np.mean(np.max(np.abs(predicted_energy - predicted_energy[:, :1]), axis=1) / predicted_energy[:, 0])
        ),
        "encoded_energy_relative_std": float(
            np.mean(energy(encoded_momenta, inverse).std(axis=1) / energy(encoded_momenta, inverse).mean(axis=1))
        ),
        "note": "true body frame and the dataset's units; learned J scaled to the true trace",
    }
    # Per-frame curves of the first test trajectory on frames 0 .. F+H-1 (NaN where undefined).
    frames = protocol.num_frames
    encoded_at_frames = np.full((frames, 3), np.nan)
    encoded_at_frames[context + 1 : -1] = 0.5 * (encoded_momenta[0, :-1] + encoded_momenta[0, 1:])
    predicted_at_frames = np.full((frames, 3), np.nan)
    predicted_at_frames[first - spec.initial_state_frames :] = predicted_momenta[0]
    curves.update(
        times=np.arange(frames),
        true_momenta=true_momenta[0],
        encoded_momenta=encoded_at_frames,
        predicted_momenta=predicted_at_frames,
        true_energy=energy(true_momenta[0], true_inverse),
        encoded_energy=energy(encoded_at_frames, inverse),
        predicted_energy=energy(predicted_at_frames, inverse),
        true_norm=np.linalg.norm(true_momenta[0], axis=-1),
        encoded_norm=np.linalg.norm(encoded_at_frames, axis=-1),
        predicted_norm=np.linalg.norm(predicted_at_frames, axis=-1),
    )
    return report, curves


def decoder_at_aligned_truth(spec, variables, dataset, index, pose: dict, protocol, *, chunk: int = 32) -> dict:
    """The decoder's pixel MSE (x1e3, as the tables) on a split's scored frames, drawn from the aligned truth.

    Args:
      spec, variables: the model (not the leaky decoder: `so3jax.evaluate.decoder_mse_at_rotations`).
      dataset: the whole dataset.
      index: the split's trajectories.
      pose: that split's ``latent["alignment"]`` (its ``world_rotation`` ``C`` and
        ``body_rotation`` ``B``).
      protocol: the evaluation protocol.
      chunk: trajectories per jitted call.

    Returns:
      ``{"mean", "std", "per_step_mean"}`` of ``D(C R_true B^T)`` against the frames, the
      autoencoder row's statistics with the encoder's error taken out.
    """
    world, body = np.asarray(pose["world_rotation"]), np.asarray(pose["body_rotation"])
    true = np.asarray(dataset.rotations[index][:, protocol.first_scored_frame : protocol.num_frames], np.float64)
    errors = evaluate.decoder_mse_at_rotations(
        spec, variables, dataset.images[index], world @ true @ body.T, protocol, chunk=chunk
    )
    summary = evaluate.summarise(errors)
    return {name: summary[name] for name in ("mean", "std", "per_step_mean")}


ORACLE_ROWS = ("truth, learned J", "truth, true J", "truth fitted, learned J", "truth fitted, true J")


def rollouts_from_aligned_truth(
    spec, variables, dataset, index, pose: dict, protocol, *, fit_steps: int, chunk: int = 25
) -> dict:
    """The scored frames rolled out from the aligned true state: what the state, ``J`` and the fit each cost.

    A trajectory's state is the aligned truth at its first conditioning frame: the rotation
    ``C R_true B^T`` and the true body rate in the latent's body frame, ``B J_true^-1
    pi_true`` in the model's time unit, times each row's ``J`` (a rate read off the
    rotations would be off: a fast body turns over pi in nine frames); it is rolled out
    over the scored frames, then decoded:
    ``"truth, learned J"`` with the model's ``J``, ``"truth, true J"`` with the dataset's
    in the latent's body frame (``B J_true B^T``, scaled to the learned trace, which the
    rotations do not see); the two ``"fitted"`` rows first refine that state against the
    conditioning frames' pixels (``fit_steps`` iterations of `so3jax.state_fit`, as the
    evaluation does from the encodings). With the true state and ``J`` the rollout is the
    truth and its error the decoder's own; what the fit adds from there is the decoder's
    pose bias: the pixels drawn best at poses off the truth.

    Args:
      spec, variables: the model (not the leaky decoder).
      dataset: the whole dataset.
      index: the trajectories.
      pose: their split's ``latent["alignment"]`` (``world_rotation`` and ``body_rotation``).
      protocol: the evaluation protocol.
      fit_steps: iterations of the fitted rows.
      chunk: trajectories a jitted call.

    Returns:
      row (`ORACLE_ROWS`) -> ``{"mean", "per_step_mean", "angle_rad_per_step_mean"}``, the
      pixel MSE x1e3 as the tables and the angle of the rollout to the aligned truth.
    """
    world, body = np.asarray(pose["world_rotation"]), np.asarray(pose["body_rotation"])
    first, count = protocol.first_scored_frame, protocol.num_frames
    begin = first - evaluate.conditioning_frames(spec)
    true = np.asarray(dataset.rotations[index][:, begin:count], np.float64)
    aligned = np.einsum("ij,ntjk,lk->ntil", world, true, body).astype(np.float32)
    momentum = np.asarray(dataset.angular_momentum[index][:, begin], np.float64)
    rate = np.einsum("ij,jk,nk->ni", body, dataset.inverse_inertia, momentum) * dataset.dt / spec.frame_dt
    learned = np.asarray(inertia.spd_from_params(variables["params"]["inertia"]), np.float64)
    true_inertia = body @ np.linalg.inv(dataset.inverse_inertia) @ body.T
    true_inertia *= np.trace(learned) / np.trace(true_inertia)
    render = evaluate.forward_mode_renderer(spec, variables)

    def one(path, rate, frames, inertia_tensor, steps):
        inverse = jnp.linalg.inv(inertia_tensor)
        start = dynamics.RigidBodyState(q=so3.rotation_to_quaternion(path[0]), pi=inertia_tensor @ rate)
        if steps:
            start = state_fit.fit_initial_state(
                render, frames[: first - begin], start, inverse, spec.frame_dt,
                steps=steps, solver=spec.solver, substeps=spec.rk4_substeps,
            ).state  # fmt: skip
        states = dynamics.rollout(
            start.q, start.pi, inverse, spec.frame_dt, count - 1 - begin, solver=spec.solver, substeps=spec.rk4_substeps
        )
        predicted = so3.quaternion_to_rotation(states.q[first - begin :])
        decoded, _ = model.decode(spec, variables, predicted, train=False)
        angle = so3.rotation_angle(jnp.swapaxes(predicted, -1, -2) @ path[first - begin :])
        return jnp.mean((decoded - frames[first - begin :]) ** 2, axis=(1, 2, 3)), angle

    rows = {}
    for name, inertia_tensor, steps in zip(
        ORACLE_ROWS, (learned, true_inertia) * 2, (0, 0, fit_steps, fit_steps), strict=True
    ):
        batched = jax.jit(
            jax.vmap(functools.partial(one, inertia_tensor=jnp.asarray(inertia_tensor, jnp.float32), steps=steps))
        )
        errors, angles = [], []
        for start in range(0, len(index), chunk):
            frames = np.asarray(dataset.images[index[start : start + chunk]][:, begin:count], np.float32) / 255.0
            error, angle = batched(
                jnp.asarray(aligned[start : start + chunk]),
                jnp.asarray(rate[start : start + chunk], jnp.float32),
                jnp.asarray(frames),
            )
            errors.append(np.asarray(error, np.float64))
            angles.append(np.asarray(angle, np.float64))
        errors, angles = np.concatenate(errors) * evaluate.MSE_SCALE, np.concatenate(angles)
        rows[name] = {
            "mean": float(errors.mean()),
            "per_step_mean": errors.mean(0).tolist(),
            "angle_rad_per_step_mean": angles.mean(0).tolist(),
        }
    return rows


def _figures(
    workdir, spec, variables, dataset, test_index, result, protocol, latent, curves, records, test_rows
) -> dict:
    """Writes every figure; returns name -> path relative to the workdir."""
    out = workdir / FIGURES_DIR
    first, count = protocol.first_scored_frame, protocol.num_frames
    # The scored frames' encodings (`so3jax.evaluate.TrajectoryRollout`: frame t is row t - c).
    scored_encodings = result.encoded_rotations[:, first - spec.context_frames : count - spec.context_frames]
    shown = test_index[:STRIP_TRAJECTORIES]
    frames = np.asarray(dataset.images[shown][:, :count], np.float32) / 255.0
    if spec.unpool_with_ground_truth_indices:  # the leak unpools with the true frames' indices: roll out again
        rollouts = jax.jit(jax.vmap(lambda v, f: evaluate.rollout_trajectory(spec, v, f, protocol), in_axes=(None, 0)))(
            variables, frames
        )
        predictions = np.asarray(rollouts.predictions)
    else:  # the evaluation's own predicted rotations, decoded (no second rollout, fit or compile of them)
        rotations = jnp.asarray(result.predicted_rotations[: len(shown)].reshape(-1, 3, 3))
        decoded, _ = jax.jit(lambda v, r: model.decode(spec, v, r, train=False))(variables, rotations)
        predictions = np.asarray(decoded).reshape(len(shown), protocol.horizon, *frames.shape[2:])
    columns = np.arange(0, protocol.horizon, STRIP_EVERY)
    written = {
        "prediction_strip": figures.save_image_strip(
            out / "prediction_strip.png", frames[:, first:count][:, columns], predictions[:, columns],
            frame_indices=[int(first + c) for c in columns], title="test trajectories: truth and prediction",
        ),
        "rollout_gif": figures.save_rollout_gif(out / "rollout.gif", frames[0, first:count], predictions[0]),
        "latent_s2s2": figures.save_s2s2_trajectories(
            out / "latent_s2s2.png", scored_encodings[0], result.predicted_rotations[0],
            true_rotations=curves["aligned_true_rotations"][first:count],
        ),
        "horizon_mse": figures.save_horizon_curves(
            out / "horizon_mse_test.png",
            {
                text: (np.asarray(test_rows[name]["per_step_mean"]), np.asarray(test_rows[name]["per_step_std"]))
                for name, text in ROW_LABELS.items()
            },
            scored_frames=list(range(first, count)),
        ),
    }  # fmt: skip
    if any(name in record for record in records for name in train_step.LOSS_TERMS):
        written["loss_curves"] = figures.save_loss_curves(out / "loss_curves.png", records)
    if latent["alignment"].get("by_face_on_view"):
        written["residual_by_view"] = figures.save_residual_by_view(
            out / "residual_by_view.png", latent["alignment"]["by_face_on_view"]
        )
    if "inertia" in latent:
        written["inertia"] = figures.save_inertia_comparison(
            out / "inertia.png", latent["inertia"]["learned_normalised_moments"],
            latent["inertia"]["true_normalised_moments"], axis_angles_deg=latent["inertia"]["axis_angles_deg"],
        )  # fmt: skip
        written["momentum"] = figures.save_momentum_trajectories(
            out / "momentum.png", curves["times"], curves["true_momenta"], curves["encoded_momenta"],
            curves["predicted_momenta"],
        )  # fmt: skip
        written["principal_axes"] = figures.save_principal_axes(
            out / "principal_axes.png", frames[0, first:count][columns], *_axis_overlays(
                dataset, scored_encodings[0][columns],
                curves["aligned_true_rotations"][first:count][columns], latent, frames.shape[2],
            ), frame_indices=[int(first + c) for c in columns],
            title="principal axes of J, learned (solid) and true (dashed), smallest moment red",
        )  # fmt: skip
        written["energy"] = figures.save_energy_and_casimir(
            out / "energy.png", curves["times"],
            **{f"{kind}_{what}": curves[f"{kind}_{what}"] for kind in ("true", "encoded", "predicted") for what in ("energy", "norm")},
        )  # fmt: skip
    body_path = workdir / "pose_init" / "refine.npz"
    if body_path.is_file():
        with np.load(body_path) as stored:
            body = splats.SplatBody(*(jnp.asarray(stored[f"body_{name}"]) for name in splats.SplatBody._fields))
        camera = splats.Camera.from_metadata(dataset.metadata)
        encoded = jnp.asarray(scored_encodings[:STRIP_TRAJECTORIES][:, columns], jnp.float32)
        renders = splats.render_many(body, encoded.reshape(-1, 3, 3), camera, frames.shape[2])
        written["splat_body"] = figures.save_image_strip(
            out / "splat_body.png", frames[:, first:count][:, columns], np.asarray(renders).reshape(
                *encoded.shape[:2], *frames.shape[2:]), frame_indices=[int(first + c) for c in columns],
            title="test frames, and the body found by the pose search rendered at the encoder's rotation",
        )  # fmt: skip
    return {name: str(path.relative_to(workdir)) for name, path in written.items()}


def _axis_overlays(dataset, encoded, aligned_true, latent, image_size: int):
    """Image-plane end points of the learned and true principal axes (`figures.save_principal_axes`).

    The learned axes are the eigenvectors of the learned ``J`` carried to the world by
    each frame's encoded rotation; the true ones those of the true ``J`` carried by the
    aligned true rotation (``C R_true B^T``, with ``B`` taking them to the latent frame).
    Each is drawn from the centre to its point at half the view's half-height, projected
    through the dataset's camera.
    """
    camera = splats.Camera.from_metadata(dataset.metadata)
    length = 0.5 * camera.distance / camera.focal
    body = np.asarray(latent["alignment"]["body_rotation"])
    _, learned_axes = np.linalg.eigh(np.asarray(latent["inertia"]["learned_inertia"]))
    _, true_axes = np.linalg.eigh(np.asarray(latent["inertia"]["true_inertia"]))

    def project(rotations, axes):
        points = length * np.einsum("nij,jk->nki", rotations, axes)  # (n, axis, xyz)
        depth = camera.distance - points[..., 2]
        x, y = camera.focal * points[..., 0] / depth, camera.focal * points[..., 1] / depth
        return np.stack([(x + 1) / 2 * image_size - 0.5, (1 - y) / 2 * image_size - 0.5], axis=-1)

    # Sign-free axes: flip each true axis to the side of its learned counterpart.
    in_latent = body @ true_axes
    in_latent = in_latent * np.sign(np.sum(in_latent * learned_axes, axis=0) + 1e-12)
    return project(np.asarray(encoded, np.float64), learned_axes), project(np.asarray(aligned_true), in_latent)


# The paper's weights of L_latent_R, L_latent_pi and L_energy (configs/default.py).
PAPER_LATENT_WEIGHTS = {"latent_rotation": 1.0, "latent_momentum": 1.0, "energy": 0.1}


def method_label(
    spec: model.ModelSpec, config, *, refit_steps: int = 0, refit_rounds: int = 0, refit_encoder_steps: int = 0
) -> str:
    """A table row's name: the dynamics, the ablation, the departures from the paper, the leak.

    The departures named: a decoder other than the mirror, Fourier features of the
    decoder's input, its hidden widths, latent-term weights other than the paper's, a
    context encoder, an initial state from more than two frames, that state fitted to the
    conditioning frames' pixels, a decoder refit (and its encoder's regression), and a
    window-length curriculum.

    Args:
      spec: the run's model spec.
      config: the run's config.
      refit_steps: the steps of the decoder refit applied to the evaluated variables (0: none).
      refit_rounds: its rigid-body rounds (`so3jax.decoder_refit`).
      refit_encoder_steps: the steps of its encoder's regression onto the last round's labels.

    Returns:
      The label.
    """
    label = {"lie_poisson": "Ours (Lie-Poisson)", "lstm": "LSTM baseline", "neural_ode": "Neural ODE baseline"}[
        spec.dynamics
    ]
    if float(config.loss_weights.dyn) == 0.0:
        label += " without L_dyn"
    variants = []
    if spec.decoder_kind != "mirror":
        variants.append(f"{spec.decoder_kind} decoder")
    if spec.decoder_input_octaves:
        variants.append(f"decoder input octaves {spec.decoder_input_octaves}")
    if tuple(spec.decoder_hidden) != networks.PAPER_DECODER_HIDDEN:
        variants.append("decoder hidden " + "/".join(str(n) for n in spec.decoder_hidden))
    if spec.dynamics == "lie_poisson":
        weights = {name: float(config.loss_weights[name]) for name in PAPER_LATENT_WEIGHTS}
        if weights != PAPER_LATENT_WEIGHTS:
            variants.append("latent weights " + "/".join(f"{weights[name]:g}" for name in PAPER_LATENT_WEIGHTS))
    if spec.encoder_context > 1:
        variants.append(f"{spec.encoder_context}-frame encoder")
    if spec.initial_state_frames != 2:
        variants.append(f"{spec.initial_state_frames}-frame initial state")
    if spec.initial_state_fit_steps:
        steps = spec.initial_state_fit_steps
        variants.append(f"state fitted to the conditioning pixels ({steps} step{'s' if steps != 1 else ''})")
    if spec.initial_state_symmetry_check:
        variants.append("encodings turned by J's symmetries to agree")
    if spec.initial_state_consensus_angle:
        variants.append(f"encodings {spec.initial_state_consensus_angle:g} rad off the window's consensus replaced")
    if spec.initial_state_consensus_starts:
        angles = "/".join(f"{a:g}" for a in spec.initial_state_consensus_starts)
        variants.append(f"the fit's starts from the window's consensus at {angles} rad too, the lowest pixel cost kept")
    if spec.initial_state_pair_starts:
        count = spec.initial_state_pair_starts
        variants.append(
            f"{'a start' if count == 1 else f'{count} starts'} from the window's pair{'s' if count != 1 else ''} "
            "of encodings drawing the frames best"
        )
    if spec.initial_state_fit_rolls > 1:
        variants.append(f"the kept start refitted with the frames' {spec.initial_state_fit_rolls} quarter-turn rolls")
    if refit_steps > 0 or refit_rounds > 0:
        refit = f"decoder refit {refit_steps} steps"
        if refit_rounds:
            refit += f" and {refit_rounds} rigid-body round{'s' if refit_rounds != 1 else ''}"
        variants.append(refit)
    if refit_encoder_steps > 0:
        variants.append(f"the encoder regressed onto the last round's paths ({refit_encoder_steps} steps)")
    if config.recipe.get("seq_len_curriculum", ""):
        variants.append(f"window curriculum {config.recipe.seq_len_curriculum}")
    if variants:
        label += " (" + ", ".join(variants) + ")"
    if spec.unpool_with_ground_truth_indices:
        label += ", leaky decoder (unpools with ground-truth indices)"
    return label


def evaluate_workdir(
    workdir: str | pathlib.Path,
    *,
    checkpoint: str = "latest",
    defaults: ml_collections.ConfigDict | None = None,
    show_progress: bool = True,
    chunk: int = 32,
    initial_state_fit_steps: int | None = None,
    initial_state_symmetry_check: bool | None = None,
    initial_state_consensus_angle: float | None = None,
    initial_state_consensus_starts: tuple[float, ...] | None = None,
    initial_state_pair_starts: int | None = None,
    initial_state_fit_rolls: int | None = None,
    score_train: bool = True,
    notify=logging.warning,
) -> dict:
    """Evaluates a trained run and writes ``eval.json`` and ``figures/`` into its workdir.

    Args:
      workdir: a directory written by ``experiments.run``.
      checkpoint: ``"latest"`` or ``"best"`` (lowest validation loss).
      defaults: fills fields an older config.json lacks (`load_config`).
      show_progress: progress bars.
      chunk: trajectories per jitted call.
      initial_state_fit_steps: overrides the run's ``config.model.initial_state_fit_steps``
        (`so3jax.state_fit`: the rollout's state fitted to the conditioning pixels; it
        changes no trained variable, so one checkpoint evaluates with and without).
      initial_state_symmetry_check: overrides the run's
        ``config.model.initial_state_symmetry_check`` (`so3jax.state_fit.agree_by_symmetries`;
        evaluation only, as the fit).
      initial_state_consensus_angle: overrides the run's
        ``config.model.initial_state_consensus_angle`` (`so3jax.state_fit.replace_by_consensus`;
        evaluation only, as the fit).
      initial_state_consensus_starts: overrides the run's
        ``config.model.initial_state_consensus_starts`` (`so3jax.evaluate.rollout_trajectory`;
        evaluation only, as the fit).
      initial_state_pair_starts: overrides the run's ``config.model.initial_state_pair_starts``
        (`so3jax.state_fit.pair_lines`; evaluation only, as the fit).
      initial_state_fit_rolls: overrides the run's ``config.model.initial_state_fit_rolls``
        (`so3jax.state_fit`, the frames' quarter-turn rolls; evaluation only, as the fit).
      score_train: roll out the training split too (its rows choose nothing; with the
        default's state fit it is two thirds of the evaluation's time). The tables print
        "–" for a train column an eval.json lacks.
      notify: receives the lines about skipped checkpoints and a torn metrics line.

    Returns:
      The contents of ``eval.json``.

    Raises:
      ValueError: before the evaluation's compute, a missing or mismatched dataset, a bad
        metrics.jsonl line, or no checkpoint that restores (each naming the file).
    """
    workdir = pathlib.Path(workdir)
    config = load_config(workdir, defaults)
    if initial_state_fit_steps is not None:
        config.model.initial_state_fit_steps = initial_state_fit_steps
    if initial_state_symmetry_check is not None:
        config.model.initial_state_symmetry_check = initial_state_symmetry_check
    if initial_state_consensus_angle is not None:
        config.model.initial_state_consensus_angle = initial_state_consensus_angle
    if initial_state_consensus_starts is not None:
        config.model.initial_state_consensus_starts = tuple(initial_state_consensus_starts)
    if initial_state_pair_starts is not None:
        config.model.initial_state_pair_starts = initial_state_pair_starts
    if initial_state_fit_rolls is not None:
        config.model.initial_state_fit_rolls = initial_state_fit_rolls
    overrides = (
        initial_state_fit_steps, initial_state_symmetry_check, initial_state_consensus_angle,
        initial_state_consensus_starts, initial_state_pair_starts, initial_state_fit_rolls,
    )  # fmt: skip
    if any(override is not None for override in overrides):
        train.validate_config(config)
    metrics_path = workdir / "metrics.jsonl"
    records = read_metrics(metrics_path, notify=notify) if metrics_path.exists() else []  # before the long work
    run = load_run(workdir, config, checkpoint=checkpoint, notify=notify)
    dataset, splits, spec, protocol, variables = run.dataset, run.splits, run.spec, run.protocol, run.variables
    step, refit = run.step, run.refit
    mean_image = evaluate.mean_training_image(dataset.images[splits["train"]])
    rows, results, seconds = {}, {}, {}
    batched = evaluate.split_function(spec, protocol)  # one compile for the three splits
    for split in ("train", "val", "test") if score_train else ("val", "test"):
        if not len(splits[split]):
            continue
        tick = time.perf_counter()
        results[split] = evaluate.evaluate_split(
            spec, variables, dataset.images[splits[split]], mean_image, protocol,
            chunk=chunk, description=f"evaluate {split}", show_progress=show_progress, batched=batched,
        )  # fmt: skip
        seconds[split] = round(time.perf_counter() - tick, 2)  # compilation included
        rows[split] = {name: evaluate.summarise(errors) for name, errors in results[split].per_step_mse.items()}
    if "test" not in results:
        raise ValueError(f"{workdir}: the dataset's test split is empty (config.dataset.test_fraction)")
    latent, curves = latent_report(spec, variables, dataset, splits["test"], results["test"], protocol)
    latent_val = None
    if "val" in results:
        latent_val, _ = latent_report(spec, variables, dataset, splits["val"], results["val"], protocol)
    for split, split_latent in (("test", latent), ("val", latent_val)):
        if split_latent is not None and not spec.unpool_with_ground_truth_indices:
            split_latent["alignment"]["decoder_at_aligned_truth"] = decoder_at_aligned_truth(
                spec, variables, dataset, splits[split], split_latent["alignment"], protocol, chunk=chunk
            )
    figure_paths = _figures(
        workdir, spec, variables, dataset, splits["test"], results["test"], protocol,
        latent, curves, records, rows["test"],
    )  # fmt: skip
    dynamics_params = variables["params"][model.DYNAMICS_PARAMS[spec.dynamics]]
    report = {
        "method": {
            "label": method_label(
                spec,
                config,
                refit_steps=0 if refit is None else int(refit["steps"]),
                refit_rounds=0 if refit is None else len(refit.get("rigid_rounds", [])),
                refit_encoder_steps=0 if refit is None else int(refit.get("encoder_regression", {}).get("steps", 0)),
            ),
            "dynamics": spec.dynamics,
            "without_dynamics_loss": float(config.loss_weights.dyn) == 0.0,
            "leaky_decoder": spec.unpool_with_ground_truth_indices,
            "decoder_kind": spec.decoder_kind,
            "conditioning_frames": evaluate.conditioning_frames(spec),
            "encoder_context": spec.encoder_context,
            "initial_state_frames": spec.initial_state_frames,
            "initial_state_fit_steps": spec.initial_state_fit_steps,
            "initial_state_symmetry_check": spec.initial_state_symmetry_check,
            "initial_state_consensus_angle": spec.initial_state_consensus_angle,
            "initial_state_consensus_starts": list(spec.initial_state_consensus_starts),
            "initial_state_pair_starts": spec.initial_state_pair_starts,
            "initial_state_fit_rolls": spec.initial_state_fit_rolls,
            "dynamics_parameter_count": baselines.parameter_count(dynamics_params),
            "loss_weights": {name: float(value) for name, value in config.loss_weights.items()},
        },
        "dataset": {
            "path": str(config.dataset.path),
            "preset": dataset.metadata.get("preset"),
            "num_trajectories": int(dataset.images.shape[0]),
            "num_frames": int(dataset.images.shape[1]),
            "image_size": int(dataset.images.shape[2]),
            "dt": float(dataset.metadata["dt"]),
        },
        "splits": {name: int(len(index)) for name, index in splits.items()},
        "checkpoint": {"which": checkpoint, "step": step},
        # The decoder refitted alone after the fine-tuning (so3jax.decoder_refit), its rounds
        # and its encoder's regression, if applied.
        "decoder_refit": None
        if refit is None
        else {
            name: refit[name]
            for name in ("steps", "seconds", "mse", "rigid_rounds", "encoder_regression")
            if name in refit
        },
        "budget": {
            "train_steps": step,
            "batch_size": int(config.training.batch_size),
            "seq_len": int(config.training.seq_len),
            "train_minutes": round(_training_minutes(records), 2),
            "devices": [str(device) for device in jax.devices()],
        },
        "protocol": {
            "first_scored_frame": protocol.first_scored_frame,
            "horizon": protocol.horizon,
            "scored_frames": [protocol.first_scored_frame, protocol.num_frames - 1],
            "mse_scale": evaluate.MSE_SCALE,
            "description": "pixel MSE x mse_scale; mean and std over trajectories of the mean over scored frames",
            "seconds_per_split": seconds,
        },
        "pixel_mse": rows,
        # How many trajectories of each split took each start of the state's fit (the
        # window's own first, then the consensus at each of initial_state_consensus_starts,
        # then the pairs' lines, the best unfitted first).
        "initial_state_starts": {
            split: np.bincount(
                result.chosen_starts,
                minlength=1 + len(spec.initial_state_consensus_starts) + spec.initial_state_pair_starts,
            ).tolist()
            for split, result in results.items()
        },
        "latent": latent,
        "latent_val": latent_val,
        "figures": figure_paths,
        "config": json.loads(config.to_json_best_effort()),
    }
    atomic.write_text(workdir / EVAL_FILE, json.dumps(report, indent=2) + "\n")
    return report
