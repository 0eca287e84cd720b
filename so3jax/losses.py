"""The five loss terms of the paper, each a named function with its formula.

Notation of the paper (section "Loss functions"): images ``I_t``, encoder pipeline
``E`` (image -> SO(3)), decoder pipeline ``D``, predicted quaternions ``q_hat_t``,
encoded rotations ``R_enc_t`` and predicted ``R_hat_t``, encoded momenta ``Pi_enc_t``
and predicted ``Pi_hat_t``. Means run over trajectories ``k`` (windows here) and time.
"MSE" is the mean over every pixel and channel, as the public code's ``nn.MSELoss``.

Weights (`LossWeights`): the paper writes ``loss_gamma = 1 1 1 0.1`` for four weights
next to an unweighted ``L_ae``. We map them, in the order the paper lists its terms, to
``(L_dyn, L_latent_R, L_latent_pi, L_energy)``: total =
``w_ae L_ae + 1 L_dyn + 1 L_latent_R + 1 L_latent_pi + 0.1 L_energy`` with ``w_ae = 1``.
The baselines replace the three latent terms by ``L_latent_z`` (`latent_vector_loss`).
"""

from typing import NamedTuple

import jax.numpy as jnp
from jaxtyping import Array, Float

from so3jax import dynamics, so3


class LossWeights(NamedTuple):
    """Weight of each loss term in the total."""

    ae: float = 1.0
    dyn: float = 1.0
    latent_rotation: float = 1.0
    latent_momentum: float = 1.0
    energy: float = 0.1
    latent_vector: float = 1.0


def reconstruction_loss(
    images: Float[Array, "*b h w c"], reconstructions: Float[Array, "*b h w c"]
) -> Float[Array, ""]:
    """``L_ae = 1/(NT) sum_k sum_t || I_t^k - (D o E)(I_t^k) ||^2`` (as a per-pixel MSE).

    Args:
      images: ground-truth frames in [0, 1].
      reconstructions: the same frames encoded and decoded.

    Returns:
      Scalar mean squared error.
    """
    return jnp.mean((images - reconstructions) ** 2)


def dynamics_loss(images: Float[Array, "*b h w c"], predictions: Float[Array, "*b h w c"]) -> Float[Array, ""]:
    """``L_dyn = 1/(NT) sum_k sum_{t>=1} || I_t^k - D(q_hat_t^k) ||^2`` (per-pixel MSE).

    Args:
      images: ground-truth frames ``t = 1 .. tau-1`` of each window.
      predictions: frames decoded from the predicted rotations at the same steps.

    Returns:
      Scalar mean squared error.
    """
    return jnp.mean((images - predictions) ** 2)


def latent_rotation_loss(encoded: Float[Array, "*b 3 3"], predicted: Float[Array, "*b 3 3"]) -> Float[Array, ""]:
    """``L_latent_R = 1/(NT) sum_k sum_{t>=1} || I_3 - R_enc_t^k (R_hat_t^k)^T ||_F^2``.

    Args:
      encoded: encoded rotations at steps ``t = 1 .. tau-1``.
      predicted: predicted rotations at the same steps.

    Returns:
      Scalar mean of the squared Frobenius distance, ``4 (1 - cos angle)`` each.
    """
    return jnp.mean(so3.geodesic_distance_squared_frobenius(encoded, predicted))


def latent_momentum_loss(encoded: Float[Array, "*b 3"], predicted: Float[Array, "*b 3"]) -> Float[Array, ""]:
    """``L_latent_pi = 1/(NT) sum_k sum_t || Pi_enc_t^k - Pi_hat_t^k ||^2``.

    Args:
      encoded: momenta ``J Omega(R_enc_t, R_enc_{t+1})`` from consecutive encodings.
      predicted: momenta of the rollout at the same steps.

    Returns:
      Scalar mean over windows and steps of the squared Euclidean distance.
    """
    return jnp.mean(jnp.sum((encoded - predicted) ** 2, axis=-1))


def energy_loss(encoded_momenta: Float[Array, "b t 3"], inverse_inertia: Float[Array, "3 3"]) -> Float[Array, ""]:
    """``L_energy = 1/(N(T+1)) sum_k sum_t (E_t^k - mean_t E^k)^2``, ``E = h(Pi_enc; J^-1)``.

    The variance over time of the energy of the encoded momenta: zero when the encoded
    motion conserves energy under the learned inertia.

    Args:
      encoded_momenta: ``(B, T, 3)`` encoded momenta of each window.
      inverse_inertia: ``(3, 3)`` learned ``J^-1``.

    Returns:
      Scalar mean over windows of the energy's variance over time.
    """
    energies = dynamics.energy(encoded_momenta, inverse_inertia)
    return jnp.mean(jnp.var(energies, axis=-1))


def latent_vector_loss(encoded: Float[Array, "*b 6"], predicted: Float[Array, "*b 6"]) -> Float[Array, ""]:
    """The baselines' latent term: MSE between encoded and predicted 6-d latents.

    The paper's "MSE loss between the encoder generated latent vectors and the baseline
    latent vectors" (appendix "Baselines"); the Lie-Poisson model does not use it.

    Args:
      encoded: ``z = (u, v)`` of the encoded rotations at the predicted steps.
      predicted: the baseline's free (unprojected) latents at the same steps.

    Returns:
      Scalar mean over every entry.
    """
    return jnp.mean((encoded - predicted) ** 2)
