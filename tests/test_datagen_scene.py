"""Bodies, inertia tensors and presets of datagen.scene, checked against independent sums and MuJoCo."""

import math

import numpy as np
import pytest

from datagen import scene, simulate
from so3jax import inertia as inertia_lib

MASS_DISTRIBUTION_PRESETS = ["uniform_cube", "uniform_prism", "nu_cube", "nu_prism"]


def _grid_integral_inertia(body: scene.RigidBody, points_per_axis: int = 60) -> np.ndarray:
    # Midpoint-rule sum of m (|r|^2 I - r r^T) over the box, plus the inclusion spheres
    # as point masses with their own 2/5 m r^2: independent of the closed form.
    axes = [(np.arange(points_per_axis) + 0.5) / points_per_axis * 2 * h - h for h in body.half_extents]
    points = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    cell_mass = body.matrix_mass / len(points)
    total = cell_mass * (np.sum(points**2) * np.eye(3) - points.T @ points)
    for pair in body.inclusions:
        for sign in (1.0, -1.0):
            p = sign * np.asarray(pair.position)
            total += pair.excess_mass * ((p @ p + 0.4 * pair.radius**2) * np.eye(3) - np.outer(p, p))
    return total


@pytest.mark.parametrize(
    ("name", "paper_inverse"),
    [("uniform_cube", 3.0 * np.eye(3)), ("uniform_prism", np.diag([2.4, 0.71, 0.6]))],
)
def test_uniform_bodies_have_the_papers_inverse_inertia(name, paper_inverse):
    preset = scene.get_preset(name)
    from_mass = np.linalg.inv(scene.inertia_from_mass_distribution(preset.body))
    np.testing.assert_allclose(from_mass, paper_inverse, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(preset.inverse_inertia, paper_inverse)


def test_prism_proportions_and_equal_circumradius():
    prism = scene.get_preset("uniform_prism").body
    cube = scene.get_preset("uniform_cube").body
    a, b, c = prism.half_extents
    np.testing.assert_allclose([a / c, b / c], [4.0960, 2.0638], rtol=1e-4)
    assert cube.half_extents == (0.5, 0.5, 0.5)
    assert math.isclose(prism.circumradius, cube.circumradius, rel_tol=1e-12)


@pytest.mark.parametrize("name", MASS_DISTRIBUTION_PRESETS)
def test_closed_form_inertia_matches_a_grid_integral(name):
    body = scene.get_preset(name).body
    closed_form = scene.inertia_from_mass_distribution(body)
    # Midpoint rule: relative error O(1/n^2) ~ 1e-4 at 60 points an axis.
    np.testing.assert_allclose(_grid_integral_inertia(body), closed_form, rtol=0, atol=1e-3 * np.trace(closed_form))


@pytest.mark.parametrize("name", MASS_DISTRIBUTION_PRESETS)
def test_mujoco_computes_the_same_inertia_mass_and_centre(name):
    preset = scene.get_preset(name)
    model = simulate.MujocoSimulator(scene.scene_xml(preset.body)).model(1e-3)
    np.testing.assert_allclose(simulate.mujoco_body_inertia(model), preset.inertia, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(model.body_ipos[1], 0.0, atol=1e-12)
    assert math.isclose(model.body_mass[1], preset.body.total_mass, rel_tol=1e-12)


@pytest.mark.parametrize(("name", "twin"), [("nu_cube", "uniform_cube"), ("nu_prism", "uniform_prism")])
def test_non_uniform_bodies_are_physical_non_diagonal_and_look_the_same(name, twin):
    body, uniform = scene.get_preset(name).body, scene.get_preset(twin).body
    inertia = scene.inertia_from_mass_distribution(body)
    inertia_lib.validate_inertia(inertia, strict=True)
    assert body.half_extents == uniform.half_extents and body.shape == uniform.shape
    assert math.isclose(np.trace(inertia), np.trace(scene.inertia_from_mass_distribution(uniform)), rel_tol=1e-12)
    # Principal axes at least 15 degrees away from the nearest body axis: not diagonal.
    _, principal_axes = np.linalg.eigh(inertia)
    angles = np.degrees(np.arccos(np.clip(np.max(np.abs(principal_axes), axis=0), -1, 1)))
    assert np.all(angles > 15), angles
    moments = np.linalg.eigvalsh(inertia)
    assert np.min(np.diff(moments)) > 0.05 * moments[-1], "principal moments must be distinct (no symmetric top)"
    for pair in body.inclusions:
        assert np.all(np.abs(pair.position) + pair.radius < np.asarray(body.half_extents)), "inclusion pokes out"


def test_paper_presets_are_verbatim_and_mujoco_refuses_them():
    cube, prism = scene.get_preset("paper_nu_cube"), scene.get_preset("paper_nu_prism")
    assert cube.inverse_inertia[0, 1] == -2.61906366 and cube.inverse_inertia[2, 2] == -0.12933648
    assert prism.inverse_inertia[0, 2] == 0.39443742 and prism.inverse_inertia[1, 1] == 0.67762326
    np.testing.assert_allclose(np.linalg.eigvalsh(prism.inertia), [0.405, 1.260, 2.273], atol=2e-3)
    with pytest.raises(ValueError, match="A \\+ B >= C"):
        simulate.MujocoSimulator(scene.scene_xml(prism.body, inertia=prism.inertia)).model(1e-3)
    with pytest.raises(ValueError, match="positive eigenvalues"):
        simulate.MujocoSimulator(scene.scene_xml(cube.body, inertia=cube.inertia)).model(1e-3)


def test_uniform_box_with_inertia_refuses_impossible_targets():
    with pytest.raises(ValueError, match="diagonal"):
        scene.uniform_box_with_inertia("prism", np.array([[1.0, 0.1, 0], [0.1, 1, 0], [0, 0, 1]]))
    with pytest.raises(ValueError, match="triangle"):
        scene.uniform_box_with_inertia("prism", np.diag([1.0, 1.0, 0.1]))  # J = (1, 1, 10)


def test_unknown_preset_lists_the_known_ones():
    with pytest.raises(ValueError, match="unknown preset 'sphere'.*uniform_cube"):
        scene.get_preset("sphere")


def test_face_colours_are_saturated_and_distinct():
    colours = np.array(list(scene.FACE_COLOURS.values()))
    assert len(colours) == 6 and set(scene.FACE_COLOURS) == set(scene.FACE_NORMALS)
    assert np.all(colours.max(axis=1) == 1.0) and np.all(colours.min(axis=1) == 0.0)
    distances = np.linalg.norm(colours[:, None] - colours[None], axis=-1)
    assert np.min(distances + 10 * np.eye(6)) >= 1.0


@pytest.mark.parametrize("name", ["uniform_cube", "uniform_prism"])
def test_every_orientation_fits_the_frame(name):
    body = scene.get_preset(name).body
    half_angle = math.asin(body.circumradius / scene.camera_distance(body))
    assert half_angle < math.radians(scene.CAMERA_FOVY_DEGREES / 2)
    assert half_angle > 0.8 * math.radians(scene.CAMERA_FOVY_DEGREES / 2), "the body should fill most of the frame"
