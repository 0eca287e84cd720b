"""Near-uniform grids on SO(3) and their nearest-neighbour graphs (host-side numpy).

The grid is the super-Fibonacci spiral of Alexa (CVPR 2022): sample ``i`` of ``n`` is
the unit quaternion::

    s = i + 1/2,  r = sqrt(s / n),  R = sqrt(1 - s / n),
    alpha = 2 pi s / phi,  beta = 2 pi s / psi,
    q_i = (r sin alpha, r cos alpha, R sin beta, R cos beta)

with ``phi = sqrt(2)`` and ``psi`` the real root of ``psi^4 = psi + 4``. The points are
near-uniform on S^3, hence on SO(3) (a uniform density on S^3 is the Haar measure of
SO(3) under ``q -> R(q)``). With 4,608 points a random rotation is 0.13 rad from its
nearest grid point on average.
"""

from typing import NamedTuple

import numpy as np

PHI = np.sqrt(2.0)
PSI = 1.533751168755204288118041  # psi^4 = psi + 4


def super_fibonacci_quaternions(count: int) -> np.ndarray:
    """The ``count`` unit quaternions ``(w, x, y, z)`` of the spiral (module docstring).

    Args:
      count: number of points.

    Returns:
      ``(count, 4)`` float64 unit quaternions, scalar first (`so3jax.so3`'s convention).
    """
    if count < 1:
        raise ValueError(f"an SO(3) grid needs at least one point, got {count}")
    s = np.arange(count, dtype=np.float64) + 0.5
    r, big_r = np.sqrt(s / count), np.sqrt(1.0 - s / count)
    alpha, beta = 2.0 * np.pi * s / PHI, 2.0 * np.pi * s / PSI
    # Alexa's (x, y, z, w) order; any fixed permutation of the coordinates is as uniform.
    q = np.stack([r * np.sin(alpha), r * np.cos(alpha), big_r * np.sin(beta), big_r * np.cos(beta)], axis=-1)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quaternion_matrices(q: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` rotation matrices of ``(..., 4)`` unit quaternions ``(w, x, y, z)``."""
    w, x, y, z = np.moveaxis(np.asarray(q, np.float64), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


def quaternion_angles(q_a: np.ndarray, q_b: np.ndarray) -> np.ndarray:
    """Geodesic angles ``2 arccos |<q_a, q_b>|`` between rotations given as unit quaternions."""
    dots = np.clip(np.abs(np.sum(q_a * q_b, axis=-1)), 0.0, 1.0)
    return 2.0 * np.arccos(dots)


class RotationGrid(NamedTuple):
    """A rotation grid and its neighbour graph.

    Attributes:
      quaternions: ``(G, 4)`` unit quaternions.
      rotations: ``(G, 3, 3)`` the same rotations as matrices.
      neighbours: ``(G, k)`` indices of each point's ``k`` nearest grid points, itself
        first (angle 0), then by increasing angle.
      neighbour_angles: ``(G, k)`` the geodesic angles to them, radians.
    """

    quaternions: np.ndarray
    rotations: np.ndarray
    neighbours: np.ndarray
    neighbour_angles: np.ndarray


def rotation_grid(count: int, num_neighbours: int, *, block: int = 1024) -> RotationGrid:
    """The super-Fibonacci grid of ``count`` rotations with its ``num_neighbours``-nearest graph.

    Args:
      count: grid points.
      num_neighbours: neighbours a point, itself included.
      block: rows of the pairwise-angle matrix computed at once.

    Returns:
      The `RotationGrid`.
    """
    if not 1 <= num_neighbours <= count:
        raise ValueError(f"num_neighbours must be in [1, {count}], got {num_neighbours}")
    quaternions = super_fibonacci_quaternions(count)
    neighbours = np.empty((count, num_neighbours), np.int64)
    angles = np.empty((count, num_neighbours), np.float64)
    for begin in range(0, count, block):
        # Larger |<q_i, q_j>| is nearer; the row's own point has |dot| = 1 and sorts first.
        dots = np.abs(quaternions[begin : begin + block] @ quaternions.T)
        rows = np.arange(dots.shape[0])
        dots[rows, begin + rows] = 2.0  # itself first even against an exact duplicate
        nearest = np.argpartition(-dots, num_neighbours - 1, axis=1)[:, :num_neighbours]
        order = np.argsort(-np.take_along_axis(dots, nearest, axis=1), axis=1)
        nearest = np.take_along_axis(nearest, order, axis=1)
        neighbours[begin : begin + block] = nearest
        angles[begin : begin + block] = quaternion_angles(
            quaternions[begin : begin + block, None, :], quaternions[nearest]
        )
    return RotationGrid(quaternions, quaternion_matrices(quaternions), neighbours, angles)


def nearest_grid_angles(grid: RotationGrid, rotations_as_quaternions: np.ndarray, *, block: int = 1024) -> np.ndarray:
    """Angle from each query rotation to its nearest grid point (the grid's quantisation).

    Args:
      grid: the grid.
      rotations_as_quaternions: ``(n, 4)`` unit quaternions.
      block: queries at once.

    Returns:
      ``(n,)`` radians.
    """
    out = []
    for begin in range(0, len(rotations_as_quaternions), block):
        dots = np.abs(rotations_as_quaternions[begin : begin + block] @ grid.quaternions.T)
        out.append(2.0 * np.arccos(np.clip(dots.max(axis=1), 0.0, 1.0)))
    return np.concatenate(out)
