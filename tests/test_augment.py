"""so3jax.augment: the camera-roll symmetry, against MuJoCo's own renders."""

import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation as ScipyRotation

from datagen import render, scene
from so3jax import augment


def test_rotation_about_z_is_counter_clockwise():
    rotation = np.asarray(augment.rotation_about_z(jnp.asarray(np.pi / 2)))
    np.testing.assert_allclose(rotation @ np.array([1.0, 0.0, 0.0]), [0.0, 1.0, 0.0], atol=1e-7)
    np.testing.assert_allclose(rotation, ScipyRotation.from_euler("z", np.pi / 2).as_matrix(), atol=1e-7)


def test_roll_by_a_quarter_turn_is_rot90_and_by_zero_the_identity():
    image = np.random.default_rng(0).uniform(size=(28, 28, 3)).astype(np.float32)
    np.testing.assert_allclose(np.asarray(augment.roll_image(jnp.asarray(image), jnp.asarray(0.0))), image, atol=1e-6)
    quarter = np.asarray(augment.roll_image(jnp.asarray(image), jnp.asarray(np.pi / 2)))
    np.testing.assert_allclose(quarter, np.rot90(image, k=1, axes=(0, 1)), atol=1e-5)


def test_a_rolled_render_is_the_render_of_the_rolled_pose():
    preset = scene.get_preset("uniform_prism")
    rotations = ScipyRotation.random(12, random_state=3).as_matrix()
    angles = np.linspace(-2.8, 2.8, 12)
    turned = np.asarray(augment.roll_rotations(jnp.asarray(rotations), jnp.asarray(angles)))
    backwards = np.asarray(augment.roll_rotations(jnp.asarray(rotations), jnp.asarray(-angles)))
    with render.FrameRenderer(scene.scene_xml(preset.body, image_size=28), 28) as renderer:
        frames, expected, wrong = (
            renderer.render_many(r[None])[0].astype(np.float32) / 255.0 for r in (rotations, turned, backwards)
        )
    rolled = np.asarray(augment.roll_images(jnp.asarray(frames), jnp.asarray(angles, jnp.float32)))
    right_mse = ((rolled - expected) ** 2).mean(axis=(1, 2, 3))
    wrong_mse = ((rolled - wrong) ** 2).mean(axis=(1, 2, 3))
    # Bilinear resampling of a 28x28 frame costs ~1e-3; the wrong direction ~1e-2.
    assert right_mse.max() < 3e-3
    assert np.all(wrong_mse > 2 * right_mse)
