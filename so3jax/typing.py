"""Shape aliases used in signatures across so3jax (jaxtyping), kept in one place.

`*batch` means any number of leading batch axes; every function here is written for a
single example and broadcasts or is `jax.vmap`-ed over those axes.
"""

from jaxtyping import Array, Float

Scalar = Float[Array, "*batch"]
Vector3 = Float[Array, "*batch 3"]
Quaternion = Float[Array, "*batch 4"]
Matrix3 = Float[Array, "*batch 3 3"]
Rotation = Float[Array, "*batch 3 3"]
Matrix4 = Float[Array, "*batch 4 4"]
InertiaParams = Float[Array, "*batch 6"]

__all__ = ["Array", "Float", "InertiaParams", "Matrix3", "Matrix4", "Quaternion", "Rotation", "Scalar", "Vector3"]
