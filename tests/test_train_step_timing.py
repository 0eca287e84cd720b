"""experiments.train_step_timing: the steps the benchmarks time are the ones training builds."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.configs import pose
from experiments.train_step_timing import CONV_LAYERS, CompiledAmortiseStep, CompiledTrainStep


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


@pytest.mark.parametrize("layer", CONV_LAYERS, ids=lambda layer: layer.name)
def test_each_timed_layer_is_the_networks_convolution_with_the_xla_gradients(layer):
    from experiments import train_step_timing
    from so3jax import layers, networks

    network = networks.Encoder() if layer.name.startswith("Encoder") else networks.Decoder()
    inputs = jnp.zeros((2, 28, 28, 3)) if layer.name.startswith("Encoder") else jnp.zeros((2, 6))
    shapes = jax.eval_shape(lambda: network.init(jax.random.key(0), inputs, train=True))["params"]
    block, conv = layer.name.split("/")[1:]
    assert shapes[block][conv]["kernel"].shape == (3, 3, layer.cin, layer.cout)

    timed = train_step_timing.JaxConvLayer(layer, images=2, impl="matmul_vjp", seed=0)
    convs = train_step_timing._ENCODER_CONVS + train_step_timing._MIRROR_CONVS
    out_side = convs[CONV_LAYERS.index(layer)][2]
    assert timed.dy.shape == (2, out_side, out_side, layer.cout)
    paper = layer.worker_request()  # the paper's layer maps its input to the same output side
    assert paper["side"] + (2 if paper["transposed"] else -2) == out_side

    op = layers.upsample_conv2d if layer.upsample else layers.conv2d
    plain = lambda x, k, b: op(x, k, b, padding=layer.padding, impl="xla")  # noqa: E731
    _, vjp = jax.vjp(plain, timed.x, timed.kernel, timed.bias)
    expected = vjp(timed.dy) if layer.input_grad else vjp(timed.dy)[1:]
    got = timed.backward(timed.x, timed.kernel, timed.bias, timed.dy)
    assert len(got) == len(expected) == (3 if layer.input_grad else 2)
    for g, e in zip(got, expected, strict=True):
        np.testing.assert_allclose(np.asarray(g), np.asarray(e), rtol=1e-4, atol=1e-4 * float(np.abs(e).max()))
    np.testing.assert_allclose(
        np.asarray(timed.forward(timed.x, timed.kernel, timed.bias)),
        np.asarray(plain(timed.x, timed.kernel, timed.bias)), rtol=1e-4, atol=1e-4,
    )  # fmt: skip
