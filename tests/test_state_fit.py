"""so3jax.state_fit: the rollout's state fitted to pixels, against closed forms and float64 paths.

The renderer is a small differentiable stand-in for the decoder: coloured Gaussian blobs
at the orthographic images of a few body points, shaded by depth, so that a pose is told
by its pixels. The rendered truth comes from a closed form (a constant-rate path, J = I)
or from scipy's float64 integration of Euler's equations (`tests.test_dynamics`).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation as ScipyRotation

from so3jax import dynamics, evaluate, model, so3, state_fit
from tests.test_dynamics import reference_solution

POINTS = np.array([[0.6, 0.0, 0.0], [0.0, 0.4, 0.0], [0.0, 0.0, 0.25], [-0.3, -0.2, 0.1]])
COLOURS = np.array([[1.0, 0.2, 0.0], [0.0, 1.0, 0.3], [0.2, 0.0, 1.0], [0.7, 0.7, 0.0]])
INVERSE_INERTIA = np.linalg.inv(np.diag([0.3, 0.45, 0.6]))


def render(rotations, size: int = 16):
    """``(n, 3, 3)`` -> ``(n, size, size, 3)``: blobs at the points' images, brighter nearer."""
    world = jnp.einsum("nij,pj->npi", rotations, jnp.asarray(POINTS, rotations.dtype))
    axis = jnp.linspace(-1.0, 1.0, size, dtype=rotations.dtype)
    squared = (axis[None, None, None, :] - world[..., 0, None, None]) ** 2 + (
        axis[None, None, :, None] - world[..., 1, None, None]
    ) ** 2
    intensity = jnp.exp(-squared / (2 * 0.15**2)) * (1.0 + 0.5 * world[..., 2, None, None])
    return jnp.einsum("nphw,pc->nhwc", intensity, jnp.asarray(COLOURS, rotations.dtype))


def perturbed(rotation, rate, inverse_inertia, *, angle=0.08, rate_factor=1.3, seed=0):
    """A state off the truth by ``angle`` radians and ``rate_factor`` of the rate."""
    axis = np.random.default_rng(seed).normal(size=3)
    moved = rotation @ ScipyRotation.from_rotvec(angle * axis / np.linalg.norm(axis)).as_matrix()
    return dynamics.RigidBodyState(
        q=jnp.asarray(ScipyRotation.from_matrix(moved).as_quat(scalar_first=True)),
        pi=jnp.asarray(np.linalg.solve(inverse_inertia, rate_factor * rate)),
    )


def rotation_error(q, rotation):
    return float(so3.rotation_angle(rotation.T @ so3.quaternion_to_rotation(q)))


def test_a_constant_rate_path_is_recovered_from_a_state_off_in_pose_and_rate(x64):
    # J = I: Omega is constant and R_j = R_0 exp(j hat(Omega)) in closed form.
    start, omega = ScipyRotation.random(random_state=3), np.array([0.05, -0.08, 0.03])
    path = np.stack([(start * ScipyRotation.from_rotvec(j * omega)).as_matrix() for j in range(9)])
    frames = render(jnp.asarray(path))
    guess = perturbed(path[0], omega, np.eye(3))
    fit = state_fit.fit_initial_state(render, frames, guess, jnp.eye(3), 1.0, steps=12, substeps=4)
    assert rotation_error(guess.q, path[0]) > 0.07
    assert rotation_error(fit.state.q, path[0]) < 1e-5
    np.testing.assert_allclose(fit.state.pi, omega, atol=1e-6)
    assert float(fit.initial_cost) > 1.0 and float(fit.cost) < 1e-9


def test_an_euler_top_s_state_is_recovered_against_a_float64_integration(x64):
    # An asymmetric J: the frames are rendered from scipy's DOP853 solution at tolerance 1e-13.
    q0 = ScipyRotation.random(random_state=8).as_quat(scalar_first=True)
    pi0 = np.array([0.02, -0.03, 0.05])  # about 0.07-0.1 rad a frame through this J
    rotations, _ = reference_solution(q0, pi0, INVERSE_INERTIA, np.arange(9.0))
    frames = render(jnp.asarray(rotations))
    guess = perturbed(rotations[0], INVERSE_INERTIA @ pi0, INVERSE_INERTIA, angle=0.1, rate_factor=0.75, seed=1)
    fit = state_fit.fit_initial_state(render, frames, guess, jnp.asarray(INVERSE_INERTIA), 1.0, steps=12, substeps=8)
    # RK4 at 8 steps a frame is ~1e-8 off the float64 path over 8 frames.
    assert rotation_error(fit.state.q, rotations[0]) < 1e-5
    np.testing.assert_allclose(fit.state.pi, pi0, rtol=1e-4)


def test_the_cost_never_rises_and_zero_steps_return_the_start(x64):
    # A start far off (0.6 rad, half the rate): some trial steps are rejected, none raises C.
    start, omega = ScipyRotation.random(random_state=4), np.array([0.09, 0.02, -0.06])
    path = np.stack([(start * ScipyRotation.from_rotvec(j * omega)).as_matrix() for j in range(6)])
    frames = render(jnp.asarray(path))
    guess = perturbed(path[0], omega, np.eye(3), angle=0.6, rate_factor=0.5, seed=2)
    fit = state_fit.fit_initial_state(render, frames, guess, jnp.eye(3), 1.0, steps=8)
    costs = np.concatenate([[float(fit.initial_cost)], np.asarray(fit.history)])
    # (a rejected step keeps the cost; recomputed at the kept state it may move in the last digit)
    assert np.all(np.diff(costs) <= 1e-12 * costs[0]) and costs[-1] < 0.5 * costs[0]
    assert float(fit.cost) == costs[-1]
    # The history is the cost of the state returned after each number of steps.
    three = state_fit.fit_initial_state(render, frames, guess, jnp.eye(3), 1.0, steps=3)
    assert float(three.cost) == pytest.approx(costs[3], rel=1e-9)
    unchanged = state_fit.fit_initial_state(render, frames, guess, jnp.eye(3), 1.0, steps=0)
    np.testing.assert_array_equal(unchanged.state.q, guess.q)
    np.testing.assert_array_equal(unchanged.state.pi, guess.pi)
    assert float(unchanged.cost) == float(unchanged.initial_cost) == pytest.approx(costs[0])
    assert unchanged.history.shape == (0,)


def test_bad_arguments_are_named():
    frames = jnp.zeros((1, 16, 16, 3))
    guess = dynamics.RigidBodyState(q=jnp.array([1.0, 0, 0, 0]), pi=jnp.zeros(3))
    with pytest.raises(ValueError, match="at least 2 frames"):
        state_fit.fit_initial_state(render, frames, guess, jnp.eye(3), 1.0, steps=1)
    with pytest.raises(ValueError, match="steps must be a non-negative int"):
        state_fit.fit_initial_state(render, jnp.zeros((3, 16, 16, 3)), guess, jnp.eye(3), 1.0, steps=-1)
    with pytest.raises(ValueError, match="initial_state_fit_steps must be a non-negative integer"):
        model.ModelSpec(initial_state_fit_steps=-2)
    with pytest.raises(ValueError, match="needs dynamics='lie_poisson'"):
        model.ModelSpec(dynamics="lstm", initial_state_fit_steps=3)
    with pytest.raises(ValueError, match="leaky decoder"):
        model.ModelSpec(unpool_with_ground_truth_indices=True, initial_state_fit_steps=3)


def _evaluation_rollout(monkeypatch, encodings, fit_steps):
    """`evaluate.rollout_trajectory` of frames, jitted, the encoder answering ``encodings``, the blob decoder."""
    spec = model.ModelSpec(frame_dt=1.0, initial_state_frames=5, initial_state_fit_steps=fit_steps, rk4_substeps=4)
    variables = model.init_variables(spec, key=jax.random.key(0))  # J = I at initialisation
    monkeypatch.setattr(model, "encode_sequence_for_decoding", lambda *args: (jnp.asarray(encodings), None, None))
    monkeypatch.setattr(model, "decode", lambda spec, variables, rotations, **kwargs: (render(rotations), None))
    protocol = evaluate.Protocol(first_scored_frame=9, horizon=4)
    return jax.jit(lambda frames: evaluate.rollout_trajectory(spec, variables, frames, protocol))


def _worst_error(rotations, truth):
    return max(rotation_error(so3.rotation_to_quaternion(r), t) for r, t in zip(rotations, truth, strict=True))


def test_the_evaluation_s_fitted_state_continues_the_true_path_from_noisy_encodings(monkeypatch, x64):
    # The encodings are the truth off by ~0.04 rad each; the nine conditioning frames are the
    # truth's pixels. Fitted, the rollout continues the true path; from the encodings alone
    # it does not. The scored frames are noise: the fit must not read them.
    start, omega = ScipyRotation.random(random_state=5), np.array([0.04, 0.07, -0.05])
    path = np.stack([(start * ScipyRotation.from_rotvec(j * omega)).as_matrix() for j in range(13)])
    encodings = path @ ScipyRotation.from_rotvec(0.04 * np.random.default_rng(0).normal(size=(13, 3))).as_matrix()
    frames = render(jnp.asarray(path))
    frames = frames.at[9:].set(jax.random.uniform(jax.random.key(1), frames[9:].shape, frames.dtype))
    fitted_rollout = _evaluation_rollout(monkeypatch, encodings, fit_steps=10)
    fitted = fitted_rollout(frames)
    plain = _evaluation_rollout(monkeypatch, encodings, fit_steps=0)(frames)
    assert _worst_error(fitted.predicted_rotations, path[9:]) < 1e-4
    assert _worst_error(plain.predicted_rotations, path[9:]) > 1e-2
    assert fitted.predicted_momenta.shape == plain.predicted_momenta.shape == (4 + 5, 3)
    np.testing.assert_allclose(fitted.predicted_momenta, np.broadcast_to(omega, (9, 3)), atol=1e-5)
    # Frames outside the nine conditioning ones change nothing.
    moved = fitted_rollout(frames.at[9:].set(0.0))
    np.testing.assert_array_equal(moved.predicted_rotations, fitted.predicted_rotations)
    # The conditioning frames of another path (turned by 0.05 rad): the fit follows them.
    turned = path @ ScipyRotation.from_rotvec([0.03, -0.04, 0.0]).as_matrix()
    followed = fitted_rollout(frames.at[:9].set(render(jnp.asarray(turned[:9]))))
    assert _worst_error(followed.predicted_rotations, turned[9:]) < 1e-4
