"""A rigid 3D body as Gaussian splats, rendered through the datasets' camera and light.

The body is ``K`` isotropic Gaussian splats fixed in the body frame, each with a mean
``mu_k``, a size ``sigma_k``, a colour ``c_k = sigmoid(.)``, an opacity
``a_k = sigmoid(.)`` and a normal ``n_k``. At orientation ``R`` (body to world, the
convention of `so3jax.so3`) splat ``k`` sits at ``p_k = R mu_k`` and is projected by the
datagen camera (on world +z at ``distance``, looking down -z, vertical field of view
``fovy``; image right is +x, image up is +y)::

    depth_k = distance - p_k.z,   (u_k, v_k) = f (p_k.x, p_k.y) / depth_k,   f = 1 / tan(fovy / 2)

in normalised device coordinates (the image spans [-1, 1] on both axes). Its footprint
on pixel ``x`` is ``alpha_k(x) = a_k exp(-|x - (u_k, v_k)|^2 / (2 s_k^2))`` with
``s_k = f sigma_k / depth_k``. Splats are composited front to back after sorting by
depth, over a black background::

    I(x) = sum_k T_k(x) alpha_k(x) shade_k c_k,   T_k(x) = prod_{j nearer than k} (1 - alpha_j(x))

and shaded by the scene's headlight, ``shade_k = 0.35 + 0.65 max(0, (R n_k).z)`` (the
datagen scene's ambient and the diffuse of its light along the view axis).

Everything is dense (pixels x splats), which is cheap on a CPU where gathers and
scatters are not: rendering 4,608 poses at 14x14 with 128 splats takes 1.3 s on 2 cores.
The body is one fixed 3D object in its own frame, so, unlike a free decoder, it cannot
explain a wrong assignment of poses by drawing a different picture for each: that is
what lets `so3jax.pose_search` find the poses from pixels.
"""

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from so3jax.typing import Rotation

AMBIENT = 0.35
DIFFUSE = 0.65
# An opaque splat still lets this much through, which keeps log(1 - alpha) finite.
MAX_ALPHA = 0.995

Image = Float[Array, "*batch height width 3"]


class SplatBody(NamedTuple):
    """The learned parameters of a splat body (unconstrained; see the module docstring).

    Attributes:
      means: ``(K, 3)`` splat centres in the body frame.
      log_sizes: ``(K,)`` log of each splat's standard deviation ``sigma_k``.
      colour_logits: ``(K, 3)`` ``c_k = sigmoid(colour_logits)``.
      opacity_logits: ``(K,)`` ``a_k = sigmoid(opacity_logits)``.
      normals: ``(K, 3)`` unnormalised normals in the body frame.
    """

    means: jax.Array
    log_sizes: jax.Array
    colour_logits: jax.Array
    opacity_logits: jax.Array
    normals: jax.Array


@dataclasses.dataclass(frozen=True)
class Camera:
    """The datasets' pinhole camera (``metadata.json`` ``camera``).

    Attributes:
      distance: distance of the camera from the body's centre, along world +z.
      fovy_degrees: vertical field of view.
    """

    distance: float
    fovy_degrees: float = 30.0

    @property
    def focal(self) -> float:
        """``1 / tan(fovy / 2)``: normalised device coordinates per unit of ``x / depth``."""
        return 1.0 / math.tan(math.radians(self.fovy_degrees) / 2.0)

    @classmethod
    def from_metadata(cls, metadata) -> "Camera":
        """The camera of a dataset's metadata (``camera.position`` and ``fovy_degrees``).

        Raises:
          ValueError: the metadata has no camera on the +z axis.
        """
        camera = metadata.get("camera")
        if not camera or "position" not in camera:
            raise ValueError("the dataset's metadata.json has no 'camera' entry (position, fovy_degrees)")
        x, y, z = (float(v) for v in camera["position"])
        if abs(x) > 1e-9 or abs(y) > 1e-9 or not z > 0:
            raise ValueError(f"metadata.json camera.position must be on the +z axis, got {camera['position']}")
        return cls(distance=z, fovy_degrees=float(camera.get("fovy_degrees", 30.0)))


def init_splat_body(num_splats: int, *, key: jax.Array, extent: float = 0.5, size: float = 0.12) -> SplatBody:
    """A random cloud: means uniform in ``[-extent, extent]^3``, one size, random colours and normals.

    Args:
      num_splats: ``K``.
      key: PRNG key.
      extent: half side of the cube the means are drawn from.
      size: every splat's initial ``sigma``.

    Returns:
      The `SplatBody`.
    """
    mean_key, colour_key, normal_key = jax.random.split(key, 3)
    return SplatBody(
        means=jax.random.uniform(mean_key, (num_splats, 3), minval=-extent, maxval=extent),
        log_sizes=jnp.full((num_splats,), math.log(size)),
        colour_logits=jax.random.normal(colour_key, (num_splats, 3)),
        opacity_logits=jnp.full((num_splats,), 2.0),
        normals=jax.random.normal(normal_key, (num_splats, 3)),
    )


def pixel_grid(image_size: int) -> Float[Array, "pixels 2"]:
    """Pixel centres in normalised device coordinates, row-major from the top-left.

    Row ``i`` is at ``y = 1 - (2 i + 1) / size`` (row 0 is the top, image up is +y) and
    column ``j`` at ``x = (2 j + 1) / size - 1``.
    """
    centres = (2.0 * jnp.arange(image_size) + 1.0) / image_size - 1.0
    y, x = jnp.meshgrid(-centres, centres, indexing="ij")
    return jnp.stack([x.ravel(), y.ravel()], axis=-1)


def render(body: SplatBody, rotation: Rotation, camera: Camera, image_size: int) -> Image:
    """The image of the body at one orientation (module docstring).

    Args:
      body: the splats.
      rotation: ``(3, 3)`` body to world.
      camera: the camera.
      image_size: side of the square image in pixels.

    Returns:
      ``(image_size, image_size, 3)`` RGB in [0, 1].
    """
    points = body.means @ rotation.T
    depth = camera.distance - points[:, 2]
    order = jnp.argsort(depth)  # front to back
    centres = camera.focal * points[:, :2] / depth[:, None]
    sizes = camera.focal * jnp.exp(body.log_sizes) / depth
    normals = body.normals / (jnp.linalg.norm(body.normals, axis=-1, keepdims=True) + 1e-9)
    shade = AMBIENT + DIFFUSE * jnp.maximum(0.0, normals @ rotation[2])
    colours = jax.nn.sigmoid(body.colour_logits) * shade[:, None]
    opacity = jax.nn.sigmoid(body.opacity_logits)
    centres, sizes, colours, opacity = centres[order], sizes[order], colours[order], opacity[order]
    pixels = pixel_grid(image_size)
    squared = jnp.sum((pixels[:, None, :] - centres[None, :, :]) ** 2, axis=-1)
    alpha = jnp.minimum(opacity * jnp.exp(-0.5 * squared / sizes**2), MAX_ALPHA)
    log_through = jnp.log1p(-alpha)
    transmittance = jnp.exp(jnp.cumsum(log_through, axis=-1) - log_through)  # exclusive product
    image = (transmittance * alpha) @ colours
    return image.reshape(image_size, image_size, 3)


def render_many(
    body: SplatBody, rotations: Float[Array, "n 3 3"], camera: Camera, image_size: int, *, chunk: int = 256
) -> Float[Array, "n height width 3"]:
    """`render` at many orientations, ``chunk`` at a time (bounds the pixels x splats arrays).

    Args:
      body: the splats.
      rotations: ``(n, 3, 3)``.
      camera: the camera.
      image_size: side of the images.
      chunk: orientations rendered together.

    Returns:
      ``(n, image_size, image_size, 3)``.
    """
    count = rotations.shape[0]
    padded = -count % chunk
    rotations = jnp.concatenate([rotations, jnp.broadcast_to(jnp.eye(3, dtype=rotations.dtype), (padded, 3, 3))])
    blocks = rotations.reshape(-1, chunk, 3, 3)
    images = jax.lax.map(jax.vmap(lambda r: render(body, r, camera, image_size)), blocks)
    return images.reshape(-1, image_size, image_size, 3)[:count]


def downsample(images: Image, factor: int) -> Image:
    """Mean of each ``factor x factor`` block of pixels (the size must divide)."""
    *batch, height, width, channels = images.shape
    if height % factor or width % factor:
        raise ValueError(f"downsample factor {factor} must divide the image size {height}x{width}")
    blocks = images.reshape(*batch, height // factor, factor, width // factor, factor, channels)
    return blocks.mean(axis=(-4, -2))
