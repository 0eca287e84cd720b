"""so3jax.so3 against scipy.spatial.transform.Rotation and closed forms.

Rotations are drawn by hypothesis as axis-angle pairs whose angles cluster where the
maps are awkward: near 0, near pi and in between.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from jax.test_util import check_grads
from scipy.spatial.transform import Rotation as ScipyRotation

from so3jax import so3

finite = st.floats(-1.0, 1.0, allow_nan=False, width=64)
unit_axis = (
    st.tuples(finite, finite, finite)
    .filter(lambda a: np.linalg.norm(a) > 1e-3)
    .map(lambda a: np.array(a) / np.linalg.norm(a))
)
awkward_angle = st.one_of(
    st.floats(0.0, 1e-4),
    st.floats(1e-4, 0.1),
    st.floats(0.1, np.pi - 0.1),
    st.floats(np.pi - 1e-2, np.pi - 1e-6),
)
rotation_vector = st.builds(lambda axis, angle: axis * angle, unit_axis, awkward_angle)


def scipy_rotation(omega: np.ndarray) -> ScipyRotation:
    return ScipyRotation.from_rotvec(np.asarray(omega, dtype=np.float64))


def assert_is_rotation(matrix, atol):
    matrix = np.asarray(matrix, dtype=np.float64)
    np.testing.assert_allclose(matrix.T @ matrix, np.eye(3), atol=atol)
    np.testing.assert_allclose(np.linalg.det(matrix), 1.0, atol=atol)


@given(rotation_vector)
def test_exp_matches_scipy(omega):
    expected = scipy_rotation(omega).as_matrix()
    actual = so3.exp(jnp.asarray(omega, jnp.float32))
    np.testing.assert_allclose(actual, expected, atol=2e-6)
    assert_is_rotation(actual, atol=2e-6)


@given(rotation_vector)
def test_log_matches_scipy_and_inverts_exp(omega):
    with jax.enable_x64(True):
        matrix = jnp.asarray(scipy_rotation(omega).as_matrix())
        recovered = so3.log(matrix)
        np.testing.assert_allclose(so3.exp(recovered), matrix, atol=1e-12)
        # Away from pi the rotation vector itself is unique.
        if np.linalg.norm(omega) < np.pi - 1e-3:
            np.testing.assert_allclose(recovered, scipy_rotation(omega).as_rotvec(), atol=1e-10)
        assert np.linalg.norm(recovered) <= np.pi + 1e-12


@given(rotation_vector)
def test_log_float32_is_exact_near_identity_and_sane_near_pi(omega):
    matrix = jnp.asarray(scipy_rotation(omega).as_matrix(), jnp.float32)
    recovered = np.asarray(so3.log(matrix), np.float64)
    angle = np.linalg.norm(omega)
    assert np.all(np.isfinite(recovered))
    # The float32 matrix itself carries ~6e-8 of rounding, which bounds any log.
    np.testing.assert_allclose(np.linalg.norm(recovered), angle, atol=1e-3 if angle > np.pi - 1e-2 else 2e-6)
    np.testing.assert_allclose(so3.exp(jnp.asarray(recovered, jnp.float32)), matrix, atol=1e-5)


@given(rotation_vector)
def test_quaternion_to_rotation_matches_scipy(omega):
    reference = scipy_rotation(omega)
    quaternion = reference.as_quat(scalar_first=True)
    with jax.enable_x64(True):
        np.testing.assert_allclose(
            so3.quaternion_to_rotation(jnp.asarray(quaternion)), reference.as_matrix(), atol=1e-14
        )
        # Any non-zero scale and either sign give the same rotation.
        np.testing.assert_allclose(
            so3.quaternion_to_rotation(jnp.asarray(-3.0 * quaternion)), reference.as_matrix(), atol=1e-14
        )


@given(rotation_vector)
def test_rotation_to_quaternion_matches_scipy_up_to_sign(omega):
    reference = scipy_rotation(omega)
    with jax.enable_x64(True):
        quaternion = np.asarray(so3.rotation_to_quaternion(jnp.asarray(reference.as_matrix())))
    expected = reference.as_quat(scalar_first=True)
    sign = np.sign(np.dot(quaternion, expected))
    np.testing.assert_allclose(quaternion, sign * expected, atol=1e-12)
    assert quaternion[0] >= 0
    np.testing.assert_allclose(np.linalg.norm(quaternion), 1.0, atol=1e-14)


@given(rotation_vector)
def test_quaternion_round_trips_in_float32(omega):
    matrix = jnp.asarray(scipy_rotation(omega).as_matrix(), jnp.float32)
    quaternion = so3.rotation_to_quaternion(matrix)
    np.testing.assert_allclose(so3.quaternion_to_rotation(quaternion), matrix, atol=2e-6)
    again = so3.rotation_to_quaternion(so3.quaternion_to_rotation(quaternion))
    sign = np.sign(np.dot(again, quaternion))
    np.testing.assert_allclose(again, sign * quaternion, atol=2e-6)


def test_rotation_to_quaternion_picks_well_conditioned_branch_near_pi():
    # At angle pi the trace is -1, so the naive w-branch divides by ~0; the chosen branch
    # must still recover the axis to float32 precision.
    axis = np.array([0.3, -0.5, 0.81])
    axis /= np.linalg.norm(axis)
    for angle in [np.pi, np.pi - 1e-6, np.pi - 1e-3]:
        matrix = jnp.asarray(scipy_rotation(axis * angle).as_matrix(), jnp.float32)
        quaternion = np.asarray(so3.rotation_to_quaternion(matrix))
        np.testing.assert_allclose(np.abs(quaternion[1:] / np.linalg.norm(quaternion[1:])), np.abs(axis), atol=1e-6)
        np.testing.assert_allclose(so3.quaternion_to_rotation(quaternion), matrix, atol=2e-6)


@given(
    st.tuples(finite, finite, finite).filter(lambda a: np.linalg.norm(a) > 1e-2),
    st.tuples(finite, finite, finite),
    st.floats(1e-3, 1.0),
)
def test_gram_schmidt_matches_qr_and_tolerates_nearly_parallel_inputs(u, direction, separation):
    # v is u tilted by a small amount: as low as 1e-3 rad, the hardest regime the encoder meets.
    u = np.asarray(u)
    direction = np.asarray(direction) - np.dot(direction, u) / np.dot(u, u) * u
    if np.linalg.norm(direction) < 1e-6:
        direction = (
            np.cross(u, [1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 * np.linalg.norm(u) else np.cross(u, [0.0, 1.0, 0.0])
        )
    v = 2.5 * (u / np.linalg.norm(u) + separation * direction / np.linalg.norm(direction))
    matrix = np.asarray(so3.gram_schmidt(jnp.asarray(u, jnp.float32), jnp.asarray(v, jnp.float32)), np.float64)
    assert_is_rotation(matrix, atol=2e-6)
    # Independent oracle: QR of [u v], with signs chosen so the diagonal of R is positive.
    q_factor, r_factor = np.linalg.qr(np.stack([u, v], axis=-1))
    q_factor = q_factor * np.sign(np.diag(r_factor))
    np.testing.assert_allclose(matrix[:, :2], q_factor, atol=5e-7 / separation)
    np.testing.assert_allclose(matrix[:, 2], np.cross(q_factor[:, 0], q_factor[:, 1]), atol=5e-7 / separation)


@given(rotation_vector)
def test_s2s2_from_rotation_is_right_inverse_of_gram_schmidt(omega):
    matrix = jnp.asarray(scipy_rotation(omega).as_matrix(), jnp.float32)
    u, v = so3.s2s2_from_rotation(matrix)
    np.testing.assert_allclose(so3.gram_schmidt(u, v), matrix, atol=1e-6)
    # And the map ignores positive rescaling of its inputs.
    np.testing.assert_allclose(so3.gram_schmidt(7.0 * u, 0.2 * v), matrix, atol=1e-6)


@given(rotation_vector, st.floats(1e-7, 1.0).map(lambda s: s * 1e-2))
def test_angular_velocity_recovers_known_omega(omega, step):
    rng = np.random.default_rng(abs(hash(tuple(np.round(omega, 6)))) % 2**32)
    body_rate = rng.normal(size=3)
    body_rate *= step / np.linalg.norm(body_rate)  # |Omega dt| from 1e-9 to 1e-2 rad
    dt = 1e-3
    rotation_0 = scipy_rotation(omega).as_matrix()
    rotation_1 = rotation_0 @ scipy_rotation(body_rate).as_matrix()
    estimated = so3.angular_velocity(jnp.asarray(rotation_0, jnp.float32), jnp.asarray(rotation_1, jnp.float32), dt)
    # float32 rotation matrices carry ~1e-7 rounding, i.e. ~1e-7 rad of angle.
    np.testing.assert_allclose(np.asarray(estimated) * dt, body_rate, atol=3e-7)
    with jax.enable_x64(True):
        estimated64 = so3.angular_velocity(jnp.asarray(rotation_0), jnp.asarray(rotation_1), dt)
    np.testing.assert_allclose(np.asarray(estimated64) * dt, body_rate, rtol=1e-8, atol=1e-15)


def test_angular_velocity_of_identical_frames_is_zero_with_finite_gradient():
    u = jnp.array([0.3, -1.2, 0.5])
    v = jnp.array([1.0, 0.4, 0.2])

    def speed_squared(u1, v1):
        return jnp.sum(so3.angular_velocity(so3.gram_schmidt(u, v), so3.gram_schmidt(u1, v1), 1e-3) ** 2)

    omega = so3.angular_velocity(so3.gram_schmidt(u, v), so3.gram_schmidt(u, v), 1e-3)
    np.testing.assert_array_equal(omega, np.zeros(3))
    gradients = jax.grad(speed_squared, argnums=(0, 1))(u, v)
    for gradient in gradients:
        assert np.all(np.isfinite(gradient))
        np.testing.assert_allclose(gradient, 0.0, atol=1e-6)  # a minimum of |Omega|^2
    # The first derivative of Omega itself at the identity: d log(exp(w)) / dw = I.
    jacobian = jax.jacobian(lambda w: so3.log(so3.exp(w)))(jnp.zeros(3))
    np.testing.assert_allclose(jacobian, np.eye(3), atol=1e-6)


# Jitted once for every angle below: check_grads evaluates each dozens of times, which op by
# op costs seconds.
_OMEGA_0 = (0.4, -1.1, 2.0)  # the first rotation of the angular-velocity check, as a rotation vector
_log_exp = jax.jit(lambda w: so3.log(so3.exp(w)))
_rate_from = jax.jit(
    lambda u, v: so3.angular_velocity(so3.exp(jnp.array(_OMEGA_0, u.dtype)), so3.gram_schmidt(u, v), 1e-3)
)


@pytest.mark.parametrize("angle", [0.0, 1e-6, 1e-3, 0.5, 2.5])
def test_log_and_angular_velocity_gradients_match_finite_differences(x64, angle):
    axis = jnp.array([0.2, 0.7, -0.4]) / jnp.linalg.norm(jnp.array([0.2, 0.7, -0.4]))
    check_grads(_log_exp, (axis * angle + jnp.array([1e-9, 0.0, 0.0]),), order=2, modes=("fwd", "rev"))
    rotation_0 = so3.exp(jnp.array(_OMEGA_0))
    check_grads(
        _rate_from,
        so3.s2s2_from_rotation(rotation_0 @ so3.exp(axis * angle)),
        order=1,
        modes=("rev",),
        eps=1e-6,
    )


def test_functions_work_under_jit_and_vmap():
    omegas = jnp.asarray(ScipyRotation.random(16, random_state=3).as_rotvec(), jnp.float32)
    rotations = jax.vmap(so3.exp)(omegas)
    np.testing.assert_allclose(jax.jit(jax.vmap(so3.log))(rotations), so3.log(rotations), atol=1e-6)
    quaternions = jax.jit(jax.vmap(so3.rotation_to_quaternion))(rotations)
    np.testing.assert_allclose(jax.vmap(so3.quaternion_to_rotation)(quaternions), rotations, atol=2e-6)
    rates = jax.jit(jax.vmap(so3.angular_velocity, in_axes=(0, 0, None)))(rotations[:-1], rotations[1:], 0.1)
    np.testing.assert_allclose(rates, so3.angular_velocity(rotations[:-1], rotations[1:], 0.1), rtol=1e-5, atol=1e-4)


def test_hat_vee_and_latent_distance_closed_forms():
    omega = jnp.array([0.3, -0.2, 0.9])
    y = jnp.array([1.0, 2.0, -0.5])
    np.testing.assert_allclose(so3.hat(omega) @ y, np.cross(omega, y), atol=1e-6)
    np.testing.assert_allclose(so3.vee(so3.hat(omega)), omega, atol=1e-7)
    angle = 0.7
    rotation_a = so3.exp(jnp.array([0.0, 0.0, 1.3]))
    rotation_b = rotation_a @ so3.exp(jnp.array([angle, 0.0, 0.0]))
    np.testing.assert_allclose(
        so3.geodesic_distance_squared_frobenius(rotation_a, rotation_b), 4 * (1 - np.cos(angle)), rtol=1e-5
    )
    np.testing.assert_allclose(so3.rotation_angle(rotation_b.T @ rotation_a), angle, rtol=1e-5)
