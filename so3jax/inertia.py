"""Inertia tensors: a learnable SPD parameterisation and physical validation.

A moment-of-inertia tensor ``J`` (body frame) of a real body is symmetric positive
definite and its principal moments satisfy the triangle inequalities
``J1 + J2 >= J3`` for every ordering (because ``J_i = sum m (r_j^2 + r_k^2)``). The
paper's non-uniform cube ``J^-1`` is indefinite and its non-uniform prism breaks the
triangle inequality (BUILD_NOTES.md, "The paper's errata"); `validate_inertia` says so.

From images alone ``J`` is identifiable only up to a positive scale and a constant
rotation of the latent frame; `normalised_principal_moments` is the scale- and
frame-free summary to compare a learned tensor with the truth.
"""

import warnings

import jax
import jax.numpy as jnp
import numpy as np

from so3jax.typing import InertiaParams, Matrix3, Vector3


class NonPhysicalInertiaWarning(UserWarning):
    """An SPD tensor that no mass distribution has (triangle inequality fails)."""


def _softplus_inverse(x: jax.Array) -> jax.Array:
    # log(expm1(x)) written to stay accurate for large x, where expm1 overflows.
    return x + jnp.log(-jnp.expm1(-x))


def spd_from_params(params: InertiaParams) -> Matrix3:
    """Symmetric positive-definite matrix ``L L^T`` from 6 unconstrained numbers.

    ``L`` is lower triangular with diagonal ``softplus(params[0:3])`` and the
    sub-diagonal entries ``(L10, L20, L21) = params[3:6]``. Every real 6-vector gives an
    SPD matrix and every SPD matrix has exactly one preimage (the Cholesky factor),
    see `params_from_spd`.

    Args:
      params: ``(..., 6)`` unconstrained parameters.

    Returns:
      ``(..., 3, 3)`` symmetric positive-definite matrix.
    """
    diagonal = jax.nn.softplus(params[..., :3])
    zero = jnp.zeros_like(diagonal[..., 0])
    lower = jnp.stack(
        [
            jnp.stack([diagonal[..., 0], zero, zero], axis=-1),
            jnp.stack([params[..., 3], diagonal[..., 1], zero], axis=-1),
            jnp.stack([params[..., 4], params[..., 5], diagonal[..., 2]], axis=-1),
        ],
        axis=-2,
    )
    return lower @ jnp.swapaxes(lower, -1, -2)


def params_from_spd(matrix: Matrix3) -> InertiaParams:
    """Inverse of `spd_from_params`: the 6 parameters of an SPD matrix.

    Args:
      matrix: ``(..., 3, 3)`` symmetric positive-definite matrix.

    Returns:
      ``(..., 6)`` parameters ``p`` with ``spd_from_params(p) == matrix``.
    """
    lower = jnp.linalg.cholesky(matrix)
    diagonal = jnp.diagonal(lower, axis1=-2, axis2=-1)
    off_diagonal = jnp.stack([lower[..., 1, 0], lower[..., 2, 0], lower[..., 2, 1]], axis=-1)
    return jnp.concatenate([_softplus_inverse(diagonal), off_diagonal], axis=-1)


def normalised_principal_moments(matrix: Matrix3) -> Vector3:
    """Sorted eigenvalues divided by their sum: invariant to scale and to rotation.

    Args:
      matrix: ``(..., 3, 3)`` symmetric matrix (an inertia tensor ``J``).

    Returns:
      ``(..., 3)`` ascending eigenvalues normalised to sum to one.
    """
    eigenvalues = jnp.linalg.eigvalsh(matrix)
    return eigenvalues / jnp.sum(eigenvalues, axis=-1, keepdims=True)


def _symmetric_eigenvalues(matrix: np.ndarray, name: str, rtol: float) -> np.ndarray:
    # Shape, finiteness, symmetry and definiteness: the checks J and J^-1 share.
    matrix = np.asarray(matrix, dtype=np.float64)
    if matrix.shape != (3, 3):
        raise ValueError(f"{name} must be a 3x3 matrix, got shape {matrix.shape}")
    if not np.all(np.isfinite(matrix)):
        raise ValueError(f"{name} has non-finite entries: {matrix.tolist()}")
    asymmetry = np.max(np.abs(matrix - matrix.T))
    if asymmetry > rtol * np.max(np.abs(matrix)):
        raise ValueError(f"{name} is not symmetric (max |M - M^T| = {asymmetry:.3g}): {matrix.tolist()}")
    eigenvalues = np.linalg.eigvalsh(0.5 * (matrix + matrix.T))
    if eigenvalues[0] <= 0:
        raise ValueError(
            f"{name} is not positive definite (eigenvalues {np.round(eigenvalues, 6).tolist()}); "
            "no mass distribution has such an inertia tensor"
        )
    return eigenvalues


def validate_inertia(
    inertia: np.ndarray,
    *,
    name: str = "inertia",
    strict: bool = False,
    rtol: float = 1e-6,
) -> np.ndarray:
    """Checks that ``J`` could be the inertia tensor of a real body (host-side numpy).

    Args:
      inertia: ``(3, 3)`` candidate inertia tensor ``J`` (not its inverse).
      name: what to call the tensor in messages (e.g. a config field).
      strict: raise instead of warn when the triangle inequality fails.
      rtol: relative tolerance of the symmetry and triangle checks.

    Returns:
      The principal moments, ascending.

    Raises:
      ValueError: wrong shape, non-finite, not symmetric, or not positive definite;
        or, with ``strict=True``, principal moments breaking ``J1 + J2 >= J3``.

    Warns:
      NonPhysicalInertiaWarning: the triangle inequality fails and ``strict`` is False.
    """
    moments = _symmetric_eigenvalues(inertia, name, rtol)
    if moments[0] + moments[1] < moments[2] * (1 - rtol):
        message = (
            f"{name} breaks the triangle inequality J1 + J2 >= J3 of every real body: principal "
            f"moments {np.round(moments, 6).tolist()} give {moments[0] + moments[1]:.6g} < {moments[2]:.6g}"
        )
        if strict:
            raise ValueError(message)
        warnings.warn(message, NonPhysicalInertiaWarning, stacklevel=2)
    return moments


def validate_inverse_inertia(
    inverse_inertia: np.ndarray,
    *,
    name: str = "inverse_inertia",
    strict: bool = False,
    rtol: float = 1e-6,
) -> np.ndarray:
    """`validate_inertia` for a tensor given as ``J^-1``, as the paper's appendix does.

    Args:
      inverse_inertia: ``(3, 3)`` candidate ``J^-1``.
      name: what to call the tensor in messages.
      strict: raise instead of warn when the triangle inequality fails.
      rtol: relative tolerance of the symmetry and triangle checks.

    Returns:
      The principal moments of ``J``, ascending.

    Raises:
      ValueError: as `validate_inertia`, naming ``J^-1``.
    """
    _symmetric_eigenvalues(inverse_inertia, name, rtol)
    inertia = np.linalg.inv(np.asarray(inverse_inertia, dtype=np.float64))
    return validate_inertia(0.5 * (inertia + inertia.T), name=f"inverse of {name}", strict=strict, rtol=rtol)
