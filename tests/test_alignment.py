"""so3jax.alignment: Procrustes, the two-sided latent-frame fit, the inertia comparison."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation as ScipyRotation

from so3jax import alignment, dynamics, so3


def _trajectories(num, frames, seed):
    # Free rigid-body rotations of an asymmetric body: smooth, varied, like the datasets.
    rng = np.random.default_rng(seed)
    inverse_inertia = np.diag([2.4, 0.71, 0.6])
    out = []
    for q0 in ScipyRotation.random(num, random_state=seed).as_quat(scalar_first=True):
        pi0 = rng.normal(size=3)
        pi0 *= 50.0 / np.linalg.norm(pi0)
        states = dynamics.rollout(q0, pi0, inverse_inertia, 1e-3, frames - 1)
        out.append(np.asarray(so3.quaternion_to_rotation(states.q), np.float64))
    return np.stack(out)


def test_orthogonal_procrustes_recovers_a_known_rotation():
    rng = np.random.default_rng(0)
    rotation = ScipyRotation.random(random_state=1).as_matrix()
    source = rng.normal(size=(40, 3))
    target = source @ rotation.T + 1e-3 * rng.normal(size=(40, 3))
    found = alignment.orthogonal_procrustes(source, target)
    assert ScipyRotation.from_matrix(found.T @ rotation).magnitude() < 2e-3
    assert np.isclose(np.linalg.det(found), 1.0)


def test_orthogonal_procrustes_returns_a_rotation_for_reflected_data():
    rng = np.random.default_rng(2)
    source = rng.normal(size=(30, 3))
    found = alignment.orthogonal_procrustes(source, source * np.array([1.0, 1.0, -1.0]))
    np.testing.assert_allclose(found.T @ found, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(found), 1.0)


def test_procrustes_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="source and target"):
        alignment.orthogonal_procrustes(np.zeros((4, 3)), np.zeros((5, 3)))


@pytest.mark.parametrize("noise", [0.0, 0.02])
def test_align_latent_frame_recovers_world_and_body_rotations(noise):
    true = _trajectories(6, 20, seed=3)
    world, body = ScipyRotation.random(2, random_state=4).as_matrix()
    encoded = world @ true @ body.T
    if noise:
        perturb = ScipyRotation.from_rotvec(noise * np.random.default_rng(5).normal(size=(6 * 20, 3))).as_matrix()
        encoded = encoded @ perturb.reshape(6, 20, 3, 3)
    fit = alignment.align_latent_frame(encoded, true)
    assert ScipyRotation.from_matrix(fit.world.T @ world).magnitude() < 0.01 + noise
    assert ScipyRotation.from_matrix(fit.body.T @ body).magnitude() < 0.01 + noise
    assert fit.residual_rad < 1e-6 + 2 * noise


def test_normalised_comparison_is_free_of_scale_and_frame():
    true = np.diag([0.36, 1.22, 1.44])
    rotation = ScipyRotation.random(random_state=6).as_matrix()
    learned = 7.5 * rotation @ true @ rotation.T
    report = alignment.compare_inertia(learned, true, rotation)
    assert report["max_relative_error"] < 1e-12
    np.testing.assert_allclose(report["axis_angles_deg"], 0.0, atol=1e-5)
    np.testing.assert_allclose(sum(report["learned_normalised_moments"]), 1.0)
    # A wrong body alignment shows in the axes but not in the moments.
    wrong = alignment.compare_inertia(learned, true, np.eye(3))
    assert wrong["max_relative_error"] < 1e-12 and max(wrong["axis_angles_deg"]) > 5.0


def test_compare_inertia_reports_the_error_of_an_isotropic_guess():
    report = alignment.compare_inertia(np.eye(3), np.diag([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(report["true_normalised_moments"], [1 / 6, 2 / 6, 3 / 6])
    np.testing.assert_allclose(report["relative_error"], [1.0, 0.0, 1 / 3], atol=1e-12)
    assert "axis_angles_deg" not in report


def test_face_on_angle_is_the_angle_to_the_nearest_face_normal():
    # About the viewing axis (world z) the camera keeps seeing the +z face: 0 degrees.
    about_view = ScipyRotation.from_rotvec(np.outer(np.linspace(-3, 3, 7), [0.0, 0.0, 1.0])).as_matrix()
    np.testing.assert_allclose(alignment.face_on_angles_deg(about_view, [0, 0, 2.0]), 0.0, atol=1e-9)
    # Tilted by theta about x, the nearest normal is theta away up to 45 degrees, then 90 - theta.
    tilts = np.radians([5.0, 30.0, 44.0, 60.0])
    tilted = ScipyRotation.from_rotvec(np.outer(tilts, [1.0, 0.0, 0.0])).as_matrix()
    np.testing.assert_allclose(alignment.face_on_angles_deg(tilted, [0, 0, -1.0]), [5.0, 30.0, 44.0, 30.0], atol=1e-9)
    # A body diagonal along the view: every face normal is arccos(1/sqrt(3)) away.
    diagonal = ScipyRotation.align_vectors([[0, 0, 1.0]], [[1, 1, 1.0]])[0].as_matrix()
    np.testing.assert_allclose(
        alignment.face_on_angles_deg(diagonal, [0, 0, 1.0]), np.degrees(np.arccos(1 / np.sqrt(3))), atol=1e-6
    )


def test_residual_by_view_bins_frames_by_face_on_angle():
    # Frames 5, 15 and 40 degrees from face-on, two of each, with known residuals.
    tilts = np.radians([5.0, 5.0, 15.0, 15.0, 40.0, 40.0])
    rotations = ScipyRotation.from_rotvec(np.outer(tilts, [0.0, 1.0, 0.0])).as_matrix().reshape(2, 3, 3, 3)
    angles = np.array([3.0, 0.1, 0.3, 0.1, 0.05, 0.05]).reshape(2, 3)
    rows = alignment.residual_by_view(angles, rotations, [0.0, 0.0, 1.0])
    assert [row["face_on_deg"] for row in rows] == [[0.0, 10.0], [10.0, 20.0], [20.0, 30.0], [30.0, 55.0]]
    np.testing.assert_allclose([row["fraction_of_frames"] for row in rows], [1 / 3, 1 / 3, 0.0, 1 / 3])
    first, second, empty, last = rows
    assert first["mean_rad"] == pytest.approx(1.55) and first["fraction_within_0.2_rad"] == 0.5
    assert second["median_rad"] == pytest.approx(0.2) and second["share_of_misses"] == 0.5
    assert empty["mean_rad"] is None and empty["share_of_misses"] == 0.0
    assert last["fraction_within_0.2_rad"] == 1.0 and last["share_of_misses"] == 0.0
    with pytest.raises(ValueError, match="angles_rad has 5 frames"):
        alignment.residual_by_view(angles.reshape(-1)[:5], rotations, [0.0, 0.0, 1.0])


def test_speed_clear_of_face_on_leaves_out_the_pairs_that_touch_a_face_on_frame():
    # A body turning about world x through face-on (tilt 0) at 0.1 rad a frame.
    tilts = np.linspace(-0.45, 0.45, 10)
    true = ScipyRotation.from_rotvec(np.outer(tilts, [1.0, 0.0, 0.0])).as_matrix()[None]
    # The encoder gets every frame right except one face-on one (|tilt| = 0.05 rad, 2.9 deg),
    # which it turns by the face's half-turn symmetry about the viewing axis.
    encoded = true.copy()
    encoded[0, 4] = ScipyRotation.from_rotvec([0.0, 0.0, np.pi]).as_matrix() @ true[0, 4]
    result = alignment.speed_clear_of_face_on(encoded, true, [0.0, 0.0, 1.0], clear_deg=10.0)
    clear = np.degrees(np.abs(tilts)) > 10.0
    assert result["fraction_of_pairs"] == pytest.approx(np.mean(clear[:-1] & clear[1:]))
    assert result["speed_ratio"] == pytest.approx(1.0, abs=1e-9)
    all_pairs = np.linalg.norm(alignment.body_increments(encoded), axis=-1).mean() / 0.1
    assert all_pairs > 1.5  # the jump counts on all pairs
    assert result["median_speed_ratio"] == pytest.approx(1.0, abs=1e-9)


def _turning(rate: float, frames: int = 60, trajectories: int = 4) -> np.ndarray:
    """Rotations turning at ``rate`` rad a frame about a fixed tilted axis, one start each."""
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    starts = ScipyRotation.random(trajectories, random_state=3).as_matrix()
    turns = ScipyRotation.from_rotvec(rate * np.arange(frames)[:, None] * axis).as_matrix()
    return starts[:, None] @ turns[None]


def test_turn_rate_of_a_scaled_latent_is_its_scale_on_every_span():
    true, faster = _turning(0.1), _turning(0.15)
    result = alignment.turn_rate(faster, true)
    assert result["spans"] == [1, 5, 10]
    np.testing.assert_allclose(result["true_rad"], [0.1, 0.5, 1.0], rtol=1e-9)
    np.testing.assert_allclose(result["ratio"], 1.5, rtol=1e-9)
    assert result["rate_ratio"] == pytest.approx(1.5, rel=1e-9)
    assert result["true_max_rad"] == pytest.approx(1.0, rel=1e-9)


def test_turn_rate_leaves_out_an_unbiased_jitter_that_the_per_frame_speed_counts():
    # The truth at 0.1 rad a frame, encoded with an independent error of 0.05 rad an axis.
    true = _turning(0.1, frames=400, trajectories=25)
    noise = np.random.default_rng(0).normal(scale=0.05, size=true.shape[:2] + (3,))
    encoded = true @ ScipyRotation.from_rotvec(noise.reshape(-1, 3)).as_matrix().reshape(true.shape)
    result = alignment.turn_rate(encoded, true)
    # Over one frame the error (variance 2 x 0.05^2 an axis on a pair) lengthens the mean
    # turn by about 2 x 0.05^2 / 0.1 = 0.05 rad, half as much again; the slope between 5 and
    # 10 frames is short of the rate by about 2 x 0.05^2 / (0.5 x 1.0) = 1 %.
    assert result["ratio"][0] > 1.3
    assert result["rate_ratio"] == pytest.approx(1.0, abs=0.02)
    np.testing.assert_allclose(result["true_rad"], [0.1, 0.5, 1.0], rtol=1e-9)


def test_turn_rate_keeps_the_spans_the_trajectories_hold_and_refuses_bad_input():
    short = _turning(0.1, frames=6)
    result = alignment.turn_rate(short, short)
    assert result["spans"] == [1, 5] and result["rate_ratio"] == pytest.approx(1.0)
    assert alignment.turn_rate(short[:, :3], short[:, :3])["rate_ratio"] is None
    with pytest.raises(ValueError, match="must both be"):
        alignment.turn_rate(short, short[:, :4])
    with pytest.raises(ValueError, match="spans must be increasing"):
        alignment.turn_rate(short, short, spans=(5, 1))


def test_view_axis_points_from_the_target_to_the_camera():
    metadata = {"camera": {"position": [0.0, 0.0, 3.6], "looks_at": [0.0, 0.0, 0.0]}}
    np.testing.assert_allclose(alignment.view_axis(metadata), [0.0, 0.0, 1.0])
    metadata = {"camera": {"position": [1.0, 2.0, 2.0], "looks_at": [1.0, 0.0, 2.0]}}
    np.testing.assert_allclose(alignment.view_axis(metadata), [0.0, 1.0, 0.0])
    assert alignment.view_axis({}) is None and alignment.view_axis({"camera": {"position": [0, 0, 1]}}) is None
