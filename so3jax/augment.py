"""The camera-roll symmetry of the datasets: an image rolled in its plane is another valid frame.

The camera looks down world -z with image right +x and image up +y, so a rotation of
the world about z by ``theta`` turns the whole picture about its centre, counter-clockwise
for ``theta > 0``. A frame of the body at ``R`` rolled by ``theta`` is therefore (up to
resampling, and exactly so for the body's silhouette within the frame's inscribed disc)
the frame at ``R_z(theta) R``::

    roll_theta(I_R)(x) = I_R(R_z(-theta) x) = I_{R_z(theta) R}(x)

Lighting is along the view axis and the background is black, so nothing else changes.
Every trajectory rolled by any constant angle is another trajectory of the same body with
the same body-frame momenta: free training data for an encoder (`roll_images`,
`roll_rotations`).
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from so3jax.typing import Rotation


def rotation_about_z(angle: Float[Array, "*batch"]) -> Rotation:
    """``R_z(angle)``: counter-clockwise about world +z."""
    cos, sin = jnp.cos(angle), jnp.sin(angle)
    zero, one = jnp.zeros_like(angle), jnp.ones_like(angle)
    return jnp.stack(
        [jnp.stack([cos, -sin, zero], -1), jnp.stack([sin, cos, zero], -1), jnp.stack([zero, zero, one], -1)], -2
    )


def roll_image(image: Float[Array, "h w c"], angle: Float[Array, ""]) -> Float[Array, "h w c"]:
    """One image rolled counter-clockwise by ``angle`` about its centre (bilinear, black outside).

    Args:
      image: ``(h, w, c)`` with row 0 at the top.
      angle: radians.

    Returns:
      The rolled image.
    """
    height, width = image.shape[:2]
    rows, cols = jnp.meshgrid(
        jnp.arange(height, dtype=image.dtype), jnp.arange(width, dtype=image.dtype), indexing="ij"
    )
    # Image coordinates with +x right and +y up, centred; sample the source at R_z(-angle) x.
    x, y = cols - (width - 1) / 2.0, (height - 1) / 2.0 - rows
    cos, sin = jnp.cos(angle), jnp.sin(angle)
    source_x, source_y = cos * x + sin * y, -sin * x + cos * y
    source_rows, source_cols = (height - 1) / 2.0 - source_y, source_x + (width - 1) / 2.0

    def channel(plane):
        return jax.scipy.ndimage.map_coordinates(plane, [source_rows, source_cols], order=1, mode="constant", cval=0.0)

    return jnp.stack([channel(image[..., k]) for k in range(image.shape[-1])], axis=-1)


def roll_images(images: Float[Array, "n h w c"], angles: Float[Array, " n"]) -> Float[Array, "n h w c"]:
    """`roll_image` of each image by its own angle."""
    return jax.vmap(roll_image)(images, angles)


def roll_rotations(rotations: Rotation, angles: Float[Array, "*batch"]) -> Rotation:
    """``R_z(angle) R``: the orientation shown by a frame of ``R`` rolled by ``angle``."""
    return rotation_about_z(angles) @ rotations
