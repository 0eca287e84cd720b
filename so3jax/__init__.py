"""so3jax: interpretable rigid-body dynamics on SO(3), learned from images, in JAX.

Modules:
  so3       rotations, the S2xS2 map, quaternions, exp/log, angular velocity
  dynamics  the Lie-Poisson (Euler) equations and their diffrax rollout
  inertia   SPD parameterisation of inertia tensors and their physical validation
  data      dataset format and checked loader (load_dataset)
  model     encoder -> SO(3) -> Lie-Poisson rollout -> decoder, as pure functions
  train     the training loop (the one place a ConfigDict is read)
  splats, so3_grid, pose_search, trajectory_fit, augment, pose_init
            pose-first training: a splat body, an SO(3) grid, the EM pose search with a
            Viterbi path, rigid-body trajectory and J fits, the camera-roll symmetry, and
            the stages that start the model from the poses found
"""

import os

# Equinox (under diffrax) checks runtime errors with host callbacks, which keep XLA from
# caching compiled train steps on disk and cost time every step. With "nan", a failed
# solve (e.g. an adaptive solver out of steps) returns NaN instead, which the train loop's
# non-finite check reports with its step. Set EQX_ON_ERROR=raise to get the exception.
os.environ.setdefault("EQX_ON_ERROR", "nan")

from so3jax import data, dynamics, inertia, so3  # noqa: E402

__version__ = "0.1.0"
__all__ = ["data", "dynamics", "inertia", "so3"]
