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
the stage afresh. `apply` puts a finished refit's decoder onto the variables of the
checkpoint it started from, and onto no other.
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

from so3jax import atomic, model, pose_init

REFIT_DIR = "decoder_refit"
_ENCODINGS, _STATE, _DECODER, _REPORT = "encodings.npz", "state.msgpack", "decoder.msgpack", "report.json"
_FIGURES = ("steps", "seconds", "mse", "start", "decoder")  # a finished refit's entries of report.json


@dataclasses.dataclass(frozen=True)
class RefitSpec:
    """Sizes of the decoder refit (module docstring).

    Attributes:
      steps: Adam steps (0: no refit).
      batch: frames a step, drawn uniformly with replacement from the training frames
        that have their encoder context.
      learning_rate: Adam's peak step size (cosine decay to 1 % of it over ``steps``).
      checkpoint_every: steps between saves of the stage's state.
    """

    steps: int = 3000
    batch: int = 64
    learning_rate: float = 3e-4
    checkpoint_every: int = 500

    def __post_init__(self):
        if not (isinstance(self.steps, int) and self.steps >= 0):
            raise ValueError(f"RefitSpec.steps must be a non-negative integer, got {self.steps!r}")
        for name in ("batch", "checkpoint_every"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) > 0):
                raise ValueError(f"RefitSpec.{name} must be a positive integer, got {getattr(self, name)!r}")
        if not (np.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ValueError(f"RefitSpec.learning_rate must be finite and positive, got {self.learning_rate!r}")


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
    optimizer = optax.adam(optax.cosine_decay_schedule(spec.learning_rate, max(1, spec.steps), alpha=0.01))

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


def _settings(spec: RefitSpec, start: str, train_images: np.ndarray) -> dict:
    return {**dataclasses.asdict(spec), "start": start, "train_shape": list(train_images.shape)}


def _read_report(cache_dir: pathlib.Path) -> dict:
    path = cache_dir / _REPORT
    return json.loads(path.read_text()) if path.is_file() else {}


def refit_decoder(
    spec: RefitSpec,
    model_spec: model.ModelSpec,
    variables: model.Variables,
    train_images: np.ndarray,
    *,
    key: jax.Array,
    cache_dir: pathlib.Path,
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
    variables = jax.tree.map(np.asarray, jax.device_get(variables))
    settings = _settings(spec, fingerprint(variables), train_images)
    report = _read_report(cache_dir)
    decoder_path = cache_dir / _DECODER
    if report.get("settings") == settings and (applied := apply(cache_dir, variables)) is not None:
        return applied
    resumable = report.get("settings") == settings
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
            atomic.write_with(encodings_path, lambda stream: np.savez(stream, rotations=rotations))
            atomic.write_text(cache_dir / _REPORT, json.dumps({"settings": settings}, indent=2) + "\n")
    optimizer, step_fn = make_refit_step(spec, model_spec, variables, train_images[:, context:], rotations)
    decoder_params, decoder_stats = variables["params"]["decoder"], variables["batch_stats"]["decoder"]
    state = {
        "step": 0,
        "params": decoder_params,
        "batch_stats": decoder_stats,
        "opt_state": optimizer.init(decoder_params),
    }
    seconds_before = 0.0
    state_path = cache_dir / _STATE
    if resumable and state_path.is_file():
        saved = flax.serialization.msgpack_restore(state_path.read_bytes())
        state = flax.serialization.from_state_dict(state, saved["state"])
        state["step"] = int(saved["state"]["step"])
        seconds_before = float(saved["seconds"])
        log(f"decoder refit: resumed from step {state['step']} of {spec.steps}")
    losses = []
    params, stats, opt_state = state["params"], state["batch_stats"], state["opt_state"]
    progress = tqdm(
        total=spec.steps, initial=state["step"], desc="decoder refit", unit="step", disable=not show_progress
    )
    for index in range(state["step"], spec.steps):
        params, stats, opt_state, mse = step_fn(params, stats, opt_state, jax.random.fold_in(key, index))
        if index >= spec.steps - 100 or index % 50 == 0:
            losses.append((index, float(mse)))
            progress.set_postfix(mse=f"{losses[-1][1]:.5f}")
        done = index + 1
        if write and (done % spec.checkpoint_every == 0 and done < spec.steps):
            saved = {"step": done, "params": params, "batch_stats": stats, "opt_state": opt_state}
            payload = {
                "state": flax.serialization.to_state_dict(jax.device_get(saved)),
                "seconds": seconds_before + time.perf_counter() - tick,
            }
            atomic.write_bytes(state_path, flax.serialization.msgpack_serialize(payload))
        progress.update(1)
    progress.close()
    refitted = _with_decoder(variables, jax.device_get(params), jax.device_get(stats))
    tail = [value for step, value in losses if step >= spec.steps - 100]
    figures = {
        "steps": spec.steps,
        "seconds": round(seconds_before + time.perf_counter() - tick, 1),
        "mse": float(np.mean(tail)) if tail else None,
        "start": settings["start"],
        "decoder": fingerprint(refitted),
    }
    if write:
        decoder = {"params": refitted["params"]["decoder"], "batch_stats": refitted["batch_stats"]["decoder"]}
        atomic.write_bytes(
            decoder_path, flax.serialization.msgpack_serialize(flax.serialization.to_state_dict(decoder))
        )
        atomic.write_text(cache_dir / _REPORT, json.dumps({**figures, "settings": settings}, indent=2) + "\n")
        state_path.unlink(missing_ok=True)
    log(f"decoder refit: {spec.steps} steps in {figures['seconds']:.0f} s, MSE {figures['mse']}")
    return refitted, figures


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
    target = {"params": variables["params"]["decoder"], "batch_stats": variables["batch_stats"]["decoder"]}
    decoder = flax.serialization.from_state_dict(target, flax.serialization.msgpack_restore(decoder_path.read_bytes()))
    refitted = _with_decoder(variables, decoder["params"], decoder["batch_stats"])
    if fingerprint(refitted) != figures["decoder"]:
        return None
    return refitted, figures


def finished_report(cache_dir: pathlib.Path) -> dict | None:
    """A finished refit's figures (`refit_decoder`'s report), or None."""
    report = _read_report(pathlib.Path(cache_dir))
    return {name: report[name] for name in _FIGURES} if "decoder" in report else None
