"""Tests for so3jax.layers: every implementation equals the plain XLA / Flax reference."""

import functools

import flax.linen as nn
import hypothesis.extra.numpy as hnp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax import lax
from jax.test_util import check_grads

from so3jax import layers

CONV_IMPLS = ["xla", "matmul_vjp"]
PADDINGS = ["VALID", "SAME", "FULL"]
# (batch, height, width, in_channels, out_channels): batch 1 with one channel; odd sizes.
# Few shapes on purpose: every new shape costs ~50 ms of XLA compilation per eager op.
# The backward has four layouts by kernel size and channel counts (layers._kernel_grad,
# layers._dy_patches_gradients): a 3x3 kernel with more than four output channels (one
# convolution), few input channels, few output channels (both gradients from the patches
# of dy); each is here (the fourth, neither side few with a 2x2 kernel, is in
# UPSAMPLE_SHAPES).
SHAPES = [(1, 5, 5, 1, 1), (2, 13, 27, 3, 4), (2, 7, 6, 6, 2), (1, 6, 5, 6, 5)]


def _normal(seed, shape, dtype=jnp.float32):
    # numpy draws: jax.random would compile a PRNG program per new shape, which is most of
    # a test's time on 2 cores.
    return jnp.asarray(np.random.default_rng(seed).standard_normal(shape), dtype)


def _conv_inputs(shape, dtype, seed=0):
    n, h, w, cin, cout = shape
    return (
        _normal(seed, (n, h, w, cin), dtype),
        _normal(seed + 1, (3, 3, cin, cout), dtype),
        _normal(seed + 2, (cout,), dtype),
    )


def _conv_vjp(impl, padding, x, kernel, bias):
    """Forward output and the (x, kernel, bias) cotangents for a random output cotangent."""
    y, vjp = jax.vjp(lambda *a: layers.conv2d(*a, padding=padding, impl=impl), x, kernel, bias)
    dy = _normal(9, y.shape, y.dtype)
    return (y, *vjp(dy))


def _reference_conv(x, kernel, bias, padding):
    # Independent of layers._PAD: lax's own SAME, and FULL spelled as lax.conv_transpose.
    dn = ("NHWC", "HWIO", "NHWC")
    if padding == "FULL":
        return lax.conv_transpose(x, kernel, (1, 1), "VALID", dimension_numbers=dn) + bias
    return lax.conv_general_dilated(x, kernel, (1, 1), padding, dimension_numbers=dn) + bias


def _reference_conv_vjp(padding, x, kernel, bias):
    y, vjp = jax.vjp(lambda *a: _reference_conv(*a, padding), x, kernel, bias)
    return (y, *vjp(_normal(9, y.shape, y.dtype)))


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("padding", PADDINGS)
def test_conv2d_and_its_gradients_equal_the_xla_reference_in_float64(padding, shape):
    with jax.enable_x64(True):
        args = _conv_inputs(shape, jnp.float64)
        want = _reference_conv_vjp(padding, *args)
        y_ref = want[0]
        expected_hw = {"VALID": -2, "SAME": 0, "FULL": 2}[padding] + np.array(shape[1:3])
        assert y_ref.shape == (shape[0], *expected_hw, shape[4])
        for impl in CONV_IMPLS:
            got = _conv_vjp(impl, padding, *args)
            for name, g, w in zip(["y", "dx", "dkernel", "dbias"], got, want, strict=True):
                assert g.dtype == jnp.float64 and g.shape == w.shape, (impl, name)
                np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-12, err_msg=f"{impl} {name}")


@pytest.mark.parametrize(
    "shape, paddings",
    [((2, 10, 9, 16, 8), PADDINGS), ((2, 26, 26, 16, 3), ["FULL"])],  # the second: the decoder's last layer
)
def test_conv2d_and_its_gradients_equal_the_xla_reference_in_float32(shape, paddings):
    args = _conv_inputs(shape, jnp.float32)
    for padding in paddings:
        want = _conv_vjp("xla", padding, *args)
        for impl in CONV_IMPLS[1:]:
            got = _conv_vjp(impl, padding, *args)
            for name, g, w in zip(["y", "dx", "dkernel", "dbias"], got, want, strict=True):
                assert g.dtype == jnp.float32, (impl, name)
                scale = float(jnp.max(jnp.abs(w)))
                np.testing.assert_allclose(g, w, rtol=1e-4, atol=1e-5 * scale, err_msg=f"{padding} {impl} {name}")


@pytest.mark.parametrize("impl", CONV_IMPLS[1:])
def test_conv2d_gradients_match_finite_differences(impl):
    with jax.enable_x64(True):
        args = _conv_inputs((1, 5, 4, 2, 3), jnp.float64, seed=3)
        for padding in PADDINGS:
            # Second order at one padding: the custom backward must itself be differentiable.
            order = 2 if padding == "SAME" else 1
            conv = functools.partial(layers.conv2d, padding=padding, impl=impl)
            check_grads(conv, args, order=order, modes=["rev"])


def test_conv2d_without_bias():
    x, kernel, bias = _conv_inputs((1, 6, 6, 2, 3), jnp.float32)
    np.testing.assert_allclose(layers.conv2d(x, kernel) + bias, layers.conv2d(x, kernel, bias), rtol=1e-6)


@pytest.mark.parametrize("conv", [layers.conv2d, layers.upsample_conv2d], ids=["conv2d", "upsample_conv2d"])
def test_convolutions_reject_bad_arguments(conv):
    x, kernel, bias = _conv_inputs((1, 6, 6, 2, 3), jnp.float32)
    with pytest.raises(ValueError, match="padding"):
        conv(x, kernel, bias, padding="CIRCULAR")
    with pytest.raises(ValueError, match="impl"):
        conv(x, kernel, bias, impl="cudnn")
    with pytest.raises(ValueError, match=f"{conv.__name__} takes 3x3"):
        conv(x, jnp.zeros((5, 5, 2, 3)), bias)


@pytest.mark.parametrize("impl", CONV_IMPLS[1:])
def test_conv2d_under_jit_and_vmap(impl):
    # A vmap over stacked batches and stacked kernels (e.g. an ensemble) of the gradient
    # must equal a Python loop over them.
    xs = _normal(0, (3, 2, 9, 10, 2))
    kernels = _normal(1, (3, 3, 3, 2, 4))
    bias = jnp.arange(4.0)

    def loss(x, kernel):
        return jnp.sum(jnp.tanh(layers.conv2d(x, kernel, bias, padding="SAME", impl=impl)))

    grad = jax.jit(jax.vmap(jax.grad(loss, argnums=(0, 1))))
    dxs, dks = grad(xs, kernels)
    for i in range(3):
        dx, dk = jax.grad(loss, argnums=(0, 1))(xs[i], kernels[i])
        np.testing.assert_allclose(dxs[i], dx, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(dks[i], dk, rtol=1e-5, atol=1e-5)


def _pool_vjp(impl, x):
    y, vjp = jax.vjp(lambda x: layers.max_pool_2x2(x, impl=impl), x)
    dy = _normal(2, y.shape, y.dtype)
    return y, vjp(dy)[0], dy


def _flax_pool_vjp(x):
    y, vjp = jax.vjp(lambda x: nn.max_pool(x, (2, 2), strides=(2, 2), padding="VALID"), x)
    return y, vjp(_normal(2, y.shape, y.dtype))[0]


@pytest.mark.parametrize("shape", [(1, 2, 2, 1), (2, 13, 27, 3)])
def test_max_pool_and_its_gradient_equal_flax_in_float64(shape):
    with jax.enable_x64(True):
        x = _normal(0, shape, jnp.float64)
        y, dx, _ = _pool_vjp("mask_vjp", x)
        y_ref, dx_ref = _flax_pool_vjp(x)
        assert y.shape == (shape[0], shape[1] // 2, shape[2] // 2, shape[3]) and dx.dtype == jnp.float64
        np.testing.assert_array_equal(y, y_ref)
        np.testing.assert_array_equal(dx, dx_ref)


def test_max_pool_gradient_matches_finite_differences():
    with jax.enable_x64(True):
        # Distinct values a permutation apart, so no window max is within eps of a tie.
        x = jnp.asarray(np.random.default_rng(0).permutation(2 * 5 * 7 * 2), jnp.float64)
        check_grads(lambda x: layers.max_pool_2x2(x, impl="mask_vjp"), (x.reshape(2, 5, 7, 2),), order=1, modes=["rev"])


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_max_pool_ties_send_the_gradient_to_the_first_maximum_like_select_and_scatter(dtype):
    with jax.enable_x64(True):
        windows = np.array(
            [
                [[1.0, 1.0], [1.0, 1.0]],  # all four tie: top-left takes it
                [[0.0, 2.0], [2.0, 2.0]],  # three tie: top-right
                [[0.0, 0.0], [3.0, 3.0]],  # bottom pair ties: bottom-left
                [[0.0, 0.0], [-1.0, 0.0]],  # first and last tie around a smaller one
                [[0.0, -1.0], [-2.0, 5.0]],  # no tie: bottom-right
            ]
        )
        x = jnp.asarray(np.concatenate(windows, axis=1)[None, :, :, None], dtype)  # (1, 2, 10, 1)
        dy = jnp.arange(1.0, 6.0, dtype=dtype).reshape(1, 1, 5, 1)
        dx = jax.vjp(lambda x: layers.max_pool_2x2(x, impl="mask_vjp"), x)[1](dy)[0]
        expected = np.zeros((2, 10))
        for k, (r, c) in enumerate([(0, 0), (0, 1), (1, 0), (0, 0), (1, 1)]):
            expected[r, 2 * k + c] = k + 1.0
        np.testing.assert_array_equal(dx[0, :, :, 0], expected)
        flax_dx = jax.vjp(lambda x: nn.max_pool(x, (2, 2), (2, 2)), x)[1](dy)[0]
        np.testing.assert_array_equal(dx, flax_dx)


@settings(max_examples=30)
@given(hnp.arrays(np.float32, (2, 6, 7, 3), elements=st.sampled_from([0.0, 1.0, 2.0])))
def test_max_pool_gradient_is_a_subgradient_and_equals_flax_on_heavily_tied_inputs(x):
    x = jnp.asarray(x)
    y, dx, dy = _pool_vjp("mask_vjp", x)
    np.testing.assert_array_equal(dx, _flax_pool_vjp(x)[1])
    # Each window passes its whole cotangent to a single element that attains the max.
    windows = np.asarray(x)[:, :6, :6].reshape(2, 3, 2, 3, 2, 3)
    grads = np.asarray(dx)[:, :6, :6].reshape(2, 3, 2, 3, 2, 3)
    nonzero = grads != 0
    assert np.all(nonzero.sum(axis=(2, 4)) == 1)
    np.testing.assert_array_equal(grads.sum(axis=(2, 4)), dy)
    assert np.all(windows[nonzero] == np.broadcast_to(np.asarray(y)[:, :, None, :, None], windows.shape)[nonzero])
    assert np.all(np.asarray(dx)[:, 6:] == 0)  # the dropped odd row gets no gradient


def test_max_pool_under_jit_and_vmap_and_rejects_unknown_impl():
    xs = _normal(0, (3, 2, 8, 6, 2))
    grad = jax.jit(jax.vmap(jax.grad(lambda x: jnp.sum(layers.max_pool_2x2(x, impl="mask_vjp") ** 2))))
    want = jax.vmap(jax.grad(lambda x: jnp.sum(nn.max_pool(x, (2, 2), (2, 2)) ** 2)))(xs)
    np.testing.assert_array_equal(grad(xs), want)
    with pytest.raises(ValueError, match="impl"):
        layers.max_pool_2x2(xs[0], impl="avg")


def test_upsample_nearest_2x_equals_image_resize_and_its_gradient_sums_blocks():
    x = _normal(0, (2, 3, 5, 4))
    y, vjp = jax.vjp(layers.upsample_nearest_2x, x)
    np.testing.assert_array_equal(y, jax.image.resize(x, (2, 6, 10, 4), "nearest"))
    dy = _normal(1, y.shape)
    np.testing.assert_allclose(vjp(dy)[0], dy.reshape(2, 3, 2, 5, 2, 4).sum(axis=(2, 4)), rtol=1e-6)


@pytest.mark.parametrize("padding", ["VALID", "SAME"])
def test_conv3x3_module_parameters_are_interchangeable_with_flax_conv(padding):
    x = _normal(0, (2, 10, 9, 3))
    theirs = nn.Conv(features=5, kernel_size=(3, 3), padding=padding)
    flax_params = theirs.init(jax.random.PRNGKey(4), x)
    # A non-zero bias, so that a dropped bias would show.
    trained = jax.tree.map(lambda p: p + 0.1, flax_params)
    want = theirs.apply(trained, x)
    for impl in CONV_IMPLS:
        ours = layers.Conv3x3(features=5, padding=padding, impl=impl)
        # The same key initialises both identically (names, shapes and initialisers agree) ...
        params = ours.init(jax.random.PRNGKey(4), x)
        assert jax.tree.structure(params) == jax.tree.structure(flax_params)
        for ours_leaf, flax_leaf in zip(jax.tree.leaves(params), jax.tree.leaves(flax_params), strict=True):
            np.testing.assert_array_equal(ours_leaf, flax_leaf)
        # ... and either module applies the other's parameters.
        np.testing.assert_allclose(ours.apply(trained, x), want, rtol=1e-5, atol=1e-5, err_msg=impl)


def test_conv_transpose3x3_module_is_interchangeable_with_flax_conv_transpose():
    x = _normal(0, (2, 8, 8, 4))
    theirs = nn.ConvTranspose(features=3, kernel_size=(3, 3), padding="VALID")
    params = {"params": {"kernel": _normal(1, (3, 3, 4, 3)), "bias": _normal(2, (3,))}}
    assert jax.tree.map(jnp.shape, params) == jax.tree.map(
        jnp.shape, jax.eval_shape(theirs.init, jax.random.PRNGKey(5), x)
    )
    want = theirs.apply(params, x)
    assert want.shape == (2, 10, 10, 3)
    for impl in CONV_IMPLS:
        got = layers.ConvTranspose3x3(features=3, impl=impl).apply(params, x)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5, err_msg=impl)


def test_max_pool_module_equals_the_function():
    x = _normal(0, (2, 9, 8, 3))
    for impl in ["xla", "mask_vjp"]:
        module = layers.MaxPool2x2(impl=impl)
        assert module.init(jax.random.PRNGKey(0), x) == {}
        np.testing.assert_array_equal(module.apply({}, x), nn.max_pool(x, (2, 2), (2, 2)))


def test_argmax_mask_is_the_gradient_of_xla_max_pool():
    # select_and_scatter (XLA's max-pool gradient) routes each window's cotangent to its
    # first maximum in row-major order: the pooling indices, independently computed.
    x = jax.random.normal(jax.random.key(0), (2, 8, 6, 3))
    x = x.at[0, :2, :2, 0].set(1.5)  # an all-tie window: the first element wins
    reference = jax.grad(lambda x: jnp.sum(nn.max_pool(x, (2, 2), strides=(2, 2), padding="VALID")))(x)
    mask = layers.max_pool_argmax_mask(x)
    np.testing.assert_array_equal(mask, reference)
    assert float(mask[0, 0, 0, 0]) == 1.0 and float(mask[0, :2, :2, 0].sum()) == 1.0
    # Max-unpooling with the mask puts each maximum back where it was, zeros elsewhere.
    unpooled = layers.upsample_nearest_2x(layers.max_pool_2x2(x)) * mask
    np.testing.assert_array_equal(unpooled, jnp.where(mask > 0, x, 0.0))


def _reference_upsample_conv(x, kernel, bias, padding):
    # Independent of layers: jnp.repeat for the nearest upsampling, then _reference_conv.
    return _reference_conv(jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2), kernel, bias, padding)


def _upsample_conv_vjp(function, x, kernel, bias):
    y, vjp = jax.vjp(function, x, kernel, bias)
    return (y, *vjp(_normal(9, y.shape, y.dtype)))


# (batch, height, width, in_channels, out_channels) of the low-resolution input; the
# kernel-gradient layouts of the polyphase 2x2 convolution (4 C_out output channels):
# few input channels, and neither side few.
UPSAMPLE_SHAPES = [(1, 3, 4, 1, 1), (2, 4, 3, 5, 2)]


@pytest.mark.parametrize("shape", UPSAMPLE_SHAPES)
@pytest.mark.parametrize("padding", PADDINGS)
def test_upsample_conv2d_and_its_gradients_equal_upsampling_then_convolving_in_float64(padding, shape):
    with jax.enable_x64(True):
        args = _conv_inputs(shape, jnp.float64)
        want = _upsample_conv_vjp(lambda *a: _reference_upsample_conv(*a, padding), *args)
        expected_hw = {"VALID": -2, "SAME": 0, "FULL": 2}[padding] + 2 * np.array(shape[1:3])
        assert want[0].shape == (shape[0], *expected_hw, shape[4])
        for impl in CONV_IMPLS:
            got = _upsample_conv_vjp(functools.partial(layers.upsample_conv2d, padding=padding, impl=impl), *args)
            for name, g, w in zip(["y", "dx", "dkernel", "dbias"], got, want, strict=True):
                assert g.dtype == jnp.float64 and g.shape == w.shape, (impl, name)
                np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-12, err_msg=f"{impl} {name}")


def test_upsample_conv2d_equals_upsampling_then_convolving_in_float32_at_the_decoders_shape():
    # The mirror decoder's 12 -> 24 -> 26 layer (16 -> 16 channels), on two images.
    args = _conv_inputs((2, 12, 12, 16, 16), jnp.float32)
    want = _upsample_conv_vjp(lambda *a: layers.conv2d(layers.upsample_nearest_2x(a[0]), *a[1:], padding="FULL"), *args)
    got = _upsample_conv_vjp(lambda *a: layers.upsample_conv2d(*a, padding="FULL", impl="matmul_vjp"), *args)
    for name, g, w in zip(["y", "dx", "dkernel", "dbias"], got, want, strict=True):
        assert g.dtype == jnp.float32 and g.shape == w.shape, name
        np.testing.assert_allclose(g, w, rtol=1e-4, atol=1e-5 * float(jnp.max(jnp.abs(w))), err_msg=name)


def test_upsample_conv2d_gradients_match_finite_differences():
    with jax.enable_x64(True):
        args = _conv_inputs((1, 3, 2, 2, 3), jnp.float64, seed=5)
        for padding, order in [("FULL", 2), ("VALID", 1)]:
            conv = functools.partial(layers.upsample_conv2d, padding=padding, impl="matmul_vjp")
            check_grads(conv, args, order=order, modes=["rev"])


def test_conv3x3_module_with_upsample_has_the_same_parameters_and_convolves_the_upsampled_input():
    x = _normal(0, (2, 4, 5, 3))
    plain = layers.Conv3x3(features=4, padding="FULL")
    params = plain.init(jax.random.PRNGKey(6), layers.upsample_nearest_2x(x))
    params = jax.tree.map(lambda p: p + 0.1, params)  # a non-zero bias
    want = plain.apply(params, layers.upsample_nearest_2x(x))
    for impl in CONV_IMPLS:
        module = layers.Conv3x3(features=4, padding="FULL", impl=impl, upsample=True)
        assert jax.tree.map(jnp.shape, module.init(jax.random.PRNGKey(6), x)) == jax.tree.map(jnp.shape, params)
        np.testing.assert_allclose(module.apply(params, x), want, rtol=1e-5, atol=1e-5, err_msg=impl)


def test_elu_output_vjp_equals_jax_elu_and_its_gradient():
    with jax.enable_x64(True):
        x = jnp.asarray([-jnp.inf, -800.0, -3.0, -1e-8, 0.0, 1e-8, 2.0, 800.0, jnp.inf], jnp.float64)
        y, vjp = jax.vjp(lambda x: layers.elu(x, impl="output_vjp"), x)
        want, want_vjp = jax.vjp(jax.nn.elu, x)
        np.testing.assert_array_equal(y, want)
        dy = jnp.arange(1.0, 10.0, dtype=jnp.float64)
        # exp(x) against elu(x) + 1: the same derivative, one rounding apart.
        np.testing.assert_allclose(vjp(dy)[0], want_vjp(dy)[0], rtol=1e-15, atol=0)
        check_grads(
            lambda x: layers.elu(x, impl="output_vjp"), (_normal(0, (3, 4), jnp.float64),), order=2, modes=["rev"]
        )
    np.testing.assert_array_equal(layers.elu(x.astype(jnp.float32)), jax.nn.elu(x.astype(jnp.float32)))
    with pytest.raises(ValueError, match="impl"):
        layers.elu(x, impl="selu")
