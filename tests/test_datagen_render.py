"""Headless frames: the frame convention, determinism, face colours, image sizes, GL set-up."""

import os

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import datagen
from datagen import render, scene


def _rotation_z(angle: float) -> np.ndarray:
    return Rotation.from_rotvec([0.0, 0.0, angle]).as_matrix()


def _face_pixel_counts(frame: np.ndarray) -> dict[str, int]:
    # A lit face pixel is its colour times a brightness in [0.35, 1]: classify pixels by
    # their colour divided by the brightest channel; anti-aliased edges match nothing.
    pixels = frame.reshape(-1, 3).astype(np.float64)
    brightest = pixels.max(axis=1)
    lit = brightest > 60
    direction = pixels[lit] / brightest[lit, None]
    counts = {}
    for face, colour in scene.FACE_COLOURS.items():
        counts[face] = int(np.sum(np.all(np.abs(direction - np.asarray(colour)) < 0.2, axis=1)))
    return counts


@pytest.fixture(scope="module", params=["uniform_cube", "uniform_prism"])
def renderer(request):
    body = scene.get_preset(request.param).body
    with render.FrameRenderer(scene.scene_xml(body, image_size=28), 28) as frame_renderer:
        yield frame_renderer


@pytest.fixture(scope="module")
def random_rotations():
    return Rotation.random(12, random_state=3).as_matrix()


def test_frame_is_not_blank_and_background_is_black(renderer):
    frame = renderer.render(np.eye(3))
    assert frame.shape == (28, 28, 3) and frame.dtype == np.uint8
    assert np.all(frame[[0, 0, -1, -1], [0, -1, 0, -1]] == 0), "corners are background"
    assert np.mean(frame.max(axis=-1) > 60) > 0.15, "the body covers a good part of the frame"


def test_same_rotation_gives_the_same_frame(renderer, random_rotations):
    first = renderer.render(random_rotations[0]).copy()
    renderer.render(random_rotations[1])  # state from another frame must not leak
    np.testing.assert_array_equal(renderer.render(random_rotations[0]), first)
    with render.FrameRenderer(renderer.scene_xml, 28) as other:  # a second GL context
        np.testing.assert_array_equal(other.render(random_rotations[0]), first)


def test_different_rotations_give_different_frames(renderer, random_rotations):
    frames = renderer.render_many(random_rotations).astype(np.int16)
    differences = np.abs(frames[:, None] - frames[None]).mean(axis=(2, 3, 4))
    off_diagonal = differences[~np.eye(len(frames), dtype=bool)]
    assert off_diagonal.min() > 1.0, "two distinct orientations rendered (almost) the same frame"


@pytest.mark.parametrize("image_size", [28, 64])
def test_roll_about_the_viewing_axis_rotates_the_image(image_size, random_rotations):
    # World z points at the camera, so a +90 degree rotation about it turns the picture
    # counter-clockwise: np.rot90(k=1) with row 0 at the top.
    body = scene.get_preset("uniform_prism").body
    with render.FrameRenderer(scene.scene_xml(body, image_size=image_size), image_size) as frame_renderer:
        for rotation in random_rotations[:4]:
            before = frame_renderer.render(rotation).astype(np.int16)
            after = frame_renderer.render(_rotation_z(np.pi / 2) @ rotation).astype(np.int16)
            counter_clockwise = np.abs(after - np.rot90(before, k=1)).mean()
            clockwise = np.abs(after - np.rot90(before, k=-1)).mean()
            assert counter_clockwise < 1.0, counter_clockwise  # multisampling is not exactly roll-symmetric
            assert clockwise > 5 * max(counter_clockwise, 0.5)


@pytest.mark.parametrize("face", list(scene.FACE_NORMALS))
def test_the_face_with_r_n_equal_z_faces_the_camera(face):
    # Pins the convention: R is body to world, so the face with outward body normal n is
    # seen head-on exactly when R n = +z (the transpose would show another face).
    normal = np.asarray(scene.FACE_NORMALS[face], dtype=np.float64)
    aligned, _ = Rotation.align_vectors([[0.0, 0.0, 1.0]], [normal])
    matrix = _rotation_z(0.4) @ aligned.as_matrix()  # a roll keeps R n = z
    np.testing.assert_allclose(matrix @ normal, [0, 0, 1], atol=1e-12)
    body = scene.get_preset("uniform_prism").body
    with render.FrameRenderer(scene.scene_xml(body), 28) as frame_renderer:
        frame = frame_renderer.render(matrix)
    centre = frame[12:16, 12:16].reshape(-1, 3) / 255.0
    np.testing.assert_allclose(centre, np.broadcast_to(scene.FACE_COLOURS[face], centre.shape), atol=0.02)


def test_every_face_colour_appears_across_a_trajectory(renderer):
    # A full turn about an axis perpendicular to the view sweeps the view direction along
    # a great circle of the body, which sees every face whose normal is off the axis.
    start = Rotation.from_rotvec([0.3, -0.5, 0.7]).as_matrix()
    angles = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    rotations = np.stack([Rotation.from_rotvec([a, 0, 0]).as_matrix() @ start for a in angles])
    counts = _face_pixel_counts(renderer.render_many(rotations))
    assert all(count > 20 for count in counts.values()), counts


@pytest.mark.parametrize("image_size", [32, 64])
def test_larger_frames_show_the_same_picture(image_size, random_rotations):
    body = scene.get_preset("uniform_cube").body
    frames = {}
    for size in (image_size, 2 * image_size):
        with render.FrameRenderer(scene.scene_xml(body, image_size=size), size) as frame_renderer:
            frames[size] = frame_renderer.render(random_rotations[5]).astype(np.float64)
    assert frames[image_size].shape == (image_size, image_size, 3)
    large = frames[2 * image_size]
    downsampled = large.reshape(image_size, 2, image_size, 2, 3).mean(axis=(1, 3))
    assert np.abs(downsampled - frames[image_size]).mean() < 6.0


def test_a_closed_renderer_refuses_to_render():
    frame_renderer = render.FrameRenderer(scene.scene_xml(scene.get_preset("uniform_cube").body), 28)
    frame_renderer.close()
    with pytest.raises(RuntimeError, match="after close"):
        frame_renderer.render(np.eye(3))


def test_gl_backend_defaults_to_egl_and_falls_back_to_osmesa(monkeypatch):
    assert datagen.default_gl_backend(lambda name: "libEGL.so.1" if name == "EGL" else None) == "egl"
    assert datagen.default_gl_backend(lambda name: None) == "osmesa"
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    monkeypatch.delenv("LP_NUM_THREADS", raising=False)
    datagen.configure_headless_gl()
    assert os.environ["MUJOCO_GL"] == "osmesa", "a user's choice must win"
    assert os.environ["LP_NUM_THREADS"] == "0"


def test_worker_ranges_cover_every_trajectory_once():
    for count, workers in [(1, 1), (7, 2), (1000, 2), (33, 16)]:
        ranges = render.trajectory_ranges(count, workers)
        covered = np.concatenate([np.arange(start, stop) for start, stop in ranges])
        np.testing.assert_array_equal(covered, np.arange(count))


OSMESA_SCRIPT = """
import sys
import numpy as np
from scipy.spatial.transform import Rotation
import datagen
from datagen import render, scene
body = scene.get_preset("uniform_prism").body
with render.FrameRenderer(scene.scene_xml(body, image_size=28), 28) as frame_renderer:
    frames = np.stack([frame_renderer.render(r) for r in Rotation.random(6, random_state=3).as_matrix()])
np.save(sys.argv[1], frames)
"""


def test_osmesa_renders_the_same_pixels_as_egl(tmp_path):
    # Both backends are Mesa's llvmpipe; a fresh process is needed because MuJoCo reads
    # MUJOCO_GL once, on first import.
    import subprocess
    import sys

    frames = {}
    for backend in ("egl", "osmesa"):
        environment = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
        subprocess.run(
            [sys.executable, "-c", OSMESA_SCRIPT, str(tmp_path / backend)],
            env=environment,
            check=True,
            capture_output=True,
        )
        frames[backend] = np.load(tmp_path / f"{backend}.npy")
    assert frames["egl"].max() > 0
    np.testing.assert_array_equal(frames["osmesa"], frames["egl"])
