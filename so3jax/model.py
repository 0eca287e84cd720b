"""The model as pure functions: images -> SO(3) -> Lie-Poisson rollout -> images.

For a window of ``tau`` frames ``I_0 .. I_{tau-1}``:

1. every frame is encoded, ``R_enc_t = gram_schmidt(E(I_t))``;
2. the initial state comes from the first two encodings: ``q_0 = quat(R_enc_0)``,
   ``Omega_0 = log(R_enc_0^T R_enc_1) / dt`` and ``pi_0 = J Omega_0``;
3. ``(q, pi)`` is rolled out ``tau - 1`` frames with the learned ``J^-1``;
4. each predicted rotation ``R_hat_t`` (``t >= 1``) is decoded from its own
   ``s2s2_from_rotation`` alone, and every encoding is decoded for the autoencoder term.

The learned parameters are ``{"encoder", "decoder", "inertia"}``; ``inertia`` holds the
6 numbers of ``J = spd_from_params(.)`` (the physical tensor, so its eigenvalues can be
read as principal moments; ``J^-1`` is its inverse).
"""

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from so3jax import dynamics, inertia, so3
from so3jax.losses import (
    LossWeights,
    dynamics_loss,
    energy_loss,
    latent_momentum_loss,
    latent_rotation_loss,
    reconstruction_loss,
)
from so3jax.networks import Decoder, DecoderKind, Encoder

Variables = dict[str, Any]
Windows = Float[Array, "batch tau height width 3"]


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """Everything the forward pass needs to know that is not a learned parameter.

    Attributes:
      image_size: side of the square frames.
      decoder_kind: ``"mirror"`` (the paper's shapes) or ``"upsample"``.
      frame_dt: time between frames in the model's time unit (``1e-3`` in seconds as the
        paper, or ``1.0`` when time is measured in frames).
      solver: ``so3jax.dynamics.rollout`` solver.
      initial_inertia: ``J`` at initialisation (isotropic by default).
      conv_impl: `so3jax.layers` convolution implementation (same mathematics).
      pool_impl: `so3jax.layers` max-pool implementation (same mathematics).
      conv_chunk_size: images per chunk of the convolution blocks (0: no chunking).
    """

    image_size: int = 28
    decoder_kind: DecoderKind = "mirror"
    frame_dt: float = 1e-3
    solver: str = "rk4"
    initial_inertia: tuple[float, float, float] = (1.0, 1.0, 1.0)
    conv_impl: str = "xla"
    pool_impl: str = "xla"
    conv_chunk_size: int = 0


class WindowPrediction(NamedTuple):
    """What one forward pass over a batch of windows produces.

    Attributes:
      encoded_rotations: ``(B, tau, 3, 3)`` ``R_enc_t``.
      reconstructions: ``(B, tau, H, W, 3)`` ``D(E(I_t))``.
      predicted_rotations: ``(B, tau, 3, 3)`` rollout rotations (``t = 0`` is ``R_enc_0``).
      predicted_momenta: ``(B, tau, 3)`` rollout ``pi_t``.
      predictions: ``(B, tau - 1, H, W, 3)`` frames ``t = 1 ..`` decoded from predictions.
      encoded_momenta: ``(B, tau - 1, 3)`` ``J Omega(R_enc_t, R_enc_{t+1})``.
      inverse_inertia: ``(3, 3)`` learned ``J^-1``.
    """

    encoded_rotations: jax.Array
    reconstructions: jax.Array
    predicted_rotations: jax.Array
    predicted_momenta: jax.Array
    predictions: jax.Array
    encoded_momenta: jax.Array
    inverse_inertia: jax.Array


def networks(spec: ModelSpec) -> tuple[Encoder, Decoder]:
    """The encoder and decoder modules of a model spec."""
    encoder = Encoder(conv_impl=spec.conv_impl, pool_impl=spec.pool_impl, chunk_size=spec.conv_chunk_size)
    decoder = Decoder(
        image_size=spec.image_size, kind=spec.decoder_kind, conv_impl=spec.conv_impl, chunk_size=spec.conv_chunk_size
    )
    return encoder, decoder


def init_variables(spec: ModelSpec, *, key: jax.Array) -> Variables:
    """Initial ``{"params": ..., "batch_stats": ...}`` of a model.

    Args:
      spec: the model's shapes and constants.
      key: PRNG key for the network initialisers.

    Returns:
      Flax variables; ``params["inertia"]`` encodes ``diag(spec.initial_inertia)``.
    """
    encoder, decoder = networks(spec)
    encoder_key, decoder_key = jax.random.split(key)
    image = jnp.zeros((2, spec.image_size, spec.image_size, 3), jnp.float32)
    encoder_variables = encoder.init(encoder_key, image, train=False)
    decoder_variables = decoder.init(decoder_key, jnp.zeros((2, 6), jnp.float32), train=False)
    inertia_params = inertia.params_from_spd(jnp.diag(jnp.asarray(spec.initial_inertia, jnp.float32)))
    return {
        "params": {
            "encoder": encoder_variables["params"],
            "decoder": decoder_variables["params"],
            "inertia": inertia_params,
        },
        "batch_stats": {"encoder": encoder_variables["batch_stats"], "decoder": decoder_variables["batch_stats"]},
    }


def _apply(module, params, batch_stats, inputs, train: bool):
    variables = {"params": params, "batch_stats": batch_stats}
    if train:
        outputs, updates = module.apply(variables, inputs, train=True, mutable=["batch_stats"])
        return outputs, updates["batch_stats"]
    return module.apply(variables, inputs, train=False), batch_stats


def encode(spec: ModelSpec, variables: Variables, images: Float[Array, "n h w 3"], *, train: bool = False):
    """Images -> rotations ``gram_schmidt(E(I))``.

    Args:
      spec: the model spec.
      variables: Flax variables from `init_variables`.
      images: ``(n, H, W, 3)`` floats in [0, 1].
      train: batch statistics mode.

    Returns:
      ``((n, 3, 3) rotations, updated encoder batch_stats)``.
    """
    encoder, _ = networks(spec)
    latents, stats = _apply(encoder, variables["params"]["encoder"], variables["batch_stats"]["encoder"], images, train)
    return so3.gram_schmidt(latents[..., :3], latents[..., 3:]), stats


def decode(spec: ModelSpec, variables: Variables, rotations: Float[Array, "n 3 3"], *, train: bool = False):
    """Rotations -> images, through the 6 numbers of `so3.s2s2_from_rotation` alone.

    Args:
      spec: the model spec.
      variables: Flax variables.
      rotations: ``(n, 3, 3)``.
      train: batch statistics mode.

    Returns:
      ``((n, H, W, 3) images, updated decoder batch_stats)``.
    """
    _, decoder = networks(spec)
    u, v = so3.s2s2_from_rotation(rotations)
    latents = jnp.concatenate([u, v], axis=-1)
    return _apply(decoder, variables["params"]["decoder"], variables["batch_stats"]["decoder"], latents, train)


def inverse_inertia_of(params: Variables) -> Float[Array, "3 3"]:
    """The learned ``J^-1`` of a parameter tree."""
    return jnp.linalg.inv(inertia.spd_from_params(params["inertia"]))


def initial_state(rotation_0, rotation_1, inertia_tensor, frame_dt: float) -> dynamics.RigidBodyState:
    """``(q_0, pi_0)`` from two consecutive rotations: ``pi_0 = J log(R0^T R1) / dt``.

    Args:
      rotation_0: ``(..., 3, 3)`` first rotation.
      rotation_1: ``(..., 3, 3)`` the next frame's rotation.
      inertia_tensor: ``(3, 3)`` ``J``.
      frame_dt: time between the frames.

    Returns:
      The state at the first frame.
    """
    omega = so3.angular_velocity(rotation_0, rotation_1, frame_dt)
    return dynamics.RigidBodyState(q=so3.rotation_to_quaternion(rotation_0), pi=omega @ inertia_tensor.T)


def predict_windows(spec: ModelSpec, variables: Variables, windows: Windows, *, train: bool):
    """The full forward pass over a batch of windows (steps 1-4 of the module docstring).

    Args:
      spec: the model spec.
      variables: Flax variables.
      windows: ``(B, tau, H, W, 3)`` float frames in [0, 1], ``tau >= 3``.
      train: batch statistics mode.

    Returns:
      ``(WindowPrediction, new batch_stats)``.
    """
    batch, tau = windows.shape[:2]
    if tau < 3:
        raise ValueError(f"windows need at least 3 frames (2 to condition, 1 to predict), got {tau}")
    params = variables["params"]
    encoded, encoder_stats = encode(spec, variables, windows.reshape(batch * tau, *windows.shape[2:]), train=train)
    encoded = encoded.reshape(batch, tau, 3, 3)
    inertia_tensor = inertia.spd_from_params(params["inertia"])
    inverse_inertia = jnp.linalg.inv(inertia_tensor)
    omegas = so3.angular_velocity(encoded[:, :-1], encoded[:, 1:], spec.frame_dt)
    encoded_momenta = omegas @ inertia_tensor.T
    start = initial_state(encoded[:, 0], encoded[:, 1], inertia_tensor, spec.frame_dt)
    rollout = jax.vmap(
        lambda q, pi: dynamics.rollout(q, pi, inverse_inertia, spec.frame_dt, tau - 1, solver=spec.solver)
    )
    states = rollout(start.q, start.pi)
    predicted = so3.quaternion_to_rotation(states.q)
    # One decoder call for reconstructions and predictions: one set of batch statistics.
    to_decode = jnp.concatenate([encoded.reshape(-1, 3, 3), predicted[:, 1:].reshape(-1, 3, 3)], axis=0)
    decoded, decoder_stats = decode(spec, variables, to_decode, train=train)
    reconstructions = decoded[: batch * tau].reshape(windows.shape)
    predictions = decoded[batch * tau :].reshape(batch, tau - 1, *windows.shape[2:])
    prediction = WindowPrediction(
        encoded_rotations=encoded,
        reconstructions=reconstructions,
        predicted_rotations=predicted,
        predicted_momenta=states.pi,
        predictions=predictions,
        encoded_momenta=encoded_momenta,
        inverse_inertia=inverse_inertia,
    )
    return prediction, {"encoder": encoder_stats, "decoder": decoder_stats}


def loss_terms(windows: Windows, prediction: WindowPrediction) -> dict[str, jax.Array]:
    """Every loss term of a forward pass, unweighted.

    Args:
      windows: the ``(B, tau, H, W, 3)`` frames the prediction was made from.
      prediction: the forward pass.

    Returns:
      ``{"ae", "dyn", "latent_rotation", "latent_momentum", "energy"}`` scalars.
    """
    return {
        "ae": reconstruction_loss(windows, prediction.reconstructions),
        "dyn": dynamics_loss(windows[:, 1:], prediction.predictions),
        "latent_rotation": latent_rotation_loss(
            prediction.encoded_rotations[:, 1:], prediction.predicted_rotations[:, 1:]
        ),
        # Encoded momenta exist for t = 0 .. tau-2; t = 0 is the rollout's own start.
        "latent_momentum": latent_momentum_loss(
            prediction.encoded_momenta[:, 1:], prediction.predicted_momenta[:, 1:-1]
        ),
        "energy": energy_loss(prediction.encoded_momenta, prediction.inverse_inertia),
    }


def total_loss(terms: dict[str, jax.Array], weights: LossWeights) -> jax.Array:
    """Weighted sum of the loss terms."""
    return sum(getattr(weights, name) * value for name, value in terms.items())
