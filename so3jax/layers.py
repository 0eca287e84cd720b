"""Convolution building blocks for the encoder and decoder, with fast CPU gradients.

Every function takes NHWC float arrays and 3x3 HWIO kernels (the layout of
`flax.linen.Conv`). Each has an `impl` argument that picks how the *same mathematics* is
computed:

- `"xla"`: plain `lax.conv_general_dilated` / `flax.linen.max_pool`, differentiated by JAX.
  The fastest choice on GPU, and the reference every other implementation is tested against.
- `"matmul_vjp"` (convolutions): the same forward `lax.conv` (or, with at most
  `_PATCH_CHANNELS` output channels, one matrix product `x K[i, j]` for all nine kernel
  positions followed by nine shifted sums), with a `jax.custom_vjp` backward. JAX's own
  conv transpose rules hand XLA's CPU backend convolutions (kernel gradients, padded
  input gradients) in dimension orders it runs far below its convolution rate; here the
  kernel gradient of a 3x3 kernel with more than `_PATCH_CHANNELS` output channels is one
  convolution of the padded `X` with `dY` in the canonical order (input channels as the
  batch, images as the contracted features; the bias gradient from the same convolution,
  one more batch entry of ones), for the 2x2 phase kernels of
  `upsample_conv2d` one matrix product per kernel position,
  `dK[i, j] = X_pad[:, i:i+Ho, j:j+Wo, :]^T dY` (or one product against the patches of `X`
  where it has at most `_PATCH_CHANNELS` channels), and the input gradient an ordinary
  convolution of `dY` with the spatially flipped, in/out-swapped kernel. With at most
  `_PATCH_CHANNELS` output channels (and more input channels) both gradients are products
  with the 3x3 patches of `dY`.
- `"mask_vjp"` (max-pool): a reshape-max forward and a backward that routes each output's
  cotangent to the *first* maximum of its 2x2 window (row-major), which is exactly the
  convention of XLA's `select_and_scatter` used by `flax.linen.max_pool`.
- `upsample_conv2d` (a nearest 2x upsampling, then a 3x3 convolution): with
  `"matmul_vjp"`, computed polyphase, as one 2x2 convolution of the low-resolution input
  whose four output-channel groups are the four output parities (4/9 of the multiply-adds;
  the upsampled tensor is never built).
- `"output_vjp"` (ELU): `jax.nn.elu` forward, with a backward that reads the output alone.

The custom-VJP implementations are reverse-mode only (`jax.grad`, `jax.vjp`); `jax.jvp`
through them raises, so forward-mode users take `impl="xla"`. BUILD_NOTES.md, "Fast CPU
layers", has the measured speed of each implementation and the recommended defaults.
"""

import functools
from collections.abc import Callable
from typing import Literal

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

from so3jax.typing import Array, Float

# Local aliases: image batches and 3x3 kernels appear only in this file and the networks.
Images = Float[Array, "batch height width channels"]
Kernel3x3 = Float[Array, "3 3 in_channels out_channels"]
Bias = Float[Array, "out_channels"]

Padding = Literal["VALID", "SAME", "FULL"]
ConvImpl = Literal["xla", "matmul_vjp"]
PoolImpl = Literal["xla", "mask_vjp"]
EluImpl = Literal["xla", "output_vjp"]

# Zero-padding on each side for a 3x3 kernel: FULL is the padding of a stride-1 VALID
# transposed convolution, so it maps 8 -> 10 as the decoder's mirror of a VALID conv.
_PAD = {"VALID": 0, "SAME": 1, "FULL": 2}
_DIMENSION_NUMBERS = ("NHWC", "HWIO", "NHWC")


def _xla_conv(x: Images, kernel: Kernel3x3, pad: int) -> Images:
    return lax.conv_general_dilated(x, kernel, (1, 1), ((pad, pad), (pad, pad)), dimension_numbers=_DIMENSION_NUMBERS)


def _pad_spatial(x: Images, pad: int) -> Images:
    return jnp.pad(x, ((0, 0), (pad, pad), (pad, pad), (0, 0))) if pad else x


# At most this many channels on one side of a convolution, its kernel gradient is one
# matrix product against that side's patches (with few output channels its input gradient
# too), and with at most this many output channels its forward is one product followed by
# shifted sums (BUILD_NOTES.md, "Fast CPU layers").
_PATCH_CHANNELS = 4


def _tap_products_conv(x: Images, kernel: Kernel3x3, pad: int) -> Images:
    # y[n, h, w, o] = sum_{i, j} z[n, h + i - p, w + j - p, i, j, o] with z = x K[i, j]
    # (zero outside x): one product whose k^2 C_out outputs are wide enough for the matmul
    # kernels, then k^2 shifted sums. XLA's CPU convolution runs a 16 -> 3 layer far
    # below its rate (same sum, another order of float additions).
    n, h, w, cin = x.shape
    k, cout = kernel.shape[0], kernel.shape[3]
    z = (x.reshape(-1, cin) @ kernel.transpose(2, 0, 1, 3).reshape(cin, k * k * cout)).reshape(n, h, w, k, k, cout)
    out_h, out_w = h + 2 * pad - k + 1, w + 2 * pad - k + 1
    y = jnp.zeros((n, out_h, out_w, cout), z.dtype)
    for i in range(k):
        top, bottom = max(0, pad - i), min(out_h, h + pad - i)
        for j in range(k):
            left, right = max(0, pad - j), min(out_w, w + pad - j)
            if top < bottom and left < right:
                source = z[:, top + i - pad : bottom + i - pad, left + j - pad : right + j - pad, i, j]
                y = y.at[:, top:bottom, left:right].add(source)
    return y


def _forward_conv(x: Images, kernel: Kernel3x3, pad: int) -> Images:
    # The matmul_vjp forward: XLA's convolution, or tap products for few output channels.
    return _tap_products_conv(x, kernel, pad) if kernel.shape[3] <= _PATCH_CHANNELS else _xla_conv(x, kernel, pad)


def _input_grad(dy: Images, kernel: Kernel3x3, pad: int) -> Images:
    # The adjoint of a k x k correlation padded by p is a correlation with the flipped
    # kernel padded by k - 1 - p: a forward conv, which XLA's CPU backend runs fast.
    return _forward_conv(dy, jnp.flip(kernel, (0, 1)).swapaxes(2, 3), kernel.shape[0] - 1 - pad)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _conv_matmul_vjp(x: Images, kernel: Kernel3x3, pad: int) -> Images:
    return _forward_conv(x, kernel, pad)


def _conv_matmul_vjp_fwd(x, kernel, pad):
    return _forward_conv(x, kernel, pad), (x, kernel)


def _canonical_kernel_grad(x_padded: Images, dy: Images, *, with_bias: bool):
    # `_kernel_grad`'s one convolution; with_bias also returns the bias gradient sum(dy),
    # from one more "batch" entry of ones in the same convolution (every tap's window of it
    # covers all of dy), in place of a reduction of its own.
    lhs = x_padded.transpose(3, 1, 2, 0)
    if with_bias:
        lhs = jnp.concatenate([lhs, jnp.ones((1, *lhs.shape[1:]), lhs.dtype)])
    grad = _xla_conv(lhs, dy.transpose(1, 2, 0, 3), 0).transpose(1, 2, 0, 3)
    return (grad[:, :, :-1], grad[0, 0, -1]) if with_bias else grad


def _kernel_grad(x_padded: Images, dy: Images) -> Kernel3x3:
    # dK[i, j, c, o] = sum_{n, h, w} x_pad[n, h + i, w + j, c] dy[n, h, w, o], contracting
    # every pixel, for a k x k kernel (3 x 3, or the 2 x 2 phases of `upsample_conv2d`).
    # The layout is chosen by the kernel's size and the channel counts, by measurement
    # (same sum, another order of float additions; BUILD_NOTES.md, "Fast CPU layers"):
    out_h, out_w, cin, cout = dy.shape[1], dy.shape[2], x_padded.shape[3], dy.shape[3]
    k = x_padded.shape[1] - out_h + 1
    if k == 3 and cout > _PATCH_CHANNELS:
        # a 3 x 3 kernel with more output channels: the sum as one convolution, written
        # canonical (NHWC, HWIO) so that XLA's CPU backend runs it in its convolution
        # kernel: the input channels as the batch, the images as the contracted features,
        # the 3 x 3 taps as the output's pixels (`jax.linear_transpose` of the VALID
        # convolution, whose dimension order XLA then picks, made the train step 10x slower).
        return _canonical_kernel_grad(x_padded, dy, with_bias=False)
    if cin <= _PATCH_CHANNELS:
        # few input channels: one product against the (pixels, k^2 C_in) patches of x.
        patches = jnp.stack(
            [jnp.stack([x_padded[:, i : i + out_h, j : j + out_w, :] for j in range(k)], axis=-2) for i in range(k)],
            axis=-3,
        )
        return (patches.reshape(-1, k * k * cin).T @ dy.reshape(-1, cout)).reshape(k, k, cin, cout)
    # otherwise k^2 products, one per kernel position.
    dy_rows = dy.reshape(-1, cout)
    return jnp.stack(
        [
            jnp.stack([x_padded[:, i : i + out_h, j : j + out_w, :].reshape(-1, cin).T @ dy_rows for j in range(k)])
            for i in range(k)
        ]
    )


def _dy_patches_gradients(x_padded: Images, dy: Images, kernel: Kernel3x3) -> tuple[Images, Kernel3x3]:
    # Few output channels: both gradients from one (padded pixels, k^2 C_out) matrix of the
    # patches of dy, zero outside dy, P[n, u, v, (i, j, o)] = dy[n, u - i, v - j, o] at every
    # pixel (u, v) of the padded x. The kernel gradient is the sum over padded pixels
    # h' = h + i, x_pad^T P; the input gradient, the transposed convolution
    # dx_pad[u, v, c] = sum_{i, j, o} P[u, v, (i, j, o)] K[i, j, c, o], is P K (a product
    # whose k^2 C_out inputs suit the matmul kernels, where XLA's convolution of a
    # C_out-channel dy is slow).
    n, pad_h, pad_w, cin = x_padded.shape
    k, cout = kernel.shape[0], kernel.shape[3]
    e = k - 1
    dy_padded = _pad_spatial(dy, e)
    patches = jnp.stack(
        [
            jnp.stack([dy_padded[:, e - i : e - i + pad_h, e - j : e - j + pad_w, :] for j in range(k)], axis=-2)
            for i in range(k)
        ],
        axis=-3,
    ).reshape(-1, k * k * cout)
    grad_kernel = (x_padded.reshape(-1, cin).T @ patches).reshape(cin, k, k, cout).transpose(1, 2, 0, 3)
    grad_padded = (patches @ kernel.transpose(0, 1, 3, 2).reshape(k * k * cout, cin)).reshape(n, pad_h, pad_w, cin)
    return grad_padded, grad_kernel


def _conv_matmul_vjp_bwd(pad, residuals, dy):
    x, kernel = residuals
    x_padded = _pad_spatial(x, pad)
    if kernel.shape[3] <= _PATCH_CHANNELS < kernel.shape[2]:
        grad_padded, grad_kernel = _dy_patches_gradients(x_padded, dy, kernel)
        return grad_padded[:, pad : pad + x.shape[1], pad : pad + x.shape[2]], grad_kernel
    return _input_grad(dy, kernel, pad), _kernel_grad(x_padded, dy)


_conv_matmul_vjp.defvjp(_conv_matmul_vjp_fwd, _conv_matmul_vjp_bwd)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def _conv_bias_matmul_vjp(x: Images, kernel: Kernel3x3, bias: Bias, pad: int) -> Images:
    # `_conv_matmul_vjp` plus a bias, for 3x3 kernels with more than _PATCH_CHANNELS outputs:
    # the kernel and bias gradients as one convolution (`_canonical_kernel_grad`).
    return _xla_conv(x, kernel, pad) + bias


def _conv_bias_matmul_vjp_fwd(x, kernel, bias, pad):
    return _xla_conv(x, kernel, pad) + bias, (x, kernel)


def _conv_bias_matmul_vjp_bwd(pad, residuals, dy):
    x, kernel = residuals
    grad_kernel, grad_bias = _canonical_kernel_grad(_pad_spatial(x, pad), dy, with_bias=True)
    return _input_grad(dy, kernel, pad), grad_kernel, grad_bias


_conv_bias_matmul_vjp.defvjp(_conv_bias_matmul_vjp_fwd, _conv_bias_matmul_vjp_bwd)


_CONV_IMPLS: dict[str, Callable[[Images, Kernel3x3, int], Images]] = {
    "xla": _xla_conv,
    "matmul_vjp": _conv_matmul_vjp,
}


def _check_conv_arguments(name: str, kernel: Kernel3x3, padding: str, impl: str) -> None:
    if kernel.shape[:2] != (3, 3):
        raise ValueError(f"{name} takes 3x3 kernels, got kernel shape {kernel.shape}")
    if padding not in _PAD:
        raise ValueError(f"padding must be one of {sorted(_PAD)}, got {padding!r}")
    if impl not in _CONV_IMPLS:
        raise ValueError(f"impl must be one of {sorted(_CONV_IMPLS)}, got {impl!r}")


def conv2d(
    x: Images, kernel: Kernel3x3, bias: Bias | None = None, *, padding: Padding = "VALID", impl: ConvImpl = "xla"
) -> Images:
    """A 3x3, stride-1 cross-correlation `y[n,h,w,o] = sum_{i,j,c} x_pad[n,h+i,w+j,c] K[i,j,c,o] + b[o]`.

    The same operation as `flax.linen.Conv(features, (3, 3), padding=padding)`; `"FULL"` pads
    2 pixels a side, which is `flax.linen.ConvTranspose(features, (3, 3), padding="VALID")`.

    Args:
        x: images, NHWC.
        kernel: HWIO kernel of shape `(3, 3, C_in, C_out)`.
        bias: `(C_out,)`, or None for no bias.
        padding: `"VALID"` (H -> H - 2), `"SAME"` (H -> H) or `"FULL"` (H -> H + 2).
        impl: `"xla"` or `"matmul_vjp"` (module docstring); both compute the same values and
            gradients up to float rounding.

    Returns:
        The convolved images, `(N, H', W', C_out)`.
    """
    _check_conv_arguments("conv2d", kernel, padding, impl)
    if impl == "matmul_vjp" and bias is not None and kernel.shape[3] > _PATCH_CHANNELS:
        return _conv_bias_matmul_vjp(x, kernel, bias, _PAD[padding])
    y = _CONV_IMPLS[impl](x, kernel, _PAD[padding])
    return y if bias is None else y + bias


@jax.custom_vjp
def _elu_output_vjp(x: Images) -> Images:
    return jax.nn.elu(x)


def _elu_output_vjp_fwd(x):
    y = jax.nn.elu(x)
    return y, y


def _elu_output_vjp_bwd(y, dy):
    # d elu / dx = 1 for x > 0, exp(x) = elu(x) + 1 otherwise (y > 0 exactly when x > 0):
    # the output is the residual, which the next convolution keeps anyway.
    return (dy * jnp.where(y > 0, 1, y + 1),)


_elu_output_vjp.defvjp(_elu_output_vjp_fwd, _elu_output_vjp_bwd)


def elu(x: Images, *, impl: EluImpl = "xla") -> Images:
    """`jax.nn.elu`, ``x`` for ``x > 0`` and ``exp(x) - 1`` otherwise.

    Args:
        x: any array.
        impl: ``"xla"`` (`jax.nn.elu`, differentiated by JAX: its backward reads ``x`` and
            recomputes the exponential) or ``"output_vjp"`` (a `jax.custom_vjp` whose
            backward reads the output alone, ``dx = dy`` where ``y > 0`` and ``dy (y + 1)``
            elsewhere; reverse mode only).

    Returns:
        ``elu(x)``, ``x``'s shape and dtype.
    """
    if impl == "xla":
        return jax.nn.elu(x)
    if impl != "output_vjp":
        raise ValueError(f"impl must be 'xla' or 'output_vjp', got {impl!r}")
    return _elu_output_vjp(x)


def _max_pool_reshape(x: Images) -> Images:
    n, h, w, c = x.shape
    return x.reshape(n, h // 2, 2, w // 2, 2, c).max(axis=(2, 4))


@jax.custom_vjp
def _max_pool_mask_vjp(x: Images) -> Images:
    return _max_pool_reshape(x)


def _max_pool_mask_vjp_fwd(x):
    y = _max_pool_reshape(x)
    return y, (x, y)


def _max_pool_mask_vjp_bwd(residuals, dy):
    x, y = residuals
    n, h, w, c = x.shape
    windows = x.reshape(n, h // 2, 2, w // 2, 2, c)
    # Exactly one element of each window takes the cotangent: the first maximum in
    # row-major order (select_and_scatter's choice), or the last element when none
    # compares equal (a NaN window), so the result is always the gradient of one branch
    # of the max, a valid subgradient. Autodiff of the reshape-max would instead split it
    # evenly among ties, and select_and_scatter itself is slow on CPU.
    taken = jnp.zeros_like(y, dtype=bool)
    grads = []
    for a, b in ((0, 0), (0, 1), (1, 0)):
        first = (windows[:, :, a, :, b] == y) & ~taken
        taken = taken | first
        grads.append(jnp.where(first, dy, 0))
    grads.append(jnp.where(taken, 0, dy))
    top = jnp.stack(grads[:2], axis=3)
    bottom = jnp.stack(grads[2:], axis=3)
    return (jnp.stack([top, bottom], axis=2).reshape(n, h, w, c),)


_max_pool_mask_vjp.defvjp(_max_pool_mask_vjp_fwd, _max_pool_mask_vjp_bwd)


def max_pool_2x2(x: Images, *, impl: PoolImpl = "xla") -> Images:
    """2x2 max-pool with stride 2, `flax.linen.max_pool(x, (2, 2), (2, 2), "VALID")`.

    An odd trailing row or column is dropped, as with VALID pooling. With ties in a window
    both implementations send the gradient to the first maximum in row-major order.

    Args:
        x: images, NHWC.
        impl: `"xla"` (reduce_window, select_and_scatter backward) or `"mask_vjp"`.

    Returns:
        `(N, H // 2, W // 2, C)`.
    """
    if impl == "xla":
        return nn.max_pool(x, (2, 2), strides=(2, 2), padding="VALID")
    if impl != "mask_vjp":
        raise ValueError(f"impl must be 'xla' or 'mask_vjp', got {impl!r}")
    h, w = x.shape[1] // 2 * 2, x.shape[2] // 2 * 2
    return _max_pool_mask_vjp(x[:, :h, :w, :])


def max_pool_argmax_mask(x: Images) -> Images:
    """One-hot position of each 2x2 window's maximum: the pooling indices, as a mask.

    The first maximum in row-major order is chosen (the convention of `max_pool_2x2`'s
    gradient and of PyTorch's ``return_indices``), so ``upsample_nearest_2x(pool(x)) *
    mask`` is max-unpooling with ``x``'s own indices.

    Args:
        x: images, NHWC, with even height and width.

    Returns:
        ``x``'s shape, 1 at each window's argmax and 0 elsewhere (``x``'s dtype).
    """
    n, h, w, c = x.shape
    windows = x.reshape(n, h // 2, 2, w // 2, 2, c).transpose(0, 1, 3, 5, 2, 4).reshape(n, h // 2, w // 2, c, 4)
    one_hot = jax.nn.one_hot(jnp.argmax(windows, axis=-1), 4, dtype=x.dtype)
    return one_hot.reshape(n, h // 2, w // 2, c, 2, 2).transpose(0, 1, 4, 2, 5, 3).reshape(n, h, w, c)


def upsample_nearest_2x(x: Images) -> Images:
    """Nearest-neighbour 2x upsampling, `y[n, h, w, c] = x[n, h // 2, w // 2, c]`.

    Args:
        x: images, NHWC.

    Returns:
        `(N, 2H, 2W, C)`; its gradient sums each 2x2 block (a broadcast's transpose).
    """
    n, h, w, c = x.shape
    return jnp.broadcast_to(x[:, :, None, :, None, :], (n, h, 2, w, 2, c)).reshape(n, 2 * h, 2 * w, c)


# _PHASE_TAPS[r, t, i] = 1 where tap i of a 3-tap correlation of a nearest-2x-upsampled
# signal reads low-resolution sample t (of two) for an output of parity r, at an even
# padding: y[2a] = (K0 + K1) x[a - 1] + K2 x[a] and y[2a + 1] = K0 x[a - 1] + (K1 + K2) x[a]
# (FULL; x[-1] = 0, and the same taps one sample later for VALID).
_PHASE_TAPS = ((1.0, 1.0, 0.0), (0.0, 0.0, 1.0)), ((1.0, 0.0, 0.0), (0.0, 1.0, 1.0))


def _phase_kernel(kernel: Kernel3x3) -> Float[Array, "2 2 in_channels 4*out_channels"]:
    # The four output parities (r, c) as the output channels (r, c, o) of one 2x2 kernel.
    taps = jnp.asarray(_PHASE_TAPS, kernel.dtype)
    cin, cout = kernel.shape[2:]
    return jnp.einsum("rti,cuj,ijxo->tuxrco", taps, taps, kernel).reshape(2, 2, cin, 4 * cout)


def upsample_conv2d(
    x: Images, kernel: Kernel3x3, bias: Bias | None = None, *, padding: Padding = "FULL", impl: ConvImpl = "xla"
) -> Images:
    """`conv2d(upsample_nearest_2x(x), kernel, bias, padding=padding)`, as one operation.

    With ``impl="matmul_vjp"`` and an even padding (FULL or VALID) it is computed
    polyphase: each of the four output parities ``y[:, 2a + r, 2b + c]`` is a 2x2
    correlation of the low-resolution ``x`` (padded by ``p / 2``) with sums of the 3x3
    kernel's taps (`_PHASE_TAPS`), the four run as one 2x2 convolution with ``4 C_out``
    output channels and interleaved. That is 4/9 of the multiply-adds, and neither the
    upsampled input nor its gradient is ever built; the gradients are those of the same
    linear map (the 2x2 convolution has `conv2d`'s matmul backward). ``impl="xla"``, and
    SAME padding, upsample and then convolve.

    Args:
        x: images, NHWC, ``(N, H, W, C_in)``.
        kernel: HWIO kernel of shape ``(3, 3, C_in, C_out)``, applied at the upsampled resolution.
        bias: ``(C_out,)``, or None for no bias.
        padding: `conv2d`'s padding, of the upsampled images.
        impl: `conv2d`'s implementation; both compute the same values and gradients up to
            float rounding.

    Returns:
        ``(N, 2H + d, 2W + d, C_out)``, d = -2, 0, 2 for VALID, SAME, FULL.
    """
    _check_conv_arguments("upsample_conv2d", kernel, padding, impl)
    pad = _PAD[padding]
    if impl == "xla" or pad % 2:
        return conv2d(upsample_nearest_2x(x), kernel, bias, padding=padding, impl=impl)
    phases = _CONV_IMPLS[impl](x, _phase_kernel(kernel), pad // 2)
    n, h, w, _ = phases.shape
    cout = kernel.shape[3]
    y = phases.reshape(n, h, w, 2, 2, cout).transpose(0, 1, 3, 2, 4, 5).reshape(n, 2 * h, 2 * w, cout)
    return y if bias is None else y + bias


class Conv3x3(nn.Module):
    """`conv2d` as a Flax module; its parameters are interchangeable with `nn.Conv(features, (3, 3))`.

    Attributes:
        features: output channels.
        padding: `"VALID"`, `"SAME"` or `"FULL"` (`conv2d`).
        impl: `conv2d`'s implementation.
        upsample: convolve the nearest-2x upsampling of the input (`upsample_conv2d`); the
            parameters are the same either way.
        use_bias: whether to add a bias.
        dtype: computation dtype; None promotes inputs and parameters like `nn.Conv`.
        param_dtype: parameter dtype.
        kernel_init, bias_init: the initialisers, `nn.Conv`'s defaults.
    """

    features: int
    padding: Padding = "VALID"
    impl: ConvImpl = "xla"
    upsample: bool = False
    use_bias: bool = True
    dtype: jnp.dtype | None = None
    param_dtype: jnp.dtype = jnp.float32
    kernel_init: Callable = nn.linear.default_kernel_init
    bias_init: Callable = nn.initializers.zeros_init()

    @nn.compact
    def __call__(self, x: Images) -> Images:
        """Convolves `x` (NHWC), or its nearest-2x upsampling, with the module's kernel.

        Args:
            x: images, NHWC.

        Returns:
            `(N, H', W', features)`.
        """
        # Same names, shapes and initialiser calls as nn.Conv, so the same key gives the same
        # parameters and checkpoints load into either module.
        kernel = self.param("kernel", self.kernel_init, (3, 3, x.shape[-1], self.features), self.param_dtype)
        bias = self.param("bias", self.bias_init, (self.features,), self.param_dtype) if self.use_bias else None
        x, kernel, bias = nn.dtypes.promote_dtype(x, kernel, bias, dtype=self.dtype)
        conv = upsample_conv2d if self.upsample else conv2d
        return conv(x, kernel, bias, padding=self.padding, impl=self.impl)


class ConvTranspose3x3(Conv3x3):
    """Stride-1 transposed 3x3 convolution (H -> H + 2), interchangeable with `nn.ConvTranspose(f, (3, 3), padding="VALID")`.

    `nn.ConvTranspose` with `transpose_kernel=False` is a correlation over input padded by
    2 with the kernel as stored, so this is `Conv3x3` with `padding="FULL"`; writing it as
    padding + conv rather than `lax.conv_transpose` lets it use the fast gradients.
    """

    padding: Padding = "FULL"


class MaxPool2x2(nn.Module):
    """`max_pool_2x2` as a Flax module (no parameters).

    Attributes:
        impl: `"xla"` or `"mask_vjp"`.
    """

    impl: PoolImpl = "xla"

    def __call__(self, x: Images) -> Images:
        """Pools `x` (NHWC) to `(N, H // 2, W // 2, C)`."""
        return max_pool_2x2(x, impl=self.impl)
