"""Evaluation of a trained model (first part: the autoencoder against the mean image).

`reconstruction_report` answers "has the autoencoder learned anything?": the pixel MSE of
``D(E(I))`` on every frame of a split, next to the MSE of always answering the mean
training image. One function for one trajectory, ``jax.vmap`` over trajectories, jitted.
The rollout evaluation of the paper's table builds on these pieces.
"""

import jax
import jax.numpy as jnp
import numpy as np

from so3jax import model


def _trajectory_reconstruction_mse(spec: model.ModelSpec, variables, frames: jax.Array) -> jax.Array:
    """Per-frame MSE of ``D(E(I_t))`` for one trajectory ``(T, H, W, 3)`` in [0, 1]."""
    rotations, _ = model.encode(spec, variables, frames, train=False)
    decoded, _ = model.decode(spec, variables, rotations, train=False)
    return jnp.mean((decoded - frames) ** 2, axis=(-3, -2, -1))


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
        "num_frames": int(images.shape[0] * images.shape[1]),
    }


def mean_training_image(images: np.ndarray, *, chunk: int = 64) -> np.ndarray:
    """The mean frame ``(H, W, 3)`` in [0, 1] of ``(N, T, H, W, 3)`` uint8 images."""
    total = np.zeros(images.shape[2:], np.float64)
    for begin in range(0, len(images), chunk):
        total += np.asarray(images[begin : begin + chunk], np.float64).sum(axis=(0, 1))
    return (total / (images.shape[0] * images.shape[1]) / 255.0).astype(np.float32)
