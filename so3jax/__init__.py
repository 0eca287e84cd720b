"""so3jax: interpretable rigid-body dynamics on SO(3), learned from images, in JAX.

Modules:
  so3       rotations, the S2xS2 map, quaternions, exp/log, angular velocity
  dynamics  the Lie-Poisson (Euler) equations and their diffrax rollout
  inertia   SPD parameterisation of inertia tensors and their physical validation
"""

from so3jax import dynamics, inertia, so3

__version__ = "0.1.0"
__all__ = ["dynamics", "inertia", "so3"]
