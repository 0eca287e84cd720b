"""so3jax.splats: the splat renderer against a plain numpy reference and the pinhole camera."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation as ScipyRotation

from datagen import scene
from so3jax import splats

CAMERA = splats.Camera(distance=3.6, fovy_degrees=30.0)


def _reference_render(body, rotation, camera, size):
    # Loops over pixels and depth-sorted splats, straight from the module docstring.
    means = np.asarray(body.means, np.float64)
    points = means @ rotation.T
    depth = camera.distance - points[:, 2]
    focal = 1.0 / np.tan(np.radians(camera.fovy_degrees) / 2)
    centres = focal * points[:, :2] / depth[:, None]
    sizes = focal * np.exp(np.asarray(body.log_sizes, np.float64)) / depth
    normals = np.asarray(body.normals, np.float64)
    normals = normals / np.linalg.norm(normals, axis=-1, keepdims=True)
    shade = 0.35 + 0.65 * np.maximum(0.0, (normals @ rotation.T)[:, 2])
    colours = 1 / (1 + np.exp(-np.asarray(body.colour_logits, np.float64))) * shade[:, None]
    opacity = 1 / (1 + np.exp(-np.asarray(body.opacity_logits, np.float64)))
    image = np.zeros((size, size, 3))
    for row in range(size):
        for col in range(size):
            x, y = (2 * col + 1) / size - 1, 1 - (2 * row + 1) / size
            through = 1.0
            for k in np.argsort(depth):
                alpha = min(
                    opacity[k] * np.exp(-((x - centres[k, 0]) ** 2 + (y - centres[k, 1]) ** 2) / (2 * sizes[k] ** 2)),
                    0.995,
                )
                image[row, col] += through * alpha * colours[k]
                through *= 1 - alpha
    return image


def test_render_matches_the_reference_compositing():
    body = splats.init_splat_body(7, key=jax.random.key(0), size=0.25)
    rotation = ScipyRotation.random(random_state=4).as_matrix()
    got = np.asarray(splats.render(body, jnp.asarray(rotation, jnp.float32), CAMERA, 9))
    np.testing.assert_allclose(got, _reference_render(body, rotation, CAMERA, 9), atol=2e-5)


def test_a_small_splat_lands_on_the_pixel_of_the_pinhole_projection():
    # A point at body (0.3, -0.2, 0.1), R = identity, seen by datagen's camera: image right
    # is +x, up is +y, so it is right of and below the centre.
    preset = scene.get_preset("uniform_prism")
    camera = splats.Camera(distance=scene.camera_distance(preset.body))
    point = np.array([0.3, -0.2, 0.1])
    body = splats.SplatBody(
        means=jnp.asarray([point], jnp.float32), log_sizes=jnp.log(jnp.asarray([0.01])),
        colour_logits=jnp.full((1, 3), 5.0), opacity_logits=jnp.asarray([5.0]), normals=jnp.asarray([[0.0, 0.0, 1.0]]),
    )  # fmt: skip
    image = np.asarray(splats.render(body, jnp.eye(3), camera, 28))
    row, col = np.unravel_index(np.argmax(image[..., 0]), image.shape[:2])
    scale = np.tan(np.radians(15.0)) * (camera.distance - point[2])
    expected_col = (point[0] / scale + 1) / 2 * 28 - 0.5
    expected_row = (1 - point[1] / scale) / 2 * 28 - 0.5
    assert abs(col - expected_col) <= 0.5 and abs(row - expected_row) <= 0.5
    assert col > 14 and row > 14


def test_render_is_invariant_to_the_order_of_the_splats_and_equivariant_in_the_pose():
    body = splats.init_splat_body(12, key=jax.random.key(1), size=0.2)
    rotation = jnp.asarray(ScipyRotation.random(random_state=5).as_matrix(), jnp.float32)
    permutation = np.random.default_rng(0).permutation(12)
    shuffled = jax.tree.map(lambda leaf: leaf[permutation], body)
    image = splats.render(body, rotation, CAMERA, 12)
    np.testing.assert_allclose(splats.render(shuffled, rotation, CAMERA, 12), image, atol=1e-6)
    # Rotating the splats into the world frame and rendering at the identity is the same picture.
    moved = body._replace(means=body.means @ rotation.T, normals=body.normals @ rotation.T)
    np.testing.assert_allclose(splats.render(moved, jnp.eye(3), CAMERA, 12), image, atol=1e-5)


def test_render_many_and_downsample():
    body = splats.init_splat_body(5, key=jax.random.key(2))
    rotations = jnp.asarray(ScipyRotation.random(5, random_state=6).as_matrix(), jnp.float32)
    many = splats.render_many(body, rotations, CAMERA, 8, chunk=2)
    one_by_one = jnp.stack([splats.render(body, r, CAMERA, 8) for r in rotations])
    np.testing.assert_allclose(many, one_by_one, atol=1e-6)
    small = np.asarray(splats.downsample(many, 2))
    np.testing.assert_allclose(small[:, 1, 2], np.asarray(many)[:, 2:4, 4:6].mean(axis=(1, 2)), atol=1e-6)
    with pytest.raises(ValueError, match="must divide"):
        splats.downsample(many, 3)


def test_camera_from_metadata_names_what_is_missing():
    assert splats.Camera.from_metadata({"camera": {"position": [0, 0, 2.5], "fovy_degrees": 30}}).distance == 2.5
    with pytest.raises(ValueError, match="no 'camera'"):
        splats.Camera.from_metadata({})
    with pytest.raises(ValueError, match=r"\+z axis"):
        splats.Camera.from_metadata({"camera": {"position": [1, 0, 2.5]}})
