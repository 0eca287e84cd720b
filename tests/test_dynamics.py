"""so3jax.dynamics: invariants, a float64 scipy reference, convergence order, gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation as ScipyRotation

from so3jax import dynamics, inertia, so3

PRISM_INVERSE_INERTIA = np.diag([2.4, 0.71, 0.6])
DT = 1e-3
NUM_STEPS = 100


def initial_state(seed: int = 0):
    rng = np.random.default_rng(seed)
    q0 = ScipyRotation.random(random_state=seed).as_quat(scalar_first=True)
    pi0 = rng.normal(size=3)
    return q0, 50.0 * pi0 / np.linalg.norm(pi0)


def reference_solution(q0, pi0, inverse_inertia, times):
    """Independent float64 solve of dR/dt = R hat(J^-1 pi), dpi/dt = pi x J^-1 pi on matrices."""

    def rhs(_, y):
        rotation, pi = y[:9].reshape(3, 3), y[9:]
        omega = inverse_inertia @ pi
        skew = np.array([[0, -omega[2], omega[1]], [omega[2], 0, -omega[0]], [-omega[1], omega[0], 0]])
        return np.concatenate([(rotation @ skew).ravel(), np.cross(pi, omega)])

    y0 = np.concatenate([ScipyRotation.from_quat(q0, scalar_first=True).as_matrix().ravel(), pi0])
    solution = solve_ivp(rhs, (times[0], times[-1]), y0, t_eval=times, method="DOP853", rtol=1e-13, atol=1e-13)
    return solution.y[:9].T.reshape(-1, 3, 3), solution.y[9:].T


def test_quaternion_kinematics_is_rotation_kinematics():
    # d/dt R(q) along dq = 1/2 Q(Omega) q must equal R hat(Omega): this pins the factor 1/2.
    q = jnp.asarray(ScipyRotation.random(random_state=4).as_quat(scalar_first=True), jnp.float32)
    pi = jnp.array([3.0, -20.0, 7.0])
    inverse_inertia = jnp.asarray(PRISM_INVERSE_INERTIA, jnp.float32)
    derivative = dynamics.lie_poisson_vector_field(dynamics.RigidBodyState(q=q, pi=pi), inverse_inertia)
    _, rotation_rate = jax.jvp(so3.quaternion_to_rotation, (q,), (derivative.q,))
    expected = so3.quaternion_to_rotation(q) @ so3.hat(inverse_inertia @ pi)
    np.testing.assert_allclose(rotation_rate, expected, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(derivative.pi, np.cross(pi, inverse_inertia @ pi), rtol=1e-6)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rk4_conserves_invariants_and_matches_float64_reference(x64, seed):
    q0, pi0 = initial_state(seed)
    states = dynamics.rollout(jnp.asarray(q0), jnp.asarray(pi0), jnp.asarray(PRISM_INVERSE_INERTIA), DT, NUM_STEPS)
    assert states.q.shape == (NUM_STEPS + 1, 4) and states.pi.shape == (NUM_STEPS + 1, 3)
    energy = np.asarray(dynamics.energy(states.pi, jnp.asarray(PRISM_INVERSE_INERTIA)))
    casimir = np.asarray(dynamics.casimir(states.pi))
    assert np.max(np.abs(energy / energy[0] - 1)) < 1e-5
    assert np.max(np.abs(casimir / casimir[0] - 1)) < 1e-5
    world_momentum = np.asarray(dynamics.world_angular_momentum(states))
    np.testing.assert_allclose(world_momentum, np.broadcast_to(world_momentum[0], world_momentum.shape), atol=1e-6 * 50)

    times = DT * np.arange(NUM_STEPS + 1)
    reference_rotations, reference_pi = reference_solution(q0, pi0, PRISM_INVERSE_INERTIA, times)
    np.testing.assert_allclose(so3.quaternion_to_rotation(states.q), reference_rotations, atol=1e-6)
    np.testing.assert_allclose(states.pi / 50.0, reference_pi / 50.0, atol=1e-6)


@pytest.mark.parametrize("solver", ["tsit5", "dopri5"])
def test_adaptive_solvers_match_float64_reference(x64, solver):
    q0, pi0 = initial_state(5)
    inverse_inertia = np.array([[2.0, 0.3, -0.1], [0.3, 1.1, 0.2], [-0.1, 0.2, 0.7]])
    states = dynamics.rollout(
        jnp.asarray(q0), jnp.asarray(pi0), jnp.asarray(inverse_inertia), DT, 50, solver=solver, rtol=1e-10, atol=1e-10
    )
    reference_rotations, reference_pi = reference_solution(q0, pi0, inverse_inertia, DT * np.arange(51))
    np.testing.assert_allclose(so3.quaternion_to_rotation(states.q), reference_rotations, atol=1e-8)
    np.testing.assert_allclose(states.pi, reference_pi, atol=1e-7)


def test_rk4_is_fourth_order(x64):
    # Halving the step must cut the global error ~16x; a lower-order slip (a wrong
    # tableau, a missing stage) shows up as a ratio near 2, 4 or 8.
    q0, pi0 = initial_state(7)
    horizon = 0.05
    _, reference_pi = reference_solution(q0, pi0, PRISM_INVERSE_INERTIA, np.array([0.0, horizon]))
    errors = []
    for num_steps in (10, 20, 40):
        states = dynamics.rollout(
            jnp.asarray(q0), jnp.asarray(pi0), jnp.asarray(PRISM_INVERSE_INERTIA), horizon / num_steps, num_steps
        )
        errors.append(np.linalg.norm(np.asarray(states.pi[-1]) - reference_pi[-1]))
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all((ratios > 13) & (ratios < 19)), ratios


def test_uniform_cube_keeps_pi_constant_and_spins_about_it(x64):
    q0, pi0 = initial_state(3)
    inverse_inertia = 3.0 * jnp.eye(3)
    # Closed form: R(t) = R0 exp(t J^-1 pi0), 0.15 rad a frame here.
    expected = ScipyRotation.from_quat(q0, scalar_first=True).as_matrix() @ so3.exp(
        DT * NUM_STEPS * 3.0 * jnp.asarray(pi0)
    )
    for solver, tolerance in [("rk4", 1e-5), ("tsit5", 1e-9)]:
        states = dynamics.rollout(
            jnp.asarray(q0), jnp.asarray(pi0), inverse_inertia, DT, NUM_STEPS, solver=solver, rtol=1e-12, atol=1e-12
        )
        np.testing.assert_allclose(states.pi, np.broadcast_to(pi0, (NUM_STEPS + 1, 3)), atol=1e-12)
        np.testing.assert_allclose(so3.quaternion_to_rotation(states.q[-1]), expected, atol=tolerance)


def test_angular_velocity_from_a_simulated_pair_reproduces_the_simulation(x64):
    # The paper's erratum (BUILD_NOTES.md): Omega = log(R0^T R1) / dt, then pi0 = J Omega0, forward.
    # For the cube Omega is constant and R_t = R0 exp(t Omega) exactly, so the two-frame
    # estimate must be exact and the forward rollout must reproduce every later frame.
    q0, pi0 = initial_state(9)
    inverse_inertia = 3.0 * jnp.eye(3)
    rotation_0 = jnp.asarray(ScipyRotation.from_quat(q0, scalar_first=True).as_matrix())
    omega = inverse_inertia @ jnp.asarray(pi0)
    rotations = jnp.stack([rotation_0 @ so3.exp(t * DT * omega) for t in range(21)])
    omega0 = so3.angular_velocity(rotations[0], rotations[1], DT)
    pi_estimate = jnp.linalg.solve(inverse_inertia, omega0)
    np.testing.assert_allclose(pi_estimate, pi0, rtol=1e-10)
    predicted = dynamics.rollout(
        so3.rotation_to_quaternion(rotations[0]),
        pi_estimate,
        inverse_inertia,
        DT,
        20,
        solver="tsit5",
        rtol=1e-12,
        atol=1e-12,
    )
    np.testing.assert_allclose(so3.quaternion_to_rotation(predicted.q), rotations, atol=1e-9)
    # Halving the estimate, as the paper's public estimator does, misses frame 20 by ~1.5 rad.
    halved = dynamics.rollout(so3.rotation_to_quaternion(rotations[0]), pi_estimate / 2, inverse_inertia, DT, 20)
    assert so3.rotation_angle(so3.quaternion_to_rotation(halved.q[-1]).T @ rotations[-1]) > 1.0


def test_rollout_gradients_wrt_inertia_parameters_match_finite_differences(x64):
    q0, pi0 = initial_state(11)
    target = jnp.asarray(ScipyRotation.random(random_state=12).as_matrix())

    def loss(params):
        inverse_inertia = inertia.spd_from_params(params)
        states = dynamics.rollout(jnp.asarray(q0), jnp.asarray(pi0) / 10.0, inverse_inertia, 0.01, 15)
        rotations = so3.quaternion_to_rotation(states.q)
        return jnp.mean(so3.geodesic_distance_squared_frobenius(rotations, target)) + jnp.mean(states.pi**2)

    params = inertia.params_from_spd(jnp.array([[2.0, 0.3, -0.1], [0.3, 1.1, 0.2], [-0.1, 0.2, 0.7]]))
    check_grads(loss, (params,), order=1, modes=("rev",), eps=1e-5, atol=1e-6, rtol=1e-5)


def test_rollout_under_vmap_and_jit_matches_single_calls():
    seeds = range(4)
    q0 = jnp.asarray(np.stack([initial_state(s)[0] for s in seeds]), jnp.float32)
    pi0 = jnp.asarray(np.stack([initial_state(s)[1] for s in seeds]), jnp.float32)
    inverse_inertia = jnp.asarray(PRISM_INVERSE_INERTIA, jnp.float32)
    batched = jax.jit(jax.vmap(lambda q, p: dynamics.rollout(q, p, inverse_inertia, DT, 10)))(q0, pi0)
    assert batched.q.shape == (4, 11, 4) and batched.q.dtype == jnp.float32
    single = dynamics.rollout(q0[2], pi0[2], inverse_inertia, DT, 10)
    np.testing.assert_allclose(batched.q[2], single.q, atol=1e-6)
    np.testing.assert_allclose(batched.pi[2], single.pi, atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(batched.q, axis=-1), 1.0, atol=1e-6)


def test_rollout_refuses_bad_arguments():
    with pytest.raises(ValueError, match="solver"):
        dynamics.rollout(jnp.array([1.0, 0, 0, 0]), jnp.ones(3), jnp.eye(3), DT, 3, solver="euler")
    with pytest.raises(ValueError, match="num_steps"):
        dynamics.rollout(jnp.array([1.0, 0, 0, 0]), jnp.ones(3), jnp.eye(3), DT, -1)


def test_rk4_substeps_keep_a_fast_rollout_on_the_float64_solution(x64):
    # 3 rad a frame (an encoder pair off by its symmetry): one RK4 step a frame drifts far
    # from the true solution; four substeps stay close to it, and each equals four frames
    # of a quarter of the time step.
    inertia_tensor = np.diag([0.119, 0.403, 0.477])
    inverse_inertia = np.linalg.inv(inertia_tensor)
    omega = np.array([2.0, -1.5, 1.6])
    omega *= 3.0 / np.linalg.norm(omega)
    q0, pi0 = np.array([1.0, 0.0, 0.0, 0.0]), inertia_tensor @ omega
    _, reference_pi = reference_solution(q0, pi0, inverse_inertia, np.arange(10.0))
    errors = {}
    for substeps in (1, 4):
        states = dynamics.rollout(
            jnp.asarray(q0), jnp.asarray(pi0), jnp.asarray(inverse_inertia), 1.0, 9, substeps=substeps
        )
        errors[substeps] = np.abs(np.asarray(states.pi) - reference_pi).max() / np.linalg.norm(pi0)
    assert errors[1] > 0.05 and errors[4] < 0.01, errors
    quarter = dynamics.rollout(jnp.asarray(q0), jnp.asarray(pi0), jnp.asarray(inverse_inertia), 0.25, 36)
    substepped = dynamics.rollout(jnp.asarray(q0), jnp.asarray(pi0), jnp.asarray(inverse_inertia), 1.0, 9, substeps=4)
    np.testing.assert_allclose(substepped.pi, quarter.pi[::4], atol=1e-9)
    with pytest.raises(ValueError, match="substeps"):
        dynamics.rollout(jnp.asarray(q0), jnp.asarray(pi0), jnp.asarray(inverse_inertia), 1.0, 9, substeps=0)


def test_the_forward_mode_rollout_is_the_same_solve_and_its_jacobian_matches_reverse_mode(x64):
    q0, pi0 = initial_state(3)
    inverse = jnp.asarray(PRISM_INVERSE_INERTIA)

    def final(pi, forward_mode):
        states = dynamics.rollout(jnp.asarray(q0), pi, inverse, DT, 5, substeps=2, forward_mode=forward_mode)
        return jnp.concatenate([states.q[-1], states.pi[-1]])

    pi = jnp.asarray(pi0)
    np.testing.assert_array_equal(final(pi, True), final(pi, False))
    np.testing.assert_allclose(
        jax.jacfwd(lambda p: final(p, True))(pi), jax.jacrev(lambda p: final(p, False))(pi), rtol=1e-10, atol=1e-12
    )
    with pytest.raises(TypeError, match="forward-mode"):
        jax.jacfwd(lambda p: final(p, False))(pi)
