"""Diagnostic: how sharp can a decoder get when it is fed the true rotations?

    python -m experiments.decoder_capacity --dataset=data/uniform_prism_mujoco_n1000_t100_s28_seed0 \
        --decoder_kind=ray --steps=1000
    python -m experiments.decoder_capacity --dataset=data/uniform_prism_mujoco_n1000_t100_s28_seed0 \
        --input_octaves=4 --steps=3000 --batch_size=64 --schedule=cosine --report_every=500

Trains the decoder alone on ``(R_t, I_t)`` pairs of the training split, with the true
``R_t`` as its input (the body frame is then the dataset's), and prints the validation
MSE of ``D(R_t)`` against the mean-image MSE every few hundred steps. This separates the
two halves of the autoencoder's floor: what the decoder can draw in a budget, and what the
encoder loses by not knowing the rotation. It uses the true rotations, so it is a
measurement of the architecture and never a way to train the model.
"""

import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from absl import app, flags

from experiments.configs import default as default_config
from so3jax import baselines, data, evaluate, model, windows
from so3jax.networks import DECODER_KINDS

_DATASET = flags.DEFINE_string("dataset", None, "dataset directory (datagen output)", required=True)
_KIND = flags.DEFINE_enum("decoder_kind", "mirror", list(DECODER_KINDS), "decoder variant")
_STEPS = flags.DEFINE_integer("steps", 1000, "Adam steps")
_BATCH = flags.DEFINE_integer("batch_size", 160, "frames a step (the train step's 32 x 5)")
_WIDTH = flags.DEFINE_integer("ray_width", 64, "ray decoder: hidden units")
_DEPTH = flags.DEFINE_integer("ray_depth", 3, "ray decoder: hidden layers")
_OCTAVES = flags.DEFINE_integer("ray_octaves", 0, "ray decoder: Fourier octaves")
_INPUT_OCTAVES = flags.DEFINE_integer(
    "input_octaves", 0, "mirror decoder: Fourier octaves of its six inputs (config.model.decoder_input_octaves)"
)
_HIDDEN = flags.DEFINE_list(
    "decoder_hidden", ["84", "120"], "mirror decoder: its two hidden layers (config.model.decoder_hidden)"
)
_LR = flags.DEFINE_float("learning_rate", 1e-3, "Adam learning rate")
_SCHEDULE = flags.DEFINE_enum(
    "schedule", "constant", ["constant", "cosine"], "Adam step: constant, or a cosine decay to 1 %"
)
_EVERY = flags.DEFINE_integer("report_every", 250, "steps between validation reports")


def main(argv):
    del argv
    dataset = data.load_dataset(_DATASET.value)
    defaults = default_config.get_config()  # the split every training config uses
    splits = windows.split_trajectories(
        dataset.images.shape[0],
        test_fraction=defaults.dataset.test_fraction,
        val_fraction=defaults.dataset.val_fraction,
        seed=defaults.seed,
    )
    size = dataset.images.shape[2]
    spec = model.ModelSpec(
        image_size=size, decoder_kind=_KIND.value, conv_impl="matmul_vjp", conv_chunk_size=80,
        ray_decoder_width=_WIDTH.value, ray_decoder_depth=_DEPTH.value, ray_decoder_octaves=_OCTAVES.value,
        decoder_input_octaves=_INPUT_OCTAVES.value, decoder_hidden=tuple(int(n) for n in _HIDDEN.value),
    )  # fmt: skip
    _, decoder = model.networks(spec)
    train_images = dataset.images[splits["train"]].reshape(-1, size, size, 3)
    train_rotations = np.asarray(dataset.rotations[splits["train"]], np.float32).reshape(-1, 3, 3)
    val_pick = np.random.default_rng(0).choice(len(splits["val"]) * dataset.images.shape[1], 2000, replace=False)
    val_images = jnp.asarray(dataset.images[splits["val"]].reshape(-1, size, size, 3)[val_pick], jnp.float32) / 255
    val_latents = baselines.latent_from_rotation(
        jnp.asarray(np.asarray(dataset.rotations[splits["val"]], np.float32).reshape(-1, 3, 3)[val_pick])
    )
    mean_image = evaluate.mean_training_image(dataset.images[splits["train"]])
    mean_mse = float(jnp.mean((val_images - mean_image) ** 2))

    variables = decoder.init(jax.random.key(0), val_latents[:2], train=False)
    params, stats = variables["params"], variables.get("batch_stats", {})
    schedule = optax.cosine_decay_schedule(_LR.value, _STEPS.value, alpha=0.01)
    optimizer = optax.adam(schedule if _SCHEDULE.value == "cosine" else _LR.value)
    opt_state = optimizer.init(params)

    @jax.jit
    def step(params, stats, opt_state, latents, images):
        def loss(params):
            out, updates = decoder.apply(
                {"params": params, "batch_stats": stats}, latents, train=True, mutable=["batch_stats"]
            )
            return jnp.mean((out - images) ** 2), updates.get("batch_stats", {})

        (value, stats), grads = jax.value_and_grad(loss, has_aux=True)(params)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), stats, opt_state, value

    @jax.jit
    def val_mse(params, stats):
        out = decoder.apply({"params": params, "batch_stats": stats}, val_latents, train=False)
        return jnp.mean((out - val_images) ** 2)

    rng = np.random.default_rng(1)
    print(f"decoder {_KIND.value}: val MSE of D(true R) against the mean image's {mean_mse:.4f}")
    tick = time.perf_counter()
    for i in range(1, _STEPS.value + 1):
        pick = rng.integers(0, len(train_images), _BATCH.value)
        latents = baselines.latent_from_rotation(jnp.asarray(train_rotations[pick]))
        images = jnp.asarray(train_images[pick], jnp.float32) / 255
        params, stats, opt_state, value = step(params, stats, opt_state, latents, images)
        if i % _EVERY.value == 0 or i == _STEPS.value:
            print(
                f"step {i:6d}  train {float(value):.4f}  val {float(val_mse(params, stats)):.4f}  "
                f"({time.perf_counter() - tick:.0f} s)",
                flush=True,
            )


if __name__ == "__main__":
    app.run(main)
