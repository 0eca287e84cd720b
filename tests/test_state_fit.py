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

from so3jax import augment, decoder_refit, dynamics, evaluate, model, so3, state_fit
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


def render_as_the_camera(rotations, size: int = 16):
    """`render` with row 0 at the top (image up = world +y), the datasets' convention."""
    return render(rotations, size)[:, ::-1]


def _quarter_turn(k):
    return np.round(np.asarray(augment.rotation_about_z(jnp.asarray(k * np.pi / 2))))


def test_a_quarter_turn_of_the_frames_is_the_render_of_the_rolled_pose(x64):
    # The symmetry the rolls rest on, for this renderer: np.rot90 of the frame of R is the
    # frame of R_z(pi/2) R (and augment.roll_image by pi/2, away from the corners).
    rotations = jnp.asarray(ScipyRotation.random(3, random_state=2).as_matrix())
    frames = render_as_the_camera(rotations)
    for k in range(4):
        np.testing.assert_allclose(
            render_as_the_camera(jnp.asarray(_quarter_turn(k)) @ rotations),
            np.rot90(frames, k, axes=(1, 2)),
            atol=1e-12,
        )
    rolled = jax.vmap(augment.roll_image, in_axes=(0, None))(frames, jnp.pi / 2)
    np.testing.assert_allclose(rolled[:, 1:-1, 1:-1], np.rot90(frames, 1, axes=(1, 2))[:, 1:-1, 1:-1], atol=1e-9)


def test_the_rolls_recover_the_state_and_average_a_pose_dependent_decoder_error_out(x64):
    start, omega = ScipyRotation.random(random_state=3), np.array([0.05, -0.08, 0.03])
    path = np.stack([(start * ScipyRotation.from_rotvec(j * omega)).as_matrix() for j in range(9)])
    frames = render_as_the_camera(jnp.asarray(path))
    guess = perturbed(path[0], omega, np.eye(3))
    exact = state_fit.fit_initial_state(
        render_as_the_camera, frames, guess, jnp.eye(3), 1.0, steps=12, substeps=4, rolls=4
    )
    assert rotation_error(exact.state.q, path[0]) < 1e-5 and float(exact.cost) < 1e-9
    np.testing.assert_allclose(exact.state.pi, omega, atol=1e-6)

    # A decoder that draws R turned about the view axis by 0.05 R[0, 0] rad: the error
    # changes sign under a half-turn of the world about z, so the four rolls' errors cancel
    # to first order while the frames alone pull the fit onto it.
    def biased(rotations):
        turn = augment.rotation_about_z(0.05 * rotations[:, 0, 0])
        return render_as_the_camera(turn @ rotations)

    plain = state_fit.fit_initial_state(biased, frames, guess, jnp.eye(3), 1.0, steps=12, substeps=4)
    rolled = state_fit.fit_initial_state(biased, frames, guess, jnp.eye(3), 1.0, steps=12, substeps=4, rolls=4)
    plain_error, rolled_error = rotation_error(plain.state.q, path[0]), rotation_error(rolled.state.q, path[0])
    assert plain_error > 0.01 and rolled_error < plain_error / 5, (plain_error, rolled_error)


def test_bad_arguments_are_named():
    frames = jnp.zeros((1, 16, 16, 3))
    guess = dynamics.RigidBodyState(q=jnp.array([1.0, 0, 0, 0]), pi=jnp.zeros(3))
    with pytest.raises(ValueError, match="at least 2 frames"):
        state_fit.fit_initial_state(render, frames, guess, jnp.eye(3), 1.0, steps=1)
    with pytest.raises(ValueError, match="steps must be a non-negative int"):
        state_fit.fit_initial_state(render, jnp.zeros((3, 16, 16, 3)), guess, jnp.eye(3), 1.0, steps=-1)
    with pytest.raises(ValueError, match="rolls must be 1, 2 or 4"):
        state_fit.fit_initial_state(render, jnp.zeros((3, 16, 16, 3)), guess, jnp.eye(3), 1.0, steps=1, rolls=3)
    with pytest.raises(ValueError, match=r"rolls=4 needs square frames .* got \(16, 12\)"):
        state_fit.fit_initial_state(render, jnp.zeros((3, 16, 12, 3)), guess, jnp.eye(3), 1.0, steps=1, rolls=4)
    for bad in (3, 0, True, 4.0):
        with pytest.raises(ValueError, match="initial_state_fit_rolls must be 1, 2 or 4"):
            model.ModelSpec(initial_state_fit_steps=5, initial_state_fit_rolls=bad)
    with pytest.raises(ValueError, match="initial_state_fit_rolls=4 needs initial_state_fit_steps > 0"):
        model.ModelSpec(initial_state_fit_rolls=4)
    with pytest.raises(ValueError, match="initial_state_fit_steps must be a non-negative integer"):
        model.ModelSpec(initial_state_fit_steps=-2)
    with pytest.raises(ValueError, match="needs dynamics='lie_poisson'"):
        model.ModelSpec(dynamics="lstm", initial_state_fit_steps=3)
    with pytest.raises(ValueError, match="leaky decoder"):
        model.ModelSpec(unpool_with_ground_truth_indices=True, initial_state_fit_steps=3)


def _evaluation_rollout(
    monkeypatch, encodings, fit_steps, symmetry_check=False, consensus_angle=0.0, starts=(), pair_starts=0, rolls=1,
    renderer=render,
):  # fmt: skip
    """`evaluate.rollout_trajectory` of frames, jitted, the encoder answering ``encodings``, the blob decoder."""
    spec = model.ModelSpec(
        frame_dt=1.0, initial_state_frames=5, initial_state_fit_steps=fit_steps, rk4_substeps=4,
        initial_state_symmetry_check=symmetry_check, initial_state_consensus_angle=consensus_angle,
        initial_state_consensus_starts=starts, initial_state_pair_starts=pair_starts, initial_state_fit_rolls=rolls,
    )  # fmt: skip
    variables = model.init_variables(spec, key=jax.random.key(0))  # J = I at initialisation
    monkeypatch.setattr(model, "encode_sequence_for_decoding", lambda *args: (jnp.asarray(encodings), None, None))
    monkeypatch.setattr(model, "decode", lambda spec, variables, rotations, **kwargs: (renderer(rotations), None))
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


def test_the_evaluation_refits_its_kept_start_with_the_rolls(monkeypatch, x64):
    # The decoder of the test above that draws R turned about the view axis by 0.05 R[0, 0]
    # rad: fitted to the frames alone the rollout follows its error; refitted with the four
    # rolls it continues the true path.
    start, omega = ScipyRotation.random(random_state=5), np.array([0.04, 0.07, -0.05])
    path = np.stack([(start * ScipyRotation.from_rotvec(j * omega)).as_matrix() for j in range(13)])
    encodings = path @ ScipyRotation.from_rotvec(0.04 * np.random.default_rng(0).normal(size=(13, 3))).as_matrix()
    frames = render_as_the_camera(jnp.asarray(path))

    def biased(rotations):
        return render_as_the_camera(augment.rotation_about_z(0.05 * rotations[:, 0, 0]) @ rotations)

    plain = _evaluation_rollout(monkeypatch, encodings, fit_steps=10, renderer=biased)(frames)
    rolled = _evaluation_rollout(monkeypatch, encodings, fit_steps=10, renderer=biased, rolls=4)(frames)
    plain_error = _worst_error(plain.predicted_rotations, path[9:])
    rolled_error = _worst_error(rolled.predicted_rotations, path[9:])
    assert plain_error > 0.02 and rolled_error < plain_error / 5, (plain_error, rolled_error)


def test_the_inertia_s_symmetries_are_the_identity_and_scipy_s_half_turns_about_its_principal_axes(x64):
    rng = np.random.default_rng(3)
    axes = ScipyRotation.random(random_state=4).as_matrix()
    inertia_tensor = axes @ np.diag([0.2, 0.5, 0.6]) @ axes.T
    symmetries = np.asarray(state_fit.inertia_symmetries(jnp.asarray(inertia_tensor)))
    np.testing.assert_allclose(symmetries[0], np.eye(3), atol=1e-12)
    expected = [ScipyRotation.from_rotvec(np.pi * axes[:, i]).as_matrix() for i in range(3)]
    np.testing.assert_allclose(symmetries[1:], expected, atol=1e-12)
    for symmetry in symmetries:
        np.testing.assert_allclose(symmetry @ inertia_tensor @ symmetry.T, inertia_tensor, atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(symmetry), 1.0, atol=1e-12)
    # Euler's equations carry them: (R_t S, S^T Pi_t) is the solution from (R_0 S, S^T Pi_0).
    start, momentum = ScipyRotation.random(random_state=6).as_matrix(), rng.normal(size=3)
    inverse = np.linalg.inv(inertia_tensor)
    times = np.arange(6) * 0.4
    quaternion = lambda rotation: ScipyRotation.from_matrix(rotation).as_quat(scalar_first=True)  # noqa: E731
    rotations, momenta = reference_solution(quaternion(start), momentum, inverse, times)
    turned_rotations, turned_momenta = reference_solution(
        quaternion(start @ symmetries[2]), symmetries[2].T @ momentum, inverse, times
    )
    np.testing.assert_allclose(turned_rotations, rotations @ symmetries[2], atol=1e-8)
    np.testing.assert_allclose(turned_momenta, momenta @ symmetries[2], atol=1e-8)


def _constant_rate_path(count, seed=8):
    start, omega = ScipyRotation.random(random_state=seed).as_matrix(), np.array([0.1, -0.06, 0.08])
    return np.stack([start @ ScipyRotation.from_rotvec(j * omega).as_matrix() for j in range(count)])


def _window_and_symmetries(flips):
    """Encodings of a smooth path off by 0.05 rad, each turned by ``symmetries[flips[t]]``."""
    truth = _constant_rate_path(len(flips))
    symmetries = np.asarray(state_fit.inertia_symmetries(jnp.asarray(np.diag([0.3, 0.45, 0.6]))))
    noise = ScipyRotation.from_rotvec(0.05 * np.random.default_rng(1).normal(size=(len(flips), 3))).as_matrix()
    return truth @ noise, symmetries


def test_the_odd_encodings_are_turned_back_to_the_majority_and_an_agreeing_window_is_kept(x64):
    flips = np.array([0, 3, 0, 1, 2, 0])  # the middle one (index 3) turned too
    clean, symmetries = _window_and_symmetries(flips)
    agreed = state_fit.agree_by_symmetries(jnp.asarray(clean @ symmetries[flips]), jnp.asarray(symmetries))
    np.testing.assert_allclose(agreed.rotations, clean, atol=1e-12)
    np.testing.assert_allclose(agreed.turns, symmetries[flips], atol=1e-12)  # each half-turn is its own inverse
    kept = state_fit.agree_by_symmetries(jnp.asarray(clean), jnp.asarray(symmetries))
    np.testing.assert_array_equal(kept.rotations, clean)
    np.testing.assert_array_equal(kept.turns, np.broadcast_to(np.eye(3), (6, 3, 3)))
    # Three of five turned alike are the majority: the other two are turned to them.
    flips = np.array([3, 3, 3, 0, 0])
    clean, symmetries = _window_and_symmetries(flips)
    agreed = state_fit.agree_by_symmetries(jnp.asarray(clean @ symmetries[flips]), jnp.asarray(symmetries))
    np.testing.assert_allclose(agreed.rotations, clean @ symmetries[3], atol=1e-12)


def test_a_middle_encoding_far_off_any_half_turn_does_not_turn_the_others(x64):
    # The middle encoding is 2.1 rad off about an axis that is none of J's, as the nu
    # cube's worst window was; the one before it is off by a half-turn. The reference is
    # the window's medoid, so the good ones stay and the half-turned one is turned back.
    flips = np.array([0, 2, 0, 0, 0])
    clean, symmetries = _window_and_symmetries(flips)
    encodings = clean @ symmetries[flips]
    encodings[2] = encodings[2] @ ScipyRotation.from_rotvec(2.1 * np.array([0.6, 0.64, 0.48])).as_matrix()
    agreed = state_fit.agree_by_symmetries(jnp.asarray(encodings), jnp.asarray(symmetries))
    np.testing.assert_allclose(np.asarray(agreed.rotations)[[0, 1, 3, 4]], clean[[0, 1, 3, 4]], atol=1e-12)
    # The far one takes whichever of its four turns is nearest the others.
    turned = encodings[2] @ symmetries
    spread = [sum(np.trace(candidate.T @ clean[j]) for j in (0, 1, 3, 4)) for candidate in turned]
    np.testing.assert_allclose(agreed.rotations[2], turned[int(np.argmax(spread))], atol=1e-12)


def test_the_evaluation_turns_back_encodings_off_by_a_half_turn_before_its_fit(monkeypatch, x64):
    # Two of the five encodings the state is taken from are off by a half-turn about a
    # principal axis of J (J = I at initialisation: eigh's axes are the body axes), as the
    # encoder's rare gross errors are. The local fit cannot undo that; the majority does.
    start, omega = ScipyRotation.random(random_state=2).as_matrix(), np.array([0.05, -0.03, 0.06])
    path = np.stack([start @ ScipyRotation.from_rotvec(j * omega).as_matrix() for j in range(13)])
    encodings = path @ ScipyRotation.from_rotvec(0.02 * np.random.default_rng(4).normal(size=(13, 3))).as_matrix()
    encodings[7:9] = encodings[7:9] @ np.diag([-1.0, -1.0, 1.0])
    frames = render(jnp.asarray(path))
    checked = _evaluation_rollout(monkeypatch, encodings, fit_steps=10, symmetry_check=True)(frames)
    unchecked = _evaluation_rollout(monkeypatch, encodings, fit_steps=10)(frames)
    assert _worst_error(checked.predicted_rotations, path[9:]) < 1e-4
    assert _worst_error(unchecked.predicted_rotations, path[9:]) > 0.1
    # The encodings the evaluation reports are the encoder's own.
    np.testing.assert_array_equal(checked.encoded_rotations, encodings)


def test_gross_misses_near_no_half_turn_are_replaced_by_the_line_through_the_others(x64):
    # On a path of constant body rate the consensus line through three exact rotations is
    # the path itself (a closed form), so the two misses come back as the truth.
    truth = _constant_rate_path(5)
    encodings = truth.copy()
    encodings[1] = encodings[1] @ ScipyRotation.from_rotvec([2.3, 0.3, 0.0]).as_matrix()
    encodings[2] = encodings[2] @ ScipyRotation.from_rotvec([0.0, -1.2, 2.0]).as_matrix()
    replaced = state_fit.replace_by_consensus(jnp.asarray(encodings), 0.3)
    np.testing.assert_array_equal(replaced.outliers, [False, True, True, False, False])
    np.testing.assert_allclose(replaced.rotations, truth, atol=1e-12)
    # A window that agrees with itself (0.05 rad of noise), or of two frames, is kept bit for bit.
    noisy = truth @ ScipyRotation.from_rotvec(0.05 * np.random.default_rng(3).normal(size=(5, 3))).as_matrix()
    kept = state_fit.replace_by_consensus(jnp.asarray(noisy), 0.3)
    np.testing.assert_array_equal(kept.rotations, noisy)
    assert not np.any(kept.outliers)
    np.testing.assert_array_equal(
        state_fit.replace_by_consensus(jnp.asarray(encodings[:2]), 0.3).rotations, encodings[:2]
    )


def _path_with_two_misses(scale):
    """A constant-rate path of 13 frames, its encodings 0.01 rad off but frames 5 and 7, which
    are turned by ``2 scale`` rad about axes of no symmetry of J; and its rendered frames."""
    path = _constant_rate_path(13, seed=2)
    encodings = path @ ScipyRotation.from_rotvec(0.01 * np.random.default_rng(4).normal(size=(13, 3))).as_matrix()
    encodings[5] = encodings[5] @ ScipyRotation.from_rotvec(scale * np.array([1.6, 1.2, 0.0])).as_matrix()
    encodings[7] = encodings[7] @ ScipyRotation.from_rotvec(scale * np.array([0.0, 1.2, -1.6])).as_matrix()
    return path, encodings, render(jnp.asarray(path))


def test_the_evaluation_takes_its_state_from_the_encodings_that_agree(monkeypatch, x64):
    # Two of the five encodings the state is taken from are 2 rad off, about no axis of J.
    path, encodings, frames = _path_with_two_misses(1.0)
    agreed = _evaluation_rollout(monkeypatch, encodings, fit_steps=0, consensus_angle=0.3)(frames)
    averaged = _evaluation_rollout(monkeypatch, encodings, fit_steps=0)(frames)
    assert _worst_error(agreed.predicted_rotations, path[9:]) < 0.05
    assert _worst_error(averaged.predicted_rotations, path[9:]) > 0.3


def test_the_fit_keeps_whichever_start_fits_the_conditioning_pixels_best(monkeypatch, x64):
    # Two of the five encodings the state is taken from are 3 rad off, about no axis of J:
    # the line through all five starts the fit 1.2 rad off, the consensus's start near the
    # truth; two iterations bring the first 0.3 rad nearer, still far. The pixel cost of each
    # start's fit, computed here by fitting each start alone, chooses.
    path, encodings, frames = _path_with_two_misses(1.5)
    both = _evaluation_rollout(monkeypatch, encodings, fit_steps=2, starts=(0.3,))(frames)
    windows = jnp.stack(
        [jnp.asarray(encodings[4:9]), state_fit.replace_by_consensus(jnp.asarray(encodings[4:9]), 0.3).rotations]
    )

    @jax.jit
    @jax.vmap
    def alone(window):
        # The evaluation's state and fit are at frame 4, the first of the five conditioning frames.
        start = model.initial_state_from_encodings(window, jnp.eye(3), 1.0, substeps=4)
        fit = state_fit.fit_initial_state(render, frames[4:9], start, jnp.eye(3), 1.0, steps=2, substeps=4)
        return fit.cost, fit.state.q

    costs, fitted = alone(windows)
    costs = np.asarray(costs)
    assert rotation_error(fitted[0], path[4]) > 0.1  # the window's own start alone ends far off
    assert costs[0] > 1.0 and costs[1] < 1e-3 and int(both.chosen_start) == 1
    assert _worst_error(both.predicted_rotations, path[9:]) < 1e-3
    # A window that agrees with itself: its consensus is itself and stands aside, the window's
    # own start is kept, and its fit continues the true path.
    clean = path @ ScipyRotation.from_rotvec(0.03 * np.random.default_rng(6).normal(size=(13, 3))).as_matrix()
    tied = _evaluation_rollout(monkeypatch, clean, fit_steps=2, starts=(0.3, 0.5))(frames)
    assert int(tied.chosen_start) == 0
    assert _worst_error(tied.predicted_rotations, path[9:]) < 1e-3


def test_each_pair_s_line_passes_through_its_pair_and_is_the_path_where_both_are_right(x64):
    # On a constant-rate path the line through any two of its rotations is the path itself
    # (a closed form); with frames 0 and 1 grossly off, each line still passes through its
    # own pair, and exactly the lines of two right rotations are the path.
    truth = _constant_rate_path(5)
    np.testing.assert_allclose(
        state_fit.pair_lines(jnp.asarray(truth)), np.broadcast_to(truth, (10, 5, 3, 3)), atol=1e-12
    )
    encodings = truth.copy()
    encodings[0] = encodings[0] @ ScipyRotation.from_rotvec([2.3, 0.3, 0.0]).as_matrix()
    encodings[1] = encodings[1] @ ScipyRotation.from_rotvec([0.0, -1.2, 2.0]).as_matrix()
    lines = np.asarray(state_fit.pair_lines(jnp.asarray(encodings)))
    pairs = state_fit.window_pairs(5)
    assert pairs.tolist() == [[a, b] for a in range(5) for b in range(a + 1, 5)]
    for line, (a, b) in zip(lines, pairs, strict=True):
        np.testing.assert_allclose(line[[a, b]], encodings[[a, b]], atol=1e-12)
        worst = max(rotation_error(so3.rotation_to_quaternion(r), t) for r, t in zip(line, truth, strict=True))
        assert (worst < 1e-9) == (a >= 2), (a, b, worst)


def _path_with_three_misses():
    """A constant-rate path of 13 frames, its encodings 0.01 rad off but frames 4, 5 and 6 (the
    first three of the state's five), turned 1.3-2.8 rad about axes of no symmetry of J; and its
    rendered frames. The uniform cube's worst validation window was of this kind."""
    path = _constant_rate_path(13, seed=2)
    encodings = path @ ScipyRotation.from_rotvec(0.01 * np.random.default_rng(5).normal(size=(13, 3))).as_matrix()
    for frame, turn in ((4, [1.3, 0.4, 0.0]), (5, [0.0, 2.8, 0.5]), (6, [0.6, -0.5, 1.0])):
        encodings[frame] = encodings[frame] @ ScipyRotation.from_rotvec(turn).as_matrix()
    return path, encodings, render(jnp.asarray(path))


def test_a_pair_start_recovers_a_window_with_most_of_its_encodings_off(monkeypatch, x64):
    # Three of the five are off: no line has more than two of them as inliers, so the
    # consensus has nothing to agree on, and two iterations from either start leave the
    # rollout 1.5 rad off (the blob renderer's basin is wide: six would bring it in). The
    # line through the two right encodings draws the conditioning frames best unfitted, and
    # its fit is kept (start 2: after the window's own and the consensus).
    path, encodings, frames = _path_with_three_misses()
    without = _evaluation_rollout(monkeypatch, encodings, fit_steps=2, starts=(0.3,))(frames)
    assert _worst_error(without.predicted_rotations, path[9:]) > 1.0
    paired = _evaluation_rollout(monkeypatch, encodings, fit_steps=2, starts=(0.3,), pair_starts=1)(frames)
    assert int(paired.chosen_start) == 2
    assert _worst_error(paired.predicted_rotations, path[9:]) < 1e-3
    # A window that agrees with itself keeps its own start's fit unless a pair's fits better,
    # and either way continues the true path.
    clean = path @ ScipyRotation.from_rotvec(0.03 * np.random.default_rng(6).normal(size=(13, 3))).as_matrix()
    agreeing = _evaluation_rollout(monkeypatch, clean, fit_steps=2, starts=(0.3,), pair_starts=2)(frames)
    assert _worst_error(agreeing.predicted_rotations, path[9:]) < 1e-3


def test_the_pair_starts_rules_are_named():
    for bad in (-1, 1.0, True, "1"):
        with pytest.raises(ValueError, match="initial_state_pair_starts must be a non-negative integer"):
            model.ModelSpec(initial_state_fit_steps=5, initial_state_frames=5, initial_state_pair_starts=bad)
    with pytest.raises(ValueError, match="initial_state_pair_starts=1 needs initial_state_fit_steps > 0"):
        model.ModelSpec(initial_state_frames=5, initial_state_pair_starts=1)
    with pytest.raises(ValueError, match="initial_state_pair_starts=1 needs initial_state_frames >= 3, got 2"):
        model.ModelSpec(initial_state_fit_steps=5, initial_state_pair_starts=1)
    with pytest.raises(ValueError, match="initial_state_pair_starts=4 exceeds the 3 pairs of a window of"):
        model.ModelSpec(initial_state_fit_steps=5, initial_state_frames=3, initial_state_pair_starts=4)
    with pytest.raises(ValueError, match="initial_state_fit_steps=5 needs dynamics='lie_poisson'"):
        model.ModelSpec(dynamics="lstm", initial_state_fit_steps=5, initial_state_frames=5, initial_state_pair_starts=1)


def test_the_consensus_starts_rules_are_named():
    for bad in ((0.0,), (3.2,), (True,), "0.3", (0.3, "0.5")):
        with pytest.raises(ValueError, match=r"initial_state_consensus_starts must be angles in \(0, pi\) radians"):
            model.ModelSpec(initial_state_fit_steps=5, initial_state_consensus_starts=bad)
    with pytest.raises(ValueError, match=r"initial_state_consensus_starts=\(0.3,\) needs initial_state_fit_steps > 0"):
        model.ModelSpec(initial_state_consensus_starts=(0.3,))


def test_the_consensus_angle_s_rules_are_named():
    for bad in (-0.1, 3.2, True, "0.3"):
        with pytest.raises(ValueError, match=r"initial_state_consensus_angle must be an angle in \[0, pi\) radians"):
            model.ModelSpec(initial_state_consensus_angle=bad)
    with pytest.raises(ValueError, match="initial_state_consensus_angle=0.3 needs dynamics='lie_poisson'"):
        model.ModelSpec(dynamics="lstm", initial_state_consensus_angle=0.3)


def test_the_symmetry_check_s_rules_are_named():
    with pytest.raises(ValueError, match="initial_state_symmetry_check must be True or False, got 1"):
        model.ModelSpec(initial_state_symmetry_check=1)
    with pytest.raises(ValueError, match="initial_state_symmetry_check=True needs dynamics='lie_poisson'"):
        model.ModelSpec(dynamics="neural_ode", initial_state_symmetry_check=True)


def test_rigid_body_windows_through_the_pixels_recover_an_euler_top_from_noisy_encodings():
    # Two trajectories of 13 frames from scipy's float64 solution, cut into windows of 6
    # (starts 0, 6 and 7: the last ends at the end); encodings 0.05 rad off the truth.
    assert decoder_refit.window_starts(13, 6) == [0, 6, 7]
    assert decoder_refit.window_starts(12, 6) == [0, 6] and decoder_refit.window_starts(4, 6) == [0]
    rng = np.random.default_rng(5)
    truth = []
    for seed, pi0 in ((8, [0.02, -0.03, 0.05]), (9, [-0.04, 0.01, 0.03])):
        q0 = ScipyRotation.random(random_state=seed).as_quat(scalar_first=True)
        truth.append(reference_solution(q0, np.asarray(pi0), INVERSE_INERTIA, np.arange(13.0))[0])
    truth = np.asarray(truth)
    noise = ScipyRotation.from_rotvec(rng.normal(size=(26, 3)) * 0.05 / np.sqrt(3)).as_matrix().reshape(2, 13, 3, 3)
    encodings = truth @ noise
    peak = float(jnp.max(render(jnp.asarray(truth.reshape(-1, 3, 3)))))
    frames = np.round(np.asarray(render(jnp.asarray(truth.reshape(-1, 3, 3)))) / peak * 255).astype(np.uint8)

    def scaled(rotations):
        return render(rotations) / peak

    labels, figures = decoder_refit.rigid_window_labels(
        scaled, encodings, frames.reshape(2, 13, 16, 16, 3), np.linalg.inv(INVERSE_INERTIA),
        window=6, stride=2, fit_steps=4, substeps=8, chunk=4,
    )  # fmt: skip
    error = np.asarray(so3.rotation_angle(jnp.asarray(np.swapaxes(labels, -1, -2) @ truth)))
    before = np.asarray(so3.rotation_angle(jnp.asarray(np.swapaxes(encodings, -1, -2) @ truth)))
    assert figures["windows"] == 6 and figures["cost_after"] < figures["cost_before"] and figures["kept"] == 0
    assert before.mean() > 0.03 and error.max() < 3e-3  # the 8-bit frames limit it, not the fit
    # Each label window is one rigid-body path: its increments obey the same J as the truth's.
    np.testing.assert_allclose(labels[:, 7:], truth[:, 7:], atol=1e-2)
    # A window whose path ends further from its encodings than max_angle keeps them: the
    # fitted paths are 0.04-0.05 rad from these encodings on median, so at 0.02 all are.
    moved = np.asarray(so3.rotation_angle(jnp.asarray(np.swapaxes(encodings, -1, -2) @ labels)))
    kept_labels, kept_figures = decoder_refit.rigid_window_labels(
        scaled, encodings, frames.reshape(2, 13, 16, 16, 3), np.linalg.inv(INVERSE_INERTIA),
        window=6, stride=2, fit_steps=4, substeps=8, chunk=4, max_angle=0.02,
    )  # fmt: skip
    assert np.median(moved) > 0.03 and kept_figures["kept"] == 6  # the padded block's copies not counted
    np.testing.assert_array_equal(kept_labels, encodings.astype(np.float32))
    # Six windows in blocks of 4: the last block, padded with copies, gives what one block does.
    whole, whole_figures = decoder_refit.rigid_window_labels(
        scaled, encodings, frames.reshape(2, 13, 16, 16, 3), np.linalg.inv(INVERSE_INERTIA),
        window=6, stride=2, fit_steps=4, substeps=8, chunk=6,
    )  # fmt: skip
    np.testing.assert_allclose(whole, labels, atol=1e-5)
    assert whole_figures["cost_before"] == pytest.approx(figures["cost_before"], rel=1e-5)
    assert whole_figures["cost_after"] == pytest.approx(figures["cost_after"], rel=1e-4)


def test_a_window_that_turns_further_than_a_half_turn_still_recovers_a_fast_top():
    # 0.6 rad a frame, a window of 13 frames: 7.2 rad, so frames of one window can be
    # nearer a half-turn of each other than themselves. Only the five frames the start comes
    # from are turned to agree; a whole window turned by its medoid broke the start.
    rng = np.random.default_rng(6)
    q0 = ScipyRotation.random(random_state=12).as_quat(scalar_first=True)
    pi0 = np.linalg.solve(INVERSE_INERTIA, 0.6 * np.array([0.48, -0.6, 0.64]))
    truth = reference_solution(q0, pi0, INVERSE_INERTIA, np.arange(13.0))[0][None]
    turns = np.asarray(so3.rotation_angle(jnp.asarray(np.swapaxes(truth[0, :1], -1, -2) @ truth[0])))
    assert turns.max() > 2.5  # the window's ends are far from its middle
    noise = ScipyRotation.from_rotvec(rng.normal(size=(13, 3)) * 0.05 / np.sqrt(3)).as_matrix()[None]
    frames_float = np.asarray(render(jnp.asarray(truth[0])))
    peak = float(frames_float.max())
    frames = np.round(frames_float / peak * 255).astype(np.uint8)[None]
    labels, figures = decoder_refit.rigid_window_labels(
        lambda rotations: render(rotations) / peak, truth @ noise, frames, np.linalg.inv(INVERSE_INERTIA),
        window=13, stride=2, fit_steps=4, substeps=8,
    )  # fmt: skip
    error = np.asarray(so3.rotation_angle(jnp.asarray(np.swapaxes(labels, -1, -2) @ truth)))
    assert figures["windows"] == 1 and error.max() < 5e-3


@pytest.fixture(scope="module")
def fast_tops():
    """Four Euler tops, 48 frames at 0.3 rad a frame (scipy's float64 integration), their
    uint8 frames, encodings 0.1 rad off each frame, and the render scaled to the frames."""
    rng = np.random.default_rng(6)
    truth, states = [], []
    for seed in range(4):
        q0 = ScipyRotation.random(random_state=20 + seed).as_quat(scalar_first=True)
        direction = rng.normal(size=3)
        pi0 = np.linalg.solve(INVERSE_INERTIA, 0.3 * direction / np.linalg.norm(direction))
        truth.append(reference_solution(q0, pi0, INVERSE_INERTIA, np.arange(48.0))[0])
        states.append((q0, pi0))
    truth = np.asarray(truth)
    noise = ScipyRotation.from_rotvec(rng.normal(size=(4 * 48, 3)) * 0.1 / np.sqrt(3)).as_matrix()
    frames_float = np.asarray(render(jnp.asarray(truth.reshape(-1, 3, 3))))
    peak = float(frames_float.max())
    frames = np.round(frames_float / peak * 255).astype(np.uint8).reshape(4, 48, 16, 16, 3)
    encodings = truth @ noise.reshape(4, 48, 3, 3)
    return {
        "truth": truth, "states": states, "frames": frames, "encodings": encodings,
        "render": lambda rotations: render(rotations) / peak,
    }  # fmt: skip


def _worst_angles(labels, truth):
    return np.asarray(so3.rotation_angle(jnp.asarray(np.swapaxes(labels, -1, -2) @ truth))).max(axis=1)


def test_a_whole_trajectory_window_started_from_the_fit_through_its_encodings_recovers_every_top(fast_tops):
    # Windows of 48 frames at 0.3 rad a frame, encodings 0.1 rad off: the five middle
    # encodings' rate, carried 24 frames to a window's ends, leaves the pixel fit's basin
    # for one of the four tops; the rigid-body rollout through all 48 encodings does not.
    truth, frames, encodings = fast_tops["truth"], fast_tops["frames"], fast_tops["encodings"]
    inertia_tensor = np.linalg.inv(INVERSE_INERTIA)

    def labelled(start, starts=None):
        labels, figures = decoder_refit.rigid_window_labels(
            fast_tops["render"], encodings, frames, inertia_tensor,
            window=48, stride=4, fit_steps=4, substeps=8, start=start, starts=starts,
        )  # fmt: skip
        assert figures["windows"] == 4
        return labels

    def worst(labels):
        return _worst_angles(labels, truth)

    middle, whole = worst(labelled("middle")), labelled("trajectory")
    assert np.sum(middle > 0.3) == 1 and np.sum(middle < 2e-3) == 3
    assert worst(whole).max() < 2e-3
    # A later round reuses the rollouts through the same encodings: the same labels.
    starts = decoder_refit.trajectory_starts(encodings, inertia_tensor, window=48)
    np.testing.assert_array_equal(labelled("trajectory", starts), whole)
    with pytest.raises(ValueError, match="starts hold 3 windows' states, the windows are 4"):
        labelled("trajectory", jax.tree.map(lambda leaf: leaf[:3], starts))


def test_windows_started_from_rigid_body_labels_retrace_them_and_recover_every_top(fast_tops, monkeypatch):
    # A label stage's rigid-body fit through noisy poses: each top's path from a state
    # 0.02 rad and 1 % of the rate off the truth (scipy, float64), 0.13-0.16 rad off it at
    # worst over 48 frames. The line through the five middle labels is up to 0.28 rad off
    # their path at a window's ends at these speeds; the fit to every fourth label is not.
    # Windows whose labels disagree with their encodings start from the encodings instead.
    truth, frames, encodings = fast_tops["truth"], fast_tops["frames"], fast_tops["encodings"]
    inertia_tensor = np.linalg.inv(INVERSE_INERTIA)
    rng = np.random.default_rng(7)
    labels = []
    for q0, pi0 in fast_tops["states"]:
        axis = rng.normal(size=3)
        turn = ScipyRotation.from_rotvec(0.02 * axis / np.linalg.norm(axis))
        moved = (ScipyRotation.from_quat(q0, scalar_first=True) * turn).as_quat(scalar_first=True)
        labels.append(reference_solution(moved, 1.01 * pi0, INVERSE_INERTIA, np.arange(48.0))[0])
    labels = np.asarray(labels)
    assert _worst_angles(labels, truth).min() > 0.1

    starts, through_encodings = decoder_refit.label_starts(labels, encodings, inertia_tensor, window=48, substeps=8)
    # The labels are on median 0.11-0.13 rad from encodings 0.1 rad off the truth: an
    # encoder's noise, not labels astray.
    assert through_encodings == 0
    paths = jax.vmap(
        lambda q, pi: dynamics.rollout(q, pi, jnp.asarray(INVERSE_INERTIA, jnp.float32), 1.0, 47, substeps=8)
    )(starts.q, starts.pi)
    assert _worst_angles(np.asarray(so3.quaternion_to_rotation(paths.q)), labels).max() < 1e-4

    fitted, figures = decoder_refit.rigid_window_labels(
        fast_tops["render"], encodings, frames, inertia_tensor,
        window=48, stride=4, fit_steps=4, substeps=8, start="labels", starts=starts,
    )  # fmt: skip
    assert figures["windows"] == 4 and figures["kept"] == 0
    assert _worst_angles(fitted, truth).max() < 2e-3

    # Labels astray (the second trajectory's turned 0.5 rad) and labels of the first three
    # trajectories only: the second and the fourth start from the rollout through their
    # encodings (`trajectory_starts`' fit, tested above; here a stand-in that records).
    asked = []

    def through(windows, inertia, *, frame_dt, show_progress):
        asked.append(np.asarray(windows))
        return dynamics.RigidBodyState(q=jnp.ones((len(windows), 4)), pi=jnp.zeros((len(windows), 3)))

    monkeypatch.setattr(decoder_refit, "_rollout_starts", through)
    astray = labels[:3].copy()
    astray[1] = astray[1] @ ScipyRotation.from_rotvec([0.5, 0.0, 0.0]).as_matrix()
    mixed, through_encodings = decoder_refit.label_starts(astray, encodings, inertia_tensor, window=48, substeps=8)
    assert through_encodings == 2
    (windows,) = asked
    np.testing.assert_array_equal(windows, encodings[[1, 3]].astype(np.float32))
    mixed_q, mixed_pi = np.asarray(mixed.q), np.asarray(mixed.pi)
    np.testing.assert_array_equal(mixed_q[[1, 3]], np.ones((2, 4)))
    np.testing.assert_array_equal(mixed_q[[0, 2]], np.asarray(starts.q)[[0, 2]])
    np.testing.assert_array_equal(mixed_pi[[0, 2]], np.asarray(starts.pi)[[0, 2]])
    with pytest.raises(ValueError, match=r"labels \(4, 40, 3, 3\) must be \(L, T, 3, 3\) for L <= N"):
        decoder_refit.label_starts(labels[:, :40], encodings, inertia_tensor, window=48)
    with pytest.raises(ValueError, match="start 'labels' needs the windows' states"):
        decoder_refit.rigid_window_labels(
            fast_tops["render"], encodings, frames, inertia_tensor, window=48, stride=4, fit_steps=1, start="labels"
        )
