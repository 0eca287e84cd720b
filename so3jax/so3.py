"""Rotations: the S2xS2 map, quaternions, exp/log and the angular-velocity estimator.

Conventions, fixed once for the whole code base:

* A rotation matrix ``R`` maps body coordinates to world coordinates,
  ``x_world = R @ x_body``. Its **columns** are the body axes written in the world
  frame. Rigid-body kinematics are ``dR/dt = R hat(Omega)`` with ``Omega`` the angular
  velocity in the **body** frame.
* A quaternion is ``q = (w, x, y, z)``: scalar first, Hamilton product, the convention
  of MuJoCo's ``qpos``. ``q`` and ``-q`` are the same rotation; functions here that
  return a quaternion return the one with ``w >= 0``.
* ``exp`` maps a rotation vector ``omega`` (axis times angle, radians) to
  ``exp(hat(omega))``; ``log`` is its inverse on angles in ``[0, pi]``.

``exp`` and the quaternion ``log`` come from jaxlie (exact Taylor branches near the
identity, NaN-free gradients); the matrix-to-quaternion conversion is Markley's
best-conditioned-branch variant of Shepperd's method, written here because it is the
piece that decides accuracy near angle pi.
"""

import jax
import jax.numpy as jnp
import jaxlie

from so3jax.typing import Quaternion, Rotation, Scalar, Vector3


def hat(omega: Vector3) -> Rotation:
    """Skew-symmetric matrix with ``hat(omega) @ y == cross(omega, y)``.

    Args:
      omega: vector, shape ``(..., 3)``.

    Returns:
      ``(..., 3, 3)`` skew-symmetric matrix.
    """
    x, y, z = omega[..., 0], omega[..., 1], omega[..., 2]
    zero = jnp.zeros_like(x)
    return jnp.stack(
        [
            jnp.stack([zero, -z, y], axis=-1),
            jnp.stack([z, zero, -x], axis=-1),
            jnp.stack([-y, x, zero], axis=-1),
        ],
        axis=-2,
    )


def vee(matrix: Rotation) -> Vector3:
    """Inverse of `hat`, taken from the skew-symmetric part of ``matrix``.

    Args:
      matrix: ``(..., 3, 3)``; its symmetric part is ignored.

    Returns:
      ``(..., 3)`` vector ``w`` with ``hat(w) == (matrix - matrix^T) / 2``.
    """
    skew = 0.5 * (matrix - jnp.swapaxes(matrix, -1, -2))
    return jnp.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], axis=-1)


def _normalise(x: Vector3) -> Vector3:
    # The floor keeps an exactly-zero input finite instead of NaN; it never binds for
    # the encoder outputs this is used on.
    norm_sq = jnp.sum(x * x, axis=-1, keepdims=True)
    return x * jax.lax.rsqrt(jnp.maximum(norm_sq, jnp.finfo(x.dtype).tiny))


def gram_schmidt(u: Vector3, v: Vector3) -> Rotation:
    """The S2 x S2 -> SO(3) map of the paper (Falorsi et al. 2018).

    Builds the columns ``w1 = u/|u|``, ``w2 = normalise(v - <w1, v> w1)`` and
    ``w3 = w1 x w2``; ``u`` and ``v`` need not be unit vectors (this is also the
    projection ``pi`` of the paper). The orthogonalisation is done twice ("twice is
    enough"), which changes neither the value nor the derivative in exact arithmetic
    but keeps ``R^T R = I`` to float precision when ``u`` and ``v`` are nearly parallel.

    Args:
      u: ``(..., 3)``, first column direction.
      v: ``(..., 3)``, not parallel to ``u``.

    Returns:
      ``(..., 3, 3)`` rotation matrix with columns ``(w1, w2, w3)``.
    """
    w1 = _normalise(u)
    residual = v - jnp.sum(w1 * v, axis=-1, keepdims=True) * w1
    residual = residual - jnp.sum(w1 * residual, axis=-1, keepdims=True) * w1
    w2 = _normalise(residual)
    w3 = jnp.cross(w1, w2)
    return jnp.stack([w1, w2, w3], axis=-1)


def s2s2_from_rotation(rotation: Rotation) -> tuple[Vector3, Vector3]:
    """Right inverse of `gram_schmidt`: the first two columns of ``R``.

    Args:
      rotation: ``(..., 3, 3)`` rotation matrix.

    Returns:
      ``(u, v)``, each ``(..., 3)`` and unit; ``gram_schmidt(u, v) == rotation``.
    """
    return rotation[..., :, 0], rotation[..., :, 1]


def quaternion_to_rotation(q: Quaternion) -> Rotation:
    """Rotation matrix of a quaternion ``(w, x, y, z)``; ``q`` is normalised first.

    Args:
      q: ``(..., 4)`` quaternion, scalar first, non-zero.

    Returns:
      ``(..., 3, 3)`` body-to-world rotation matrix.
    """
    q = q * jax.lax.rsqrt(jnp.sum(q * q, axis=-1, keepdims=True))
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def rotation_to_quaternion(rotation: Rotation) -> Quaternion:
    """Quaternion ``(w, x, y, z)``, ``w >= 0``, of a rotation matrix (Shepperd/Markley).

    For a unit quaternion, ``4 * (w^2, x^2, y^2, z^2)`` equals
    ``(1 + tr, 1 + 2 R00 - tr, 1 + 2 R11 - tr, 1 + 2 R22 - tr)``, and each of the
    four candidate vectors below is ``4 q_i * q``. Markley (2008) takes the candidate
    with the largest ``|q_i|`` (at least 1/2) and normalises it, so no branch ever
    divides by a small number and the result is exact near angle pi as well as near
    the identity. Only the chosen candidate is normalised, so gradients stay finite.

    Args:
      rotation: ``(..., 3, 3)`` rotation matrix.

    Returns:
      ``(..., 4)`` unit quaternion with non-negative scalar part.
    """
    r = rotation
    trace = r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2]
    candidates = jnp.stack(
        [
            jnp.stack(
                [1 + trace, r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1
            ),
            jnp.stack(
                [
                    r[..., 2, 1] - r[..., 1, 2],
                    1 + 2 * r[..., 0, 0] - trace,
                    r[..., 0, 1] + r[..., 1, 0],
                    r[..., 0, 2] + r[..., 2, 0],
                ],
                -1,
            ),
            jnp.stack(
                [
                    r[..., 0, 2] - r[..., 2, 0],
                    r[..., 0, 1] + r[..., 1, 0],
                    1 + 2 * r[..., 1, 1] - trace,
                    r[..., 1, 2] + r[..., 2, 1],
                ],
                -1,
            ),
            jnp.stack(
                [
                    r[..., 1, 0] - r[..., 0, 1],
                    r[..., 0, 2] + r[..., 2, 0],
                    r[..., 1, 2] + r[..., 2, 1],
                    1 + 2 * r[..., 2, 2] - trace,
                ],
                -1,
            ),
        ],
        axis=-2,
    )
    diagonal = jnp.stack(
        [1 + trace, 1 + 2 * r[..., 0, 0] - trace, 1 + 2 * r[..., 1, 1] - trace, 1 + 2 * r[..., 2, 2] - trace], -1
    )
    best = jnp.argmax(diagonal, axis=-1)
    chosen = jnp.take_along_axis(candidates, best[..., None, None], axis=-2)[..., 0, :]
    q = _normalise(chosen)
    return jnp.where(q[..., :1] < 0, -q, q)


def exp(omega: Vector3) -> Rotation:
    """Exponential map ``so(3) -> SO(3)``: rotation by ``|omega|`` about ``omega``.

    Args:
      omega: ``(..., 3)`` rotation vector.

    Returns:
      ``(..., 3, 3)`` rotation matrix ``expm(hat(omega))``.
    """
    return jaxlie.SO3.exp(omega).as_matrix()


def log(rotation: Rotation) -> Vector3:
    """Logarithm map ``SO(3) -> so(3)``, the rotation vector with angle in ``[0, pi]``.

    Exact with a finite derivative at and near the identity (Taylor branch); at angle
    exactly pi the axis sign is arbitrary, as it must be.

    Args:
      rotation: ``(..., 3, 3)`` rotation matrix.

    Returns:
      ``(..., 3)`` vector ``omega`` with ``exp(omega) == rotation``.
    """
    return jaxlie.SO3(wxyz=rotation_to_quaternion(rotation)).log()


def rotation_angle(rotation: Rotation) -> Scalar:
    """Geodesic angle of a rotation from the identity, in ``[0, pi]``.

    Args:
      rotation: ``(..., 3, 3)`` rotation matrix.

    Returns:
      ``(...)`` angle in radians.
    """
    q = rotation_to_quaternion(rotation)
    return 2.0 * jnp.arctan2(jnp.linalg.norm(q[..., 1:], axis=-1), q[..., 0])


def angular_velocity(rotation_0: Rotation, rotation_1: Rotation, dt: float | Scalar) -> Vector3:
    """Body-frame angular velocity between two orientations a time ``dt`` apart.

    Returns the constant ``Omega`` with ``R1 = R0 exp(dt hat(Omega))``, i.e.
    ``Omega = log(R0^T R1) / dt``. This replaces the paper's eigen-decomposition
    estimator, which loses the factor 1/2 and fails for rotations under ~0.03 rad
    (BUILD_NOTES.md, "The paper's errata"); it is exact and differentiable for two identical frames.

    Args:
      rotation_0: ``(..., 3, 3)`` orientation at time t.
      rotation_1: ``(..., 3, 3)`` orientation at time t + dt.
      dt: time between the two frames.

    Returns:
      ``(..., 3)`` angular velocity in the body frame, radians per unit time.
    """
    relative = jnp.swapaxes(rotation_0, -1, -2) @ rotation_1
    return log(relative) / dt


def geodesic_distance_squared_frobenius(rotation_a: Rotation, rotation_b: Rotation) -> Scalar:
    """``|I - R_a R_b^T|_F^2``, the latent rotation distance of the paper.

    Equals ``4 (1 - cos theta)`` for the angle ``theta`` between the two rotations.

    Args:
      rotation_a: ``(..., 3, 3)``.
      rotation_b: ``(..., 3, 3)``.

    Returns:
      ``(...)`` squared Frobenius distance.
    """
    difference = jnp.eye(3, dtype=rotation_a.dtype) - rotation_a @ jnp.swapaxes(rotation_b, -1, -2)
    return jnp.sum(difference**2, axis=(-2, -1))
