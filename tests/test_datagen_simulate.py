"""Samplers and simulators: uniformity, invariants, kinematic consistency, MuJoCo vs Lie-Poisson."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from datagen import scene, simulate
from so3jax import inertia as inertia_lib
from so3jax import so3

DT = 1e-3
NUM_FRAMES = 40
PHYSICAL_PRESETS = ["uniform_prism", "nu_cube", "nu_prism"]


def _rotation_angles(rotations: np.ndarray) -> np.ndarray:
    with jax.enable_x64(True):
        return np.asarray(so3.rotation_angle(jnp.asarray(rotations)))


def _haar_angle_cdf(angle):
    # The rotation angle of a Haar-random rotation has density (1 - cos t) / pi on [0, pi].
    return (angle - np.sin(angle)) / np.pi


def test_quaternion_sampler_is_haar_on_so3():
    quaternions = simulate.uniform_quaternions(np.random.default_rng(0), 20000)
    np.testing.assert_allclose(np.linalg.norm(quaternions, axis=-1), 1.0, atol=1e-12)
    assert np.all(quaternions[:, 0] >= 0)
    rotations = simulate.rotations_from_quaternions(quaternions)
    assert stats.kstest(_rotation_angles(rotations), _haar_angle_cdf).pvalue > 1e-3
    np.testing.assert_allclose(rotations.mean(axis=0), 0.0, atol=0.02)  # E[R] = 0 under Haar
    # The test has teeth: uniform angle with a uniform axis is a classic non-Haar sampler.
    rng = np.random.default_rng(1)
    axes = simulate.uniform_unit_vectors(rng, 20000)
    wrong = np.concatenate([np.cos(rng.uniform(0, np.pi, (20000, 1)) / 2), axes], axis=-1)
    wrong[:, 1:] *= np.sqrt(1 - wrong[:, :1] ** 2)
    wrong_angles = _rotation_angles(simulate.rotations_from_quaternions(wrong))
    assert stats.kstest(wrong_angles, _haar_angle_cdf).pvalue < 1e-6


def test_unit_vector_sampler_is_uniform_on_s2():
    vectors = simulate.uniform_unit_vectors(np.random.default_rng(2), 20000)
    np.testing.assert_allclose(np.linalg.norm(vectors, axis=-1), 1.0, atol=1e-12)
    # Archimedes: each coordinate of a uniform point on S2 is uniform on [-1, 1].
    for axis in range(3):
        assert stats.kstest(vectors[:, axis], stats.uniform(loc=-1, scale=2).cdf).pvalue > 1e-3
    azimuth = np.arctan2(vectors[:, 1], vectors[:, 0])
    assert stats.kstest(azimuth, stats.uniform(loc=-np.pi, scale=2 * np.pi).cdf).pvalue > 1e-3


def test_initial_conditions_are_seeded_per_trajectory():
    q_small, pi_small = simulate.initial_conditions(7, 3, 50.0)
    q_large, pi_large = simulate.initial_conditions(7, 10, 50.0)
    np.testing.assert_array_equal(q_small, q_large[:3])  # a small dataset is a prefix
    np.testing.assert_array_equal(pi_small, pi_large[:3])
    np.testing.assert_allclose(np.linalg.norm(pi_large, axis=-1), 50.0, rtol=1e-14)
    q_other, _ = simulate.initial_conditions(8, 3, 50.0)
    assert not np.allclose(q_other, q_small)
    assert len({tuple(q) for q in q_large}) == 10


@pytest.fixture(scope="module")
def initial():
    return simulate.initial_conditions(11, 6, 50.0)


@pytest.fixture(scope="module")
def simulated(initial):
    q0, pi0 = initial
    runs = {}
    for name in PHYSICAL_PRESETS:
        preset = scene.get_preset(name)
        for simulator_name in simulate.SIMULATORS:
            for substeps in (1, 4):
                simulator = simulate.make_simulator(simulator_name, preset)
                runs[name, simulator_name, substeps] = simulator.simulate(
                    q0, pi0, dt=DT, num_frames=NUM_FRAMES, substeps=substeps
                )
    return runs


@pytest.mark.parametrize("simulator_name", simulate.SIMULATORS)
@pytest.mark.parametrize("name", PHYSICAL_PRESETS)
def test_invariants_are_conserved(simulated, initial, name, simulator_name):
    trajectories = simulated[name, simulator_name, 1]
    inverse_inertia = scene.get_preset(name).inverse_inertia
    rotations, pi = trajectories
    assert rotations.shape == (6, NUM_FRAMES, 3, 3) and pi.shape == (6, NUM_FRAMES, 3)
    assert rotations.dtype == np.float64 and pi.dtype == np.float64
    np.testing.assert_allclose(rotations[:, 0], simulate.rotations_from_quaternions(initial[0]), atol=1e-15)
    np.testing.assert_array_equal(pi[:, 0], initial[1])
    np.testing.assert_allclose(
        np.swapaxes(rotations, -1, -2) @ rotations, np.broadcast_to(np.eye(3), rotations.shape), atol=1e-12
    )
    energy = 0.5 * np.einsum("nti,ij,ntj->nt", pi, inverse_inertia, pi)
    np.testing.assert_allclose(energy, energy[:, :1] * np.ones_like(energy), rtol=1e-7)
    np.testing.assert_allclose(np.linalg.norm(pi, axis=-1), 50.0, rtol=1e-7)
    world = np.einsum("ntij,ntj->nti", rotations, pi)
    np.testing.assert_allclose(world, np.broadcast_to(world[:, :1], world.shape), atol=50 * 1e-5)
    assert np.max(np.abs(pi - pi[:, :1])) > 1.0, "the momentum should move in the body frame"


@pytest.mark.parametrize("simulator_name", simulate.SIMULATORS)
def test_stored_rotations_and_momenta_are_consistent_to_second_order(simulated, simulator_name):
    # log(R_t^T R_{t+1}) / dt = Omega_t + dt/2 dOmega/dt + O(dt^2), Omega = J^-1 Pi and
    # dOmega/dt = J^-1 (Pi x Omega): the first-order residual is the dt/2 term, and
    # removing it leaves a residual two orders of magnitude smaller.
    inverse_inertia = scene.get_preset("nu_prism").inverse_inertia
    rotations, pi = simulated["nu_prism", simulator_name, 1]
    with jax.enable_x64(True):
        measured = np.asarray(so3.angular_velocity(jnp.asarray(rotations[:, :-1]), jnp.asarray(rotations[:, 1:]), DT))
    omega = pi @ inverse_inertia.T
    omega_rate = np.cross(pi, omega) @ inverse_inertia.T
    leading = np.linalg.norm(DT / 2 * omega_rate[:, :-1], axis=-1)
    first_order = np.linalg.norm(measured - omega[:, :-1], axis=-1)
    second_order = np.linalg.norm(measured - omega[:, :-1] - DT / 2 * omega_rate[:, :-1], axis=-1)
    assert leading.min() > 0.05, "the test needs a visibly changing Omega"
    np.testing.assert_allclose(first_order / leading, 1.0, atol=0.05)
    assert np.max(second_order / leading) < 0.03


@pytest.mark.parametrize("name", PHYSICAL_PRESETS)
def test_mujoco_and_lie_poisson_agree(simulated, name):
    # Omega = J^-1 Pi is linear and RK4 commutes with linear changes of variables, so the
    # momenta agree to rounding; the orientations, integrated differently, to RK4 error.
    for substeps, angle_tolerance, momentum_tolerance in [(1, 5e-5, 1e-11), (4, 1e-7, 1e-11)]:
        mujoco_run = simulated[name, "mujoco", substeps]
        lie_poisson_run = simulated[name, "lie_poisson", substeps]
        relative = np.swapaxes(mujoco_run.rotations, -1, -2) @ lie_poisson_run.rotations
        assert _rotation_angles(relative).max() < angle_tolerance
        momentum_error = np.linalg.norm(mujoco_run.angular_momentum - lie_poisson_run.angular_momentum, axis=-1)
        assert momentum_error.max() / 50.0 < momentum_tolerance


@pytest.mark.parametrize("simulator_name", simulate.SIMULATORS)
def test_energy_drift_falls_like_fourth_order(simulated, simulator_name):
    inverse_inertia = scene.get_preset("nu_prism").inverse_inertia
    drifts = []
    for substeps in (1, 4):
        pi = simulated["nu_prism", simulator_name, substeps].angular_momentum
        energy = 0.5 * np.einsum("nti,ij,ntj->nt", pi, inverse_inertia, pi)
        drifts.append(np.max(np.abs(energy / energy[:, :1] - 1)))
    assert drifts[0] / drifts[1] > 4**4 / 2, drifts  # RK4: 256x for 4x smaller steps


def test_mujoco_results_do_not_depend_on_thread_count(initial):
    preset = scene.get_preset("nu_cube")
    runs = [
        simulate.make_simulator("mujoco", preset, num_threads=threads).simulate(*initial, dt=DT, num_frames=10)
        for threads in (1, 2)
    ]
    np.testing.assert_array_equal(runs[0].rotations, runs[1].rotations)
    np.testing.assert_array_equal(runs[0].angular_momentum, runs[1].angular_momentum)


def test_mujoco_refuses_the_papers_tensors():
    with pytest.raises(ValueError, match="MuJoCo.*triangle inequality"):
        simulate.make_simulator("mujoco", scene.get_preset("paper_nu_prism"))
    with pytest.raises(ValueError, match="MuJoCo.*not positive definite"):
        simulate.make_simulator("mujoco", scene.get_preset("paper_nu_cube"))


def test_lie_poisson_warns_on_the_papers_prism_and_refuses_the_cube(initial):
    with pytest.warns(inertia_lib.NonPhysicalInertiaWarning, match="triangle inequality"):
        simulate.make_simulator("lie_poisson", scene.get_preset("paper_nu_prism"))
    with pytest.raises(ValueError, match="not positive definite.*allow_nonphysical_inertia"):
        simulate.make_simulator("lie_poisson", scene.get_preset("paper_nu_cube"))
    preset = scene.get_preset("paper_nu_cube")
    with pytest.warns(inertia_lib.NonPhysicalInertiaWarning, match="integrating anyway"):
        simulator = simulate.make_simulator("lie_poisson", preset, allow_nonphysical_inertia=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", inertia_lib.NonPhysicalInertiaWarning)
        _, pi = simulator.simulate(*initial, dt=DT, num_frames=NUM_FRAMES)
    # Still a Lie-Poisson flow: |Pi| and the (indefinite) quadratic form are conserved,
    # to RK4's accuracy at |Omega| up to 300 rad/s.
    np.testing.assert_allclose(np.linalg.norm(pi, axis=-1), 50.0, rtol=1e-4)
    energy = 0.5 * np.einsum("nti,ij,ntj->nt", pi, preset.inverse_inertia, pi)
    np.testing.assert_allclose(energy, energy[:, :1] * np.ones_like(energy), rtol=1e-4)


def test_unknown_simulator_is_refused():
    with pytest.raises(ValueError, match="unknown simulator 'bullet'"):
        simulate.make_simulator("bullet", scene.get_preset("uniform_cube"))
