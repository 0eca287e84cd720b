"""so3jax.trajectory_fit: a known J and known trajectories recovered from MuJoCo's physics."""

import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation as ScipyRotation

from datagen import scene, simulate
from so3jax import alignment, so3, trajectory_fit


def _mujoco_rotations(preset_name, count, frames, seed=0):
    preset = scene.get_preset(preset_name)
    q0, pi0 = simulate.initial_conditions(seed, count, 50.0)
    rotations, _ = simulate.make_simulator("mujoco", preset).simulate(q0, pi0, dt=1e-3, num_frames=frames)
    return rotations, preset.inertia


def _fit_spec(**fields):
    return trajectory_fit.FitSpec(**{"windows": (8, 30, 60), "steps_per_window": 250, "learning_rate": 1e-2, **fields})


def test_a_known_inertia_is_recovered_from_exact_rotations():
    # MuJoCo integrates the nu_prism's mass distribution (a non-diagonal J); the fit sees
    # its rotations only, starts from an isotropic J and must find J's moments and axes.
    rotations, true_inertia = _mujoco_rotations("nu_prism", 6, 60)
    fit = trajectory_fit.fit_trajectories(rotations, _fit_spec(inertia_starts=2))
    report = alignment.compare_inertia(fit.inertia, true_inertia, np.eye(3))
    # The fit settles about 1 % from MuJoCo's moments, more steps barely moving it (1.06 % at these
    # 750 on an AMD EPYC, 0.97 % at 1050, under 1 % on an earlier CPU, whose rounding took
    # Adam another way); a wrong minimum is 20 % off or more (so3jax/trajectory_fit.py).
    assert report["max_relative_error"] < 0.02, report
    # The kept start is the one with the lowest full-length loss, recomputed here.
    assert fit.start_losses.shape == (2,)
    kept = trajectory_fit.fit_loss(fit.params, jnp.asarray(rotations, jnp.float32), 60, 0.2)
    np.testing.assert_allclose(float(kept), fit.start_losses.min(), rtol=1e-4)
    assert max(report["axis_angles_deg"]) < 2.0, report
    # 750 Adam steps leave the rollouts within a few hundredths of a radian of the truth.
    assert np.median(fit.residual_rad) < 0.03
    np.testing.assert_allclose(np.trace(fit.inertia), 1.0, atol=1e-5)


def test_noisy_poses_with_outliers_are_smoothed_toward_the_truth():
    rotations, true_inertia = _mujoco_rotations("uniform_prism", 6, 60, seed=1)
    rng = np.random.default_rng(0)
    noise = ScipyRotation.from_rotvec(0.08 * rng.normal(size=(rotations.size // 9, 3))).as_matrix()
    noisy = rotations @ noise.reshape(rotations.shape)
    outliers = rng.uniform(size=rotations.shape[:2]) < 0.05
    noisy[outliers] = ScipyRotation.random(int(outliers.sum()), random_state=2).as_matrix()
    noisy[:, 0] = rotations[:, 0] @ noise.reshape(rotations.shape)[:, 0]
    fit = trajectory_fit.fit_trajectories(noisy, _fit_spec(inertia_starts=1))
    before = ScipyRotation.from_matrix(np.swapaxes(rotations, -1, -2) @ noisy).magnitude()
    after = ScipyRotation.from_matrix(
        np.swapaxes(rotations.reshape(-1, 3, 3), -1, -2) @ fit.rotations.reshape(-1, 3, 3)
    ).magnitude()
    assert np.median(after) < 0.3 * np.median(before)
    assert alignment.compare_inertia(fit.inertia, true_inertia)["max_relative_error"] < 0.1


def test_rollout_rotations_start_at_the_corrected_pose_and_turn_at_the_given_rate():
    first = jnp.asarray(ScipyRotation.random(random_state=3).as_matrix(), jnp.float32)
    delta, omega = jnp.asarray([0.1, -0.2, 0.05]), jnp.asarray([0.03, 0.0, -0.04])
    rotations = trajectory_fit.rollout_rotations(first, delta, omega, jnp.eye(3) / 3, 5)
    np.testing.assert_allclose(rotations[0], first @ so3.exp(delta), atol=1e-5)
    # Isotropic J: the body rate is constant, R_t = R_0 exp(t hat(omega)).
    np.testing.assert_allclose(rotations[4], rotations[0] @ so3.exp(4 * omega), atol=1e-5)


def test_random_inertia_starts_are_physical_unit_trace_tensors():
    starts = trajectory_fit.random_inertia_starts(16, seed=3)
    assert starts.shape == (16, 3, 3)
    np.testing.assert_allclose(starts, np.swapaxes(starts, -1, -2), atol=1e-12)
    np.testing.assert_allclose(np.trace(starts, axis1=-2, axis2=-1), 1.0, atol=1e-12)
    moments = np.linalg.eigvalsh(starts)
    assert moments.min() > 0.04
    assert np.all(moments[:, 2] <= moments[:, 0] + moments[:, 1] + 1e-12)
    # Different tensors, and the same ones again for the same seed.
    assert np.min(np.abs(starts[1:] - starts[:-1]).max(axis=(-2, -1))) > 1e-3
    np.testing.assert_array_equal(starts, trajectory_fit.random_inertia_starts(16, seed=3))


def test_a_held_inertia_is_one_start_and_stays_put():
    rotations, true_inertia = _mujoco_rotations("uniform_prism", 2, 20, seed=4)
    held = np.eye(3) / 3
    params = trajectory_fit.initial_params(rotations, held)
    fit = trajectory_fit.fit_trajectories(
        rotations, _fit_spec(fit_inertia=False, inertia_starts=4, windows=(20,)), params=params
    )
    assert fit.start_losses.shape == (1,)
    np.testing.assert_allclose(fit.inertia, held, atol=1e-6)
