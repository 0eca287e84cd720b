"""Diagnostic: how well does the paper's encoder learn a pose-first run's labels?

    python -m experiments.encoder_capacity --workdir=runs/pose/nu_cube --steps=6000 --loss=angle

Trains the paper's encoder alone on a pose-first run's cached labels
(``WORKDIR/pose_init/label.npz``, so3jax/pose_init.py: every labelled training frame with
its fitted rotation) and every 1000 steps prints the encoder's alignment residual
(so3jax.alignment, the figure `experiments.evaluate` reports) on 40 validation and 40
training trajectories against the dataset's true rotations, with its quantiles, and the
validation frames' share within 0.2 rad by how face-on the camera sees the box
(`so3jax.alignment.residual_by_view`). Equal
train and validation figures mean the encoder underfits rather than overfits; a long tail
of large angles is frames whose pose one image cannot tell. ``--context=5 --offset=4``
trains the model's context encoder instead (each frame with the four before it,
`so3jax.model.ModelSpec.encoder_context`; here a trajectory's first frames repeat its
frame 0 in place of the frames they lack); ``--stride=2`` stacks every second frame
instead, a context that reaches twice as far back for the same input. It reads the true rotations,
so it is a measurement of the encoder and its loss, never a way to train the model.
"""

import json
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from absl import app, flags

from so3jax import alignment, augment, data, model, windows

_WORKDIR = flags.DEFINE_string("workdir", None, "A pose-first run directory with pose_init/label.npz.", required=True)
_STEPS = flags.DEFINE_integer("steps", 6000, "Adam steps")
_BATCH = flags.DEFINE_integer("batch_size", 64, "frames a step")
_LR = flags.DEFINE_float("learning_rate", 1e-3, "peak Adam learning rate")
_COSINE = flags.DEFINE_bool("cosine", True, "cosine decay to 1 % of the peak (else constant)")
_ROLL = flags.DEFINE_float("max_roll", 0.0, "camera-roll augmentation: largest roll angle, radians (0: none)")
_LOSS = flags.DEFINE_enum(
    "loss", "chordal", ["squared", "angle", "chordal"], "squared Frobenius, geodesic angle, or chordal distance"
)
_EVERY = flags.DEFINE_integer("report_every", 1000, "steps between reports")
_CONTEXT = flags.DEFINE_integer("context", 1, "frames the encoder sees for one rotation, stacked on the channels")
_STRIDE = flags.DEFINE_integer("stride", 1, "frames between two stacked frames")
_OFFSET = flags.DEFINE_integer(
    "offset", 0, "place of the encoded frame in its stack: context - 1 is the model's (the frames before it only)"
)
QUANTILES = (0.1, 0.5, 0.8, 0.9, 0.95, 0.99)


def rotation_loss(encoded: jax.Array, target: jax.Array, kind: str) -> jax.Array:
    """Mean ``|R - R*|_F^2``, geodesic angle, or chordal distance ``|R - R*|_F`` of ``(n, 3, 3)`` pairs."""
    squared = jnp.sum((encoded - target) ** 2, axis=(-2, -1))
    if kind == "squared":
        return jnp.mean(squared)
    if kind == "chordal":
        return jnp.mean(jnp.sqrt(squared + 1e-8))
    cosine = (jnp.trace(jnp.swapaxes(encoded, -1, -2) @ target, axis1=-2, axis2=-1) - 1.0) / 2.0
    return jnp.mean(jnp.arccos(jnp.clip(cosine, -1.0 + 1e-6, 1.0 - 1e-6)))


def main(argv):
    del argv
    workdir = pathlib.Path(_WORKDIR.value)
    labels_path = workdir / "pose_init" / "label.npz"
    if not labels_path.is_file():
        raise app.UsageError(f"{labels_path} not found: is {workdir} a pose-first run past its label stage?")
    config = json.loads((workdir / "config.json").read_text())
    dataset = data.load_dataset(config["dataset"]["path"])
    split = windows.split_trajectories(
        dataset.images.shape[0], test_fraction=config["dataset"]["test_fraction"],
        val_fraction=config["dataset"]["val_fraction"], seed=config["seed"],
    )  # fmt: skip
    with np.load(labels_path) as stored:
        labels, count = stored["rotations"], int(stored["count"])
    train = split["train"][:count]
    size = dataset.images.shape[2]
    context, offset, num_frames = _CONTEXT.value, _OFFSET.value, dataset.images.shape[1]
    if not 0 <= offset < context:
        raise app.UsageError(f"--offset={offset} must be in 0 .. --context - 1 = {context - 1}")
    if _STRIDE.value < 1:
        raise app.UsageError(f"--stride={_STRIDE.value} must be a positive number of frames")

    def stack(trajectories):
        # (n, T, H, W, 3) -> (n, T, H, W, 3 context): frame t with frames t + stride (j - offset),
        # j = 0 .. context - 1, on the channels, oldest first (so3jax.model.context_stacks),
        # indices clamped to the trajectory, so every frame has a stack.
        offsets = _STRIDE.value * (np.arange(context) - offset)
        index = np.clip(np.arange(num_frames)[:, None] + offsets, 0, num_frames - 1)
        stacked = np.moveaxis(trajectories[:, index], 2, -2)  # (n, T, H, W, context, 3)
        return stacked.reshape(*trajectories.shape[:2], size, size, 3 * context)

    frames = jnp.asarray(stack(np.asarray(dataset.images[train])).reshape(-1, size, size, 3 * context))
    targets = jnp.asarray(labels.reshape(-1, 3, 3), jnp.float32)
    probes = {
        name: (
            jnp.asarray(stack(np.asarray(dataset.images[index[:40]])), jnp.float32) / 255.0,
            dataset.rotations[index[:40]],
        )
        for name, index in (("val", split["val"]), ("train", train))
    }
    view_axis = alignment.view_axis(dataset.metadata)
    on_cpu = jax.default_backend() == "cpu"
    spec = model.ModelSpec(
        image_size=size, frame_dt=1.0, conv_impl="matmul_vjp" if on_cpu else "xla",
        pool_impl="mask_vjp" if on_cpu else "xla", encoder_context=context,
    )  # fmt: skip
    variables = model.init_variables(spec, key=jax.random.PRNGKey(0))
    params, stats = variables["params"]["encoder"], variables["batch_stats"]["encoder"]
    schedule = optax.cosine_decay_schedule(_LR.value, _STEPS.value, alpha=0.01) if _COSINE.value else _LR.value
    optimizer = optax.adam(schedule)
    opt_state = optimizer.init(params)

    def with_encoder(params, stats):
        return {
            "params": {**variables["params"], "encoder": params},
            "batch_stats": {**variables["batch_stats"], "encoder": stats},
        }

    def loss_fn(params, stats, images, rotations):
        encoded, new_stats = model.encode(spec, with_encoder(params, stats), images, train=True)
        return rotation_loss(encoded, rotations, _LOSS.value), new_stats

    @jax.jit
    def step(params, stats, opt_state, key):
        index_key, angle_key = jax.random.split(key)
        index = jax.random.randint(index_key, (_BATCH.value,), 0, frames.shape[0])
        images, rotations = frames[index].astype(jnp.float32) / 255.0, targets[index]
        if _ROLL.value > 0:
            angles = jax.random.uniform(angle_key, (_BATCH.value,), minval=-_ROLL.value, maxval=_ROLL.value)
            images, rotations = augment.roll_images(images, angles), augment.roll_rotations(rotations, angles)
        (loss, stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, stats, images, rotations)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), stats, opt_state, loss

    @jax.jit
    def encode(params, stats, images):
        return model.encode(spec, with_encoder(params, stats), images, train=False)[0]

    start, losses = time.perf_counter(), []
    for index in range(_STEPS.value):
        params, stats, opt_state, loss = step(params, stats, opt_state, jax.random.PRNGKey(index + 1))
        if index % 10 == 0:
            losses.append(float(loss))
        if (index + 1) % _EVERY.value == 0 or index + 1 == _STEPS.value:
            line = f"step {index + 1} ({time.perf_counter() - start:.0f} s) train loss {np.mean(losses[-20:]):.4f}"
            for name, (images, truth) in probes.items():
                encoded = np.stack([np.asarray(encode(params, stats, trajectory)) for trajectory in images])
                angles = alignment.align_latent_frame(encoded, np.asarray(truth, np.float64)).angles_rad
                quantiles = " ".join(f"{q:.3f}" for q in np.quantile(angles, QUANTILES))
                line += (
                    f" | {name}: mean {angles.mean():.3f} median {np.median(angles):.3f} rad, "
                    f"within 0.2 {np.mean(angles < 0.2):.2f}, quantiles {QUANTILES} {quantiles}"
                )
                if name == "val" and view_axis is not None:
                    rows = alignment.residual_by_view(angles, np.asarray(truth, np.float64), view_axis)
                    line += ", within 0.2 by degrees from face-on " + " ".join(
                        f"{row['face_on_deg'][0]:g}-{row['face_on_deg'][1]:g}: {row['fraction_within_0.2_rad']:.2f}"
                        for row in rows
                        if row["mean_rad"] is not None
                    )
            print(line, flush=True)


if __name__ == "__main__":
    app.run(main)
