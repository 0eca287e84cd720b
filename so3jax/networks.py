"""The encoder and decoder networks (Flax linen), after the paper's appendix tables.

Encoder: image ``(H, W, 3)`` in [0, 1] -> 6 numbers ``(u, v)``; the projection to SO(3)
(`so3jax.so3.gram_schmidt`) happens outside, in `so3jax.model`.

Decoder: the 6 numbers of `so3jax.so3.s2s2_from_rotation` -> image in [0, 1]. It sees the
rotation and nothing else: the paper's public decoder max-unpools with the pooling indices
of the encoder applied to the ground-truth frame it is predicting (PAPER_NOTES.md,
"information leak"). Here the unpooling is a nearest-neighbour upsampling, so a predicted
frame is a function of its predicted rotation alone. (The leaky variant, for the table
that measures the leak, is a separate opt-in of the evaluation issue.)

Shapes at 28 x 28 (valid 3x3 convolutions): 28 -> 26 -> 24 -> pool 12 -> 10 -> 8 -> pool 4,
flatten 32 * 4 * 4 = 512. Any ``H = W`` with ``H % 4 == 0`` works (32 -> 5 x 5, 64 -> 13 x 13);
the "mirror" decoder inverts those shapes exactly, the "upsample" decoder starts at
``H / 4`` and uses SAME convolutions (faster on CPU, see BUILD_NOTES.md).
"""

from typing import Literal

import flax.linen as nn
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from so3jax.layers import Conv3x3, ConvImpl, MaxPool2x2, PoolImpl

Images = Float[Array, "batch height width 3"]
Latents = Float[Array, "batch 6"]

DecoderKind = Literal["mirror", "upsample"]


def encoder_feature_size(image_size: int) -> int:
    """Side of the encoder's last feature map: two (conv, conv, pool) blocks of VALID convs.

    Args:
      image_size: height (= width) of the input image.

    Returns:
      Side length after the second pooling (4 for 28).

    Raises:
      ValueError: the size does not survive the encoder or the mirror decoder exactly.
    """
    if image_size < 20 or image_size % 4 != 0:
        raise ValueError(f"image_size must be a multiple of 4 and at least 20, got {image_size}")
    return ((image_size - 4) // 2 - 4) // 2


def _batch_norm(train: bool) -> nn.BatchNorm:
    # PyTorch's BatchNorm momentum 0.1 is Flax's 0.9 (Flax weights the old average).
    return nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-5)


def _upsample_nearest_2x(x: jax.Array) -> jax.Array:
    return jnp.repeat(jnp.repeat(x, 2, axis=-3), 2, axis=-2)


class _EncoderBlock(nn.Module):
    """conv, ELU, conv, ELU, max-pool: per-example, so it may run in chunks (`_per_example`)."""

    features: int
    conv_impl: ConvImpl
    pool_impl: PoolImpl

    @nn.compact
    def __call__(self, carry, x):
        x = nn.elu(Conv3x3(self.features, "VALID", impl=self.conv_impl)(x))
        x = nn.elu(Conv3x3(self.features, "VALID", impl=self.conv_impl)(x))
        return carry, MaxPool2x2(impl=self.pool_impl)(x)


class _MirrorDecoderBlock(nn.Module):
    """upsample, ELU, FULL conv, ELU, FULL conv: the mirror of `_EncoderBlock`, per-example.

    A stride-1 VALID transposed 3x3 convolution is a VALID convolution of the input
    padded by 2 ("FULL"): same function class, faster gradients on CPU.
    """

    features: tuple[int, int]
    conv_impl: ConvImpl

    @nn.compact
    def __call__(self, carry, x):
        x = nn.elu(_upsample_nearest_2x(x))
        x = nn.elu(Conv3x3(self.features[0], "FULL", impl=self.conv_impl)(x))
        return carry, Conv3x3(self.features[1], "FULL", impl=self.conv_impl)(x)


def _per_example(block: type[nn.Module], x: jax.Array, chunk_size: int, name: str, **fields) -> jax.Array:
    """Applies a per-example block to ``x``, in chunks of ``chunk_size`` examples if > 0.

    The blocks hold no batch norm, so chunking changes nothing but the order of work: the
    result and its gradients equal the one-shot application (tested). On CPU it keeps a
    chunk's activations in cache (train step at batch 256: 367 -> 521 images/s, BUILD_NOTES.md).
    The parameters are broadcast to every chunk (`nn.scan`), so both paths have the same
    parameter tree. The last chunk is padded with zeros, which are dropped afterwards.
    """
    count = x.shape[0]
    if chunk_size <= 0 or count <= chunk_size:
        return block(name=name, **fields)(None, x)[1]
    num_chunks = -(-count // chunk_size)
    padded = jnp.concatenate([x, jnp.zeros((num_chunks * chunk_size - count, *x.shape[1:]), x.dtype)])
    scanned = nn.scan(block, variable_broadcast="params", split_rngs={"params": False}, length=num_chunks)
    _, outputs = scanned(name=name, **fields)(None, padded.reshape(num_chunks, chunk_size, *x.shape[1:]))
    return outputs.reshape(num_chunks * chunk_size, *outputs.shape[2:])[:count]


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
    def __call__(self, images: Images, *, train: bool) -> Latents:
        """Encodes a batch of images.

        Args:
          images: ``(B, H, W, 3)`` float images in [0, 1].
          train: use batch statistics (and update the running ones) when True.

        Returns:
          ``(B, 6)``: the unnormalised ``(u, v)`` of each image.
        """
        x = images
        for index, features in enumerate((16, 32)):
            x = _per_example(
                _EncoderBlock, x, self.chunk_size, f"block_{index}",
                features=features, conv_impl=self.conv_impl, pool_impl=self.pool_impl,
            )  # fmt: skip
            x = _batch_norm(train)(x)
        x = x.reshape(x.shape[0], -1)
        x = _batch_norm(train)(nn.elu(nn.Dense(120)(x)))
        x = nn.elu(nn.Dense(84)(x))
        return nn.Dense(6)(x)


class Decoder(nn.Module):
    """(u, v) in R^6 -> image in [0, 1], from the rotation alone.

    Attributes:
      image_size: side of the output image.
      kind: ``"mirror"`` inverts the encoder's shapes (nearest upsampling in place of
        max-unpooling, stride-1 transposed convolutions as full-padding convolutions);
        ``"upsample"`` starts at ``image_size / 4`` with SAME convolutions.
      conv_impl: how the 3x3 convolutions are computed, as in `Encoder`.
      chunk_size: as in `Encoder` (the mirror decoder's convolution blocks).
    """

    image_size: int = 28
    kind: DecoderKind = "mirror"
    conv_impl: ConvImpl = "xla"
    chunk_size: int = 0

    @nn.compact
    def __call__(self, latents: Latents, *, train: bool) -> Images:
        """Decodes a batch of latent vectors.

        Args:
          latents: ``(B, 6)``, the first two columns of each rotation.
          train: use batch statistics (and update the running ones) when True.

        Returns:
          ``(B, image_size, image_size, 3)`` images in [0, 1].
        """

        def conv(features, padding):
            return Conv3x3(features, padding, impl=self.conv_impl)

        x = nn.elu(nn.Dense(84)(latents))
        x = nn.elu(_batch_norm(train)(nn.Dense(120)(x)))
        if self.kind == "mirror":
            side = encoder_feature_size(self.image_size)
            x = nn.Dense(32 * side * side)(x).reshape(-1, side, side, 32)
            x = _batch_norm(train)(x)
            block = dict(conv_impl=self.conv_impl)
            x = _per_example(_MirrorDecoderBlock, x, self.chunk_size, "block_0", features=(32, 16), **block)
            x = _batch_norm(train)(x)
            x = _per_example(_MirrorDecoderBlock, x, self.chunk_size, "block_1", features=(16, 3), **block)
        elif self.kind == "upsample":
            side = self.image_size // 4
            if side * 4 != self.image_size:
                raise ValueError(f"the upsample decoder needs image_size % 4 == 0, got {self.image_size}")
            x = nn.Dense(32 * side * side)(x).reshape(-1, side, side, 32)
            x = _batch_norm(train)(x)
            x = nn.elu(conv(32, "SAME")(x))
            x = nn.elu(conv(32, "SAME")(_upsample_nearest_2x(x)))
            x = _batch_norm(train)(x)
            x = nn.elu(conv(16, "SAME")(_upsample_nearest_2x(x)))
            x = conv(3, "SAME")(nn.elu(conv(16, "SAME")(x)))
        else:
            raise ValueError(f"decoder kind must be 'mirror' or 'upsample', got {self.kind!r}")
        return nn.sigmoid(x)
