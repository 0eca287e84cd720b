"""so3jax.so3_grid: the super-Fibonacci grid, its matrices and its neighbour graph."""

import numpy as np
from scipy.spatial.transform import Rotation as ScipyRotation

from so3jax import so3_grid


def test_grid_points_are_unit_quaternions_and_their_matrices_match_scipy():
    q = so3_grid.super_fibonacci_quaternions(300)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    expected = ScipyRotation.from_quat(q, scalar_first=True).as_matrix()
    np.testing.assert_allclose(so3_grid.quaternion_matrices(q), expected, atol=1e-12)


def test_grid_covers_so3_near_uniformly():
    # Alexa's spiral at 4,608 points: random rotations are ~0.13 rad from their nearest
    # point; a grid with a hole or a clump would leave some much further out.
    grid = so3_grid.rotation_grid(4608, 2)
    queries = ScipyRotation.random(2000, random_state=0).as_quat(scalar_first=True)
    angles = so3_grid.nearest_grid_angles(grid, queries)
    assert 0.10 < angles.mean() < 0.15
    assert angles.max() < 0.30
    # Near-uniform: every grid point's nearest neighbour is at a similar distance.
    nearest = grid.neighbour_angles[:, 1]
    assert nearest.min() > 0.3 * np.median(nearest)


def test_neighbours_are_the_nearest_points_by_brute_force():
    grid = so3_grid.rotation_grid(500, 8, block=128)
    relative = np.einsum("aji,bjk->abik", grid.rotations, grid.rotations)
    angles = ScipyRotation.from_matrix(relative.reshape(-1, 3, 3)).magnitude().reshape(500, 500)
    np.testing.assert_array_equal(grid.neighbours[:, 0], np.arange(500))
    expected = np.sort(angles, axis=1)[:, :8]
    np.testing.assert_allclose(grid.neighbour_angles, expected, atol=1e-6)
    np.testing.assert_allclose(np.take_along_axis(angles, grid.neighbours, axis=1), grid.neighbour_angles, atol=1e-6)
