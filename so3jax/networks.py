"""The encoder and decoder networks (Flax linen), after the paper's appendix tables.

Encoder: image ``(H, W, 3)`` in [0, 1] -> 6 numbers ``(u, v)``; the projection to SO(3)
(`so3jax.so3.gram_schmidt`) happens outside, in `so3jax.model`.

Decoder: the 6 numbers of `so3jax.so3.s2s2_from_rotation` -> image in [0, 1]. It sees the
rotation and nothing else: the paper's public decoder max-unpools with the pooling indices
of the encoder applied to the ground-truth frame it is predicting (BUILD_NOTES.md,
"The paper's errata"). Here the unpooling is a nearest-neighbour upsampling, so a predicted
frame is a function of its predicted rotation alone. The leaky variant exists only to
measure how much of the paper's figures that leak explains: ``Encoder(...,
return_pool_masks=True)`` returns the one-hot argmax masks of its two max-pools and
``Decoder(..., pool_masks=masks)`` max-unpools with them (mirror decoder only);
`so3jax.model` opts in with ``ModelSpec.unpool_with_ground_truth_indices``.

Shapes at 28 x 28 (valid 3x3 convolutions): 28 -> 26 -> 24 -> pool 12 -> 10 -> 8 -> pool 4,
flatten 32 * 4 * 4 = 512. Any ``H = W`` with ``H % 4 == 0`` works (32 -> 5 x 5, 64 -> 13 x 13);
the "mirror" decoder inverts those shapes exactly.

The "ray" decoder (not the paper's; an option for learning on a CPU budget) is a per-pixel MLP on the
pixel's viewing ray written in the body frame (`body_frame_rays`): the same network,
applied at every pixel, maps the ray's point ``R^T (x, y, 0)`` and the view axis
``R^T e_z`` to a colour. A fixed camera and light seeing a rigid body make every pixel
exactly such a function (the perspective ray through ``(x, y)`` and the light along the
view axis are both fixed combinations of those two vectors), so the decoder can
represent the renderer itself and nothing that is not rigid. It also inherits the
renderer's symmetry: rolling ``R`` by 90 degrees about the view axis rotates the decoded
image by 90 degrees, exactly (tested).
"""

from typing import Literal, get_args

import flax.linen as nn
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from so3jax import so3
from so3jax.layers import Conv3x3, ConvImpl, MaxPool2x2, PoolImpl, elu, max_pool_argmax_mask

Images = Float[Array, "batch height width 3"]
Latents = Float[Array, "batch 6"]

DecoderKind = Literal["mirror", "ray"]
DECODER_KINDS = get_args(DecoderKind)
# The paper's decoder table: its two hidden layers before the spatial map.
PAPER_DECODER_HIDDEN = (84, 120)


def image_size_problem(image_size: int, decoder_kind: str) -> str | None:
    """Why a decoder cannot make frames of this side, or None when it can.

    The mirror decoder unpools through the encoder's two 2x2 poolings exactly, so it needs
    a multiple of 4 from 20 (28 is the paper's); the upsample decoder starts at a quarter
    of the side, so it needs a multiple of 4; the ray decoder takes any side.

    Args:
      image_size: height (= width) of the frames.
      decoder_kind: one of `DECODER_KINDS`.

    Returns:
      A phrase for a message, or None.
    """
    if decoder_kind == "mirror" and (image_size < 20 or image_size % 4):
        return f"the mirror decoder (the paper's) needs a multiple of 4 from 20 (20, 24, 28, 32, ...), not {image_size}"
    if decoder_kind == "upsample" and image_size % 4:
        return f"the upsample decoder needs a multiple of 4, not {image_size}"
    return None


def encoder_feature_size(image_size: int) -> int:
    """Side of the encoder's last feature map: two (conv, conv, pool) blocks of VALID convs.

    Args:
      image_size: height (= width) of the input image.

    Returns:
      Side length after the second pooling (4 for 28).

    Raises:
      ValueError: the size does not survive the encoder or the mirror decoder exactly.
    """
    if image_size_problem(image_size, "mirror") is not None:
        raise ValueError(f"image_size must be a multiple of 4 and at least 20, got {image_size}")
    return ((image_size - 4) // 2 - 4) // 2


def _batch_norm(train: bool) -> nn.BatchNorm:
    # PyTorch's BatchNorm momentum 0.1 is Flax's 0.9 (Flax weights the old average).
    return nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-5)


def _upsample_nearest_2x(x: jax.Array) -> jax.Array:
    return jnp.repeat(jnp.repeat(x, 2, axis=-3), 2, axis=-2)


def _block_elu(conv_impl: ConvImpl):
    # The convolution blocks' ELU: with the CPU gradients, one whose backward reads its
    # output (the next convolution's input, kept anyway) rather than its input.
    impl = "output_vjp" if conv_impl == "matmul_vjp" else "xla"
    return lambda x: elu(x, impl=impl)


class _EncoderBlock(nn.Module):
    """conv, ELU, conv, ELU, max-pool: per-example, so it may run in chunks (`_per_example`).

    With ``with_mask`` it also returns the pool's one-hot argmax mask (no gradient).
    """

    features: int
    conv_impl: ConvImpl
    pool_impl: PoolImpl
    with_mask: bool = False

    @nn.compact
    def __call__(self, carry, x):
        act = _block_elu(self.conv_impl)
        x = act(Conv3x3(self.features, "VALID", impl=self.conv_impl)(x))
        x = act(Conv3x3(self.features, "VALID", impl=self.conv_impl)(x))
        pooled = MaxPool2x2(impl=self.pool_impl)(x)
        if self.with_mask:
            return carry, (pooled, jax.lax.stop_gradient(max_pool_argmax_mask(x)))
        return carry, pooled


class _MirrorDecoderBlock(nn.Module):
    """upsample, ELU, FULL conv, ELU, FULL conv: the mirror of `_EncoderBlock`, per-example.

    (The first ELU is applied before the upsampling, which gives the same values; without
    a mask the upsampling and the first convolution are one `so3jax.layers.upsample_conv2d`.)

    A stride-1 VALID transposed 3x3 convolution is a VALID convolution of the input
    padded by 2 ("FULL"): same function class, faster gradients on CPU. Given
    ``(x, mask)`` instead of ``x`` it max-unpools: the upsampled values are kept only at
    the mask's argmax positions (the paper's public decoder).
    """

    features: tuple[int, int]
    conv_impl: ConvImpl

    @nn.compact
    def __call__(self, carry, inputs):
        x, mask = inputs if isinstance(inputs, tuple) else (inputs, None)
        # elu(up(x) * mask) = up(elu(x)) * mask, since ELU is elementwise, upsampling copies
        # and elu(0) = 0: the same values, with ELU on a quarter of the pixels.
        act = _block_elu(self.conv_impl)
        x = act(x)
        if mask is None:
            # The upsampling and the convolution as one (polyphase with the matmul_vjp impl).
            x = Conv3x3(self.features[0], "FULL", impl=self.conv_impl, upsample=True)(x)
        else:
            x = Conv3x3(self.features[0], "FULL", impl=self.conv_impl)(_upsample_nearest_2x(x) * mask)
        return carry, Conv3x3(self.features[1], "FULL", impl=self.conv_impl)(act(x))


def pixel_coordinates(image_size: int) -> Float[Array, "h w 2"]:
    """``(x, y)`` of each pixel centre in [-1, 1]: x to the image's right, y up (row 0 on top)."""
    centres = (2.0 * jnp.arange(image_size) + 1.0) / image_size - 1.0
    x, y = jnp.meshgrid(centres, -centres, indexing="xy")
    return jnp.stack([x, y], axis=-1)


def body_frame_rays(rotations: Float[Array, "n 3 3"], image_size: int) -> tuple[jax.Array, jax.Array]:
    """Each pixel's viewing ray in the body frame of ``R`` (body -> camera/world).

    The camera frame is the world's (BUILD_NOTES.md, "Scene and frame convention"):
    image right = +x, image up = +y, the camera on +z looking down -z.

    Args:
      rotations: ``(n, 3, 3)`` body-to-world rotations.
      image_size: side of the image.

    Returns:
      ``(points, axes)``, both ``(n, H, W, 3)``: ``R^T (x, y, 0)`` for the pixel's
      ``(x, y)`` of `pixel_coordinates`, and the view axis ``R^T e_z`` (the same at every
      pixel). The perspective ray through the pixel is ``{c R^T e_z + s (k R^T (x, y, 0)
      - R^T e_z)}`` for the camera's constants ``c`` and ``k``.
    """
    coordinates = pixel_coordinates(image_size)
    rows = rotations[:, None, None]  # R^T v = sum_i v_i R[i, :]
    points = coordinates[..., 0:1] * rows[..., 0, :] + coordinates[..., 1:2] * rows[..., 1, :]
    axes = jnp.broadcast_to(rows[..., 2, :], points.shape)
    return points, axes


def fourier_features(x: jax.Array, octaves: int) -> jax.Array:
    """``x`` followed by ``sin(2^k pi x)`` and ``cos(2^k pi x)``, ``k < octaves``, on the last axis."""
    if octaves <= 0:
        return x
    angles = jnp.pi * x[..., None, :] * (2.0 ** jnp.arange(octaves))[:, None]
    features = [x, jnp.sin(angles).reshape(*x.shape[:-1], -1), jnp.cos(angles).reshape(*x.shape[:-1], -1)]
    return jnp.concatenate(features, axis=-1)


class _RayBlock(nn.Module):
    """The "ray" decoder's per-pixel MLP (module docstring); per-example, so it may chunk."""

    image_size: int
    width: int
    depth: int
    octaves: int

    @nn.compact
    def __call__(self, carry, latents):
        rotations = so3.gram_schmidt(latents[..., :3], latents[..., 3:])
        x = fourier_features(jnp.concatenate(body_frame_rays(rotations, self.image_size), axis=-1), self.octaves)
        for _ in range(self.depth):
            x = nn.elu(nn.Dense(self.width)(x))
        return carry, nn.Dense(3)(x)


def chunk_layout(count: int, chunk_size: int) -> tuple[int, int]:
    """``(number, size)`` of the balanced chunks `_per_example` runs ``count`` examples in.

    As many chunks as chunks of ``chunk_size`` need, each the count over that number
    rounded up, so the zero padding is less than one example a chunk: 608 images in 8
    chunks of 76 (not 80, with 32 padding images).
    """
    number = -(-count // chunk_size)
    return number, -(-count // number)


def _per_example(block: type[nn.Module], x: jax.Array, chunk_size: int, name: str, **fields) -> jax.Array:
    """Applies a per-example block to ``x``, in chunks of ``chunk_size`` examples if > 0.

    The blocks hold no batch norm, so chunking changes nothing but the order of work: the
    result and its gradients equal the one-shot application (tested). On CPU it keeps a
    chunk's activations in cache (train step at batch 256: 367 -> 521 images/s, BUILD_NOTES.md).
    The parameters are broadcast to every chunk (`nn.scan`), so both paths have the same
    parameter tree. The chunks are balanced (`chunk_layout`); the last is padded with
    zeros, which are dropped afterwards.
    """
    count = jax.tree.leaves(x)[0].shape[0]
    if chunk_size <= 0 or count <= chunk_size:
        return block(name=name, **fields)(None, x)[1]
    num_chunks, chunk_size = chunk_layout(count, chunk_size)

    def to_chunks(leaf):
        padded = jnp.concatenate([leaf, jnp.zeros((num_chunks * chunk_size - count, *leaf.shape[1:]), leaf.dtype)])
        return padded.reshape(num_chunks, chunk_size, *leaf.shape[1:])

    scanned = nn.scan(block, variable_broadcast="params", split_rngs={"params": False}, length=num_chunks)
    _, outputs = scanned(name=name, **fields)(None, jax.tree.map(to_chunks, x))
    return jax.tree.map(lambda leaf: leaf.reshape(num_chunks * chunk_size, *leaf.shape[2:])[:count], outputs)


class Encoder(nn.Module):
    """Image -> R^6 (the paper's encoder table, with its channel typos fixed).

    Attributes:
      conv_impl: how the 3x3 convolutions are computed (`so3jax.layers`: same
        mathematics, ``"matmul_vjp"`` has faster CPU gradients).
      pool_impl: how the 2x2 max-pools are computed.
      chunk_size: run the convolution blocks over chunks of this many images (0: all
        at once); same results, better cache use on CPU.
    """

    conv_impl: ConvImpl = "xla"
    pool_impl: PoolImpl = "xla"
    chunk_size: int = 0

    @nn.compact
    def __call__(self, images: Images, *, train: bool, return_pool_masks: bool = False):
        """Encodes a batch of images.

        Args:
          images: ``(B, H, W, 3)`` float images in [0, 1].
          train: use batch statistics (and update the running ones) when True.
          return_pool_masks: also return the argmax masks of the two max-pools.

        Returns:
          ``(B, 6)``: the unnormalised ``(u, v)`` of each image; with
          ``return_pool_masks`` the pair ``(latents, (mask_0, mask_1))``, masks of the
          pre-pool shapes (``(B, 24, 24, 16)`` and ``(B, 8, 8, 32)`` at 28 x 28).
        """
        x, masks = images, []
        for index, features in enumerate((16, 32)):
            x = _per_example(
                _EncoderBlock, x, self.chunk_size, f"block_{index}",
                features=features, conv_impl=self.conv_impl, pool_impl=self.pool_impl, with_mask=return_pool_masks,
            )  # fmt: skip
            if return_pool_masks:
                x, mask = x
                masks.append(mask)
            x = _batch_norm(train)(x)
        x = x.reshape(x.shape[0], -1)
        x = _batch_norm(train)(nn.elu(nn.Dense(120)(x)))
        x = nn.elu(nn.Dense(84)(x))
        latents = nn.Dense(6)(x)
        return (latents, tuple(masks)) if return_pool_masks else latents


class Decoder(nn.Module):
    """(u, v) in R^6 -> image in [0, 1], from the rotation alone.

    Attributes:
      image_size: side of the output image.
      kind: ``"mirror"`` inverts the encoder's shapes (nearest upsampling in place of
        max-unpooling, stride-1 transposed convolutions as full-padding convolutions);
        ``"ray"`` is the per-pixel MLP on body-frame rays (module docstring).
      conv_impl: how the 3x3 convolutions are computed, as in `Encoder`.
      chunk_size: as in `Encoder` (the mirror and ray decoders' per-example blocks).
      ray_width: hidden units of each layer of the ray decoder.
      ray_depth: hidden layers of the ray decoder.
      ray_octaves: Fourier features of the ray decoder's inputs (`fourier_features`; 0: none).
      input_octaves: Fourier features of the mirror decoder's six inputs (`fourier_features`;
        0: none, the paper's). A small MLP of a 6-number input is a smooth function of it
        (the spectral bias of Tancik et al. 2020), and a face's edge moves across a pixel
        for a small turn; the octaves let the first layer see such turns.
      hidden: the mirror decoder's two hidden layers before its spatial map (the paper's
        84 and 120).
    """

    image_size: int = 28
    kind: DecoderKind = "mirror"
    conv_impl: ConvImpl = "xla"
    chunk_size: int = 0
    ray_width: int = 64
    ray_depth: int = 3
    ray_octaves: int = 0
    input_octaves: int = 0
    hidden: tuple[int, int] = PAPER_DECODER_HIDDEN

    @nn.compact
    def __call__(self, latents: Latents, *, train: bool, pool_masks=None) -> Images:
        """Decodes a batch of latent vectors.

        Args:
          latents: ``(B, 6)``, the first two columns of each rotation.
          train: use batch statistics (and update the running ones) when True.
          pool_masks: None (decode from the latent alone), or the encoder's
            ``(mask_0, mask_1)`` of some images to max-unpool with (the paper's leaky
            decoder; mirror kind only).

        Returns:
          ``(B, image_size, image_size, 3)`` images in [0, 1].
        """
        if pool_masks is not None and self.kind != "mirror":
            raise ValueError(f"max-unpooling with pool masks needs the 'mirror' decoder, got kind {self.kind!r}")
        if (self.input_octaves or tuple(self.hidden) != PAPER_DECODER_HIDDEN) and self.kind != "mirror":
            raise ValueError(f"input_octaves and hidden are fields of the 'mirror' decoder, got kind {self.kind!r}")

        if self.kind == "ray":
            fields = dict(
                image_size=self.image_size, width=self.ray_width, depth=self.ray_depth, octaves=self.ray_octaves
            )
            return nn.sigmoid(_per_example(_RayBlock, latents, self.chunk_size, "rays", **fields))

        x = nn.elu(nn.Dense(self.hidden[0])(fourier_features(latents, self.input_octaves)))
        x = nn.elu(_batch_norm(train)(nn.Dense(self.hidden[1])(x)))
        if self.kind == "mirror":
            side = encoder_feature_size(self.image_size)
            x = nn.Dense(32 * side * side)(x).reshape(-1, side, side, 32)
            x = _batch_norm(train)(x)
            block = dict(conv_impl=self.conv_impl)
            # The mirror of the encoder: block_0 unpools the encoder's second pool, block_1 its first.
            inputs = x if pool_masks is None else (x, pool_masks[1])
            x = _per_example(_MirrorDecoderBlock, inputs, self.chunk_size, "block_0", features=(32, 16), **block)
            x = _batch_norm(train)(x)
            inputs = x if pool_masks is None else (x, pool_masks[0])
            x = _per_example(_MirrorDecoderBlock, inputs, self.chunk_size, "block_1", features=(16, 3), **block)
        else:
            raise ValueError(f"decoder kind must be one of {DECODER_KINDS}, got {self.kind!r}")
        return nn.sigmoid(x)
