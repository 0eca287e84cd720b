"""so3jax.baselines: the LSTM and Neural ODE on the 6-d latent, against hand references."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation as ScipyRotation

from so3jax import baselines


def _latents(count, seed):
    rotations = jnp.asarray(ScipyRotation.random(count, random_state=seed).as_matrix(), jnp.float32)
    return baselines.latent_from_rotation(rotations)


def test_parameter_counts_match_the_architecture():
    lstm = baselines.init_lstm(key=jax.random.key(0))
    # Flax's LSTM cell: input kernels without bias, hidden kernels with bias, 4 gates.
    per_layer = [4 * (fan_in * 50 + 50 * 50 + 50) for fan_in in (6, 50, 50)]
    assert baselines.parameter_count(lstm) == sum(per_layer) + 50 * 6 + 6
    node = baselines.init_neural_ode(key=jax.random.key(0))
    assert baselines.parameter_count(node) == (6 * 50 + 50) + (50 * 50 + 50) + (50 * 6 + 6) == 3206


def test_projected_latent_is_two_orthonormal_columns_and_idempotent():
    free = jax.random.normal(jax.random.key(1), (50, 6))
    projected = baselines.project_latent(free)
    u, v = np.asarray(projected[:, :3]), np.asarray(projected[:, 3:])
    np.testing.assert_allclose(np.linalg.norm(u, axis=-1), 1.0, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(v, axis=-1), 1.0, atol=1e-6)
    np.testing.assert_allclose(np.sum(u * v, axis=-1), 0.0, atol=1e-6)
    np.testing.assert_allclose(baselines.project_latent(projected), projected, atol=1e-6)
    # u keeps its direction (Gram-Schmidt normalises the first vector only).
    np.testing.assert_allclose(u, free[:, :3] / np.linalg.norm(free[:, :3], axis=-1, keepdims=True), atol=1e-6)


def test_lstm_rollout_is_teacher_forcing_on_its_own_projected_predictions():
    params = baselines.init_lstm(key=jax.random.key(2))
    conditioning = _latents(9, seed=3)
    rolled = np.asarray(baselines.lstm_rollout(params, conditioning, 5))
    assert rolled.shape == (5, 6)
    # Feeding the conditioning and then each projected prediction, teacher-forced, must
    # reproduce the recursive rollout step by step.
    inputs = np.asarray(conditioning)
    for step in range(5):
        forced = np.asarray(baselines.lstm_teacher_forced(params, jnp.asarray(inputs)))
        np.testing.assert_allclose(forced[-1], rolled[step], atol=1e-5)
        inputs = np.concatenate([inputs, np.asarray(baselines.project_latent(rolled[step]))[None]])


def test_lstm_prediction_depends_only_on_the_past():
    params = baselines.init_lstm(key=jax.random.key(4))
    latents = _latents(8, seed=5)
    changed = latents.at[5].set(_latents(1, seed=6)[0])
    before, after = baselines.lstm_teacher_forced(params, latents), baselines.lstm_teacher_forced(params, changed)
    np.testing.assert_array_equal(before[:5], after[:5])  # outputs 0..4 read inputs 0..4 only
    assert not np.allclose(before[5:], after[5:])


def _numpy_field(params):
    layers = [params[f"Dense_{i}"] for i in range(3)]

    def elu(x):
        return np.where(x > 0, x, np.expm1(x))

    def field(z):
        x = elu(z @ np.asarray(layers[0]["kernel"], np.float64) + np.asarray(layers[0]["bias"], np.float64))
        x = elu(x @ np.asarray(layers[1]["kernel"], np.float64) + np.asarray(layers[1]["bias"], np.float64))
        return x @ np.asarray(layers[2]["kernel"], np.float64) + np.asarray(layers[2]["bias"], np.float64)

    return field


def test_neural_ode_rollout_is_rk4_one_step_a_frame_and_converges_to_the_ode(x64):
    params = jax.tree.map(lambda p: 0.3 * p, baselines.init_neural_ode(key=jax.random.key(7)))
    params = jax.tree.map(lambda p: jnp.asarray(p, jnp.float64), params)
    z0 = np.asarray(_latents(1, seed=8)[0], np.float64)
    rolled = np.asarray(baselines.neural_ode_rollout(params, jnp.asarray(z0), 6))
    f = _numpy_field(params)
    z, expected = z0, [z0]
    for _ in range(6):  # the classical RK4 tableau, by hand
        k1 = f(z)
        k2 = f(z + 0.5 * k1)
        k3 = f(z + 0.5 * k2)
        k4 = f(z + k3)
        z = z + (k1 + 2 * k2 + 2 * k3 + k4) / 6
        expected.append(z)
    np.testing.assert_allclose(rolled, np.stack(expected), rtol=1e-10, atol=1e-12)
    exact = solve_ivp(lambda t, y: f(y), (0, 6), z0, t_eval=np.arange(7.0), rtol=1e-12, atol=1e-12, method="DOP853")
    assert np.max(np.abs(rolled - exact.y.T)) < 1e-2  # RK4 at step 1 on a slow field


@pytest.mark.parametrize("num_steps", [1, 3])
def test_rollout_lengths(num_steps):
    lstm = baselines.init_lstm(key=jax.random.key(0))
    node = baselines.init_neural_ode(key=jax.random.key(0))
    assert baselines.lstm_rollout(lstm, _latents(2, 0), num_steps).shape == (num_steps, 6)
    assert baselines.neural_ode_rollout(node, _latents(1, 0)[0], num_steps).shape == (num_steps + 1, 6)
