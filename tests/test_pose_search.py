"""so3jax.pose_search: template scoring, the Viterbi path, and the E-step on a known pose set."""

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np

from so3jax import pose_search, splats


def test_template_costs_are_pixel_mses():
    rng = np.random.default_rng(0)
    frames, templates = rng.uniform(size=(5, 12)), rng.uniform(size=(7, 12))
    expected = ((frames[:, None, :] - templates[None, :, :]) ** 2).mean(axis=-1)
    got = pose_search.template_costs(jnp.asarray(frames, jnp.float32), jnp.asarray(templates, jnp.float32))
    np.testing.assert_allclose(got, expected, atol=1e-6)


def _brute_force_path(costs, neighbours, transition):
    best, best_cost = None, np.inf
    steps, states = costs.shape
    for path in itertools.product(range(states), repeat=steps):
        total = costs[0, path[0]]
        for t in range(1, steps):
            allowed = list(neighbours[path[t]])
            if path[t - 1] not in allowed:
                total = np.inf
                break
            total += costs[t, path[t]] + transition[path[t], allowed.index(path[t - 1])]
        if total < best_cost:
            best, best_cost = path, total
    return np.asarray(best), best_cost


def test_viterbi_path_is_the_brute_force_minimum():
    rng = np.random.default_rng(1)
    for trial in range(5):
        states, steps, k = 5, 4, 3
        costs = rng.uniform(size=(steps, states))
        # Each state's allowed predecessors: itself and two others, with random costs.
        neighbours = np.stack(
            [np.r_[s, rng.choice([x for x in range(states) if x != s], k - 1, replace=False)] for s in range(states)]
        )
        transition = np.c_[np.zeros(states), rng.uniform(0, 0.5, size=(states, k - 1))]
        expected, expected_cost = _brute_force_path(costs, neighbours, transition)
        got = np.asarray(pose_search.viterbi_path(jnp.asarray(costs), jnp.asarray(neighbours), jnp.asarray(transition)))
        got_cost = costs[np.arange(steps), got].sum() + sum(
            transition[got[t], list(neighbours[got[t]]).index(got[t - 1])] for t in range(1, steps)
        )
        assert np.isclose(got_cost, expected_cost), (trial, got, expected)


def test_the_e_step_recovers_a_known_pose_set():
    # Frames rendered from a splat body at a smooth walk over the grid's own points: the
    # E-step with that body must return exactly those points (single frames of a
    # symmetric-looking body are ambiguous; the path is not).
    spec = pose_search.SearchSpec(grid_size=512, num_neighbours=8, num_splats=16, smoothness_weight=0.5)
    camera = splats.Camera(distance=3.6)
    search = pose_search.PoseSearch(spec, camera, image_size=16)
    body = splats.init_splat_body(16, key=jax.random.key(3), size=0.2)
    rng = np.random.default_rng(2)
    walks = []
    for _ in range(2):
        walk = [int(rng.integers(512))]
        for _ in range(9):
            walk.append(int(search.grid.neighbours[walk[-1], rng.integers(1, 4)]))
        walks.append(walk)
    walks = np.asarray(walks)
    frames = splats.render_many(body, search.grid_rotations[walks.reshape(-1)], camera, 16).reshape(2, 10, 16, 16, 3)
    np.testing.assert_array_equal(np.asarray(search.assign(body, frames)), walks)


def test_restarts_go_on_from_the_start_that_fits_the_pixels_best(monkeypatch):
    # Scores rigged so that one start wins: the result must be that start's own run,
    # which is the single-start search from the same derived key.
    spec = pose_search.SearchSpec(grid_size=64, num_neighbours=4, num_splats=4, rounds=3, restarts=2, restart_rounds=1)
    camera = splats.Camera(distance=3.6)
    frames = np.random.default_rng(0).uniform(size=(1, 4, 8, 8, 3)).astype(np.float32)
    key = jax.random.key(0)
    single = dataclasses.replace(spec, restarts=1)
    for scores, winner in (([1.0, 0.5], 1), ([0.5, 1.0], 0)):
        rigged = iter(scores)
        monkeypatch.setattr(pose_search, "assignment_mse", lambda *args, rigged=rigged: next(rigged))
        chosen = pose_search.discover_poses(frames, camera, spec, key=key, show_progress=False)
        alone = pose_search.discover_poses(
            frames, camera, single, key=jax.random.fold_in(key, winner), show_progress=False
        )
        np.testing.assert_allclose(chosen.body.means, alone.body.means, atol=1e-6)
        assert chosen.fit_mse.shape == (3,)
