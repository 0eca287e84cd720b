"""experiments.train_step_timing: the steps the benchmarks time are the ones training builds."""

import jax
import numpy as np

from experiments.configs import pose
from experiments.train_step_timing import CompiledAmortiseStep, CompiledTrainStep


def _host(tree):
    return jax.tree.map(lambda leaf: np.array(leaf, copy=True), jax.device_get(tree))


def test_the_pose_config_step_holds_the_encoder_and_j_and_trains_the_decoder():
    config = pose.get_config()
    # The fewest frames the initial state and one prediction need, after the encoder's
    # leading context frames.
    frames = config.model.initial_state_frames + 1 + config.model.encoder_context - 1
    windows = np.random.default_rng(0).uniform(size=(2, frames, 28, 28, 3)).astype(np.float32)
    timed = CompiledTrainStep.from_config(config, jax.numpy.asarray(windows))
    assert timed.recipe.hold_encoder and timed.recipe.hold_dynamics
    assert (timed.spec.frame_dt, timed.spec.rk4_substeps) == (1.0, 4)  # time in frames, four RK4 substeps
    before = _host(timed.state.params)  # the step donates its state
    for _ in range(2):  # the first step is in the warm-up: check a second, too
        timed.step()
    after = _host(timed.state.params)
    same = lambda a, b: all(jax.tree.leaves(jax.tree.map(np.array_equal, a, b)))  # noqa: E731
    assert same(before["encoder"], after["encoder"])
    assert same(before["inertia"], after["inertia"])
    moved = jax.tree.map(lambda a, b: np.abs(a - b).max(), before["decoder"], after["decoder"])
    assert max(jax.tree.leaves(moved)) > 0


def test_the_timed_encoder_phase_moves_the_encoder_alone():
    # The joint step (both networks) is make_amortise_step's, tested in tests/test_pose_init.py.
    config = pose.get_config()
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(12, 28, 28, 3), dtype=np.uint8)
    targets = np.linalg.qr(rng.normal(size=(12, 3, 3)))[0].astype(np.float32)
    targets *= np.sign(np.linalg.det(targets))[:, None, None]
    timed = CompiledAmortiseStep(config, frames, targets, encoder_only=True)
    before = _host(timed.params)
    assert set(timed.step()) == {"rotation_loss_rad"}
    moved = {name: max(jax.tree.leaves(jax.tree.map(lambda a, b: np.abs(a - b).max(), before[name],
                                                     _host(timed.params[name]))))
             for name in ("encoder", "decoder")}  # fmt: skip
    assert moved["encoder"] > 0 and moved["decoder"] == 0, moved
