"""The embedded default: the paper's uniform cube, full size.

    python -m datagen.generate --config=datagen/configs/default.py --out_dir=data/uniform_cube

Produces 1000 trajectories x 100 frames of 28x28 RGB (235 MB) simulated by MuJoCo
(RK4, dt = 1e-3, |Pi0| = 50), in about 10 s on 2 CPU cores with Mesa's llvmpipe
(BUILD_NOTES.md, "Datagen"). Every other config imports this one and overrides a few
fields; any field can be overridden on the command line, e.g.
``--config.num_trajectories=8 --config.image_size=64``.
"""

import ml_collections


def get_config() -> ml_collections.ConfigDict:
    """Returns the default dataset config."""
    config = ml_collections.ConfigDict()
    # Which body and inertia (datagen.scene.PRESETS) and which physics.
    config.preset = "uniform_cube"
    config.simulator = "mujoco"  # or "lie_poisson" (so3jax.dynamics.rollout)
    # The paper: N = 1000 trajectories of T = 100 frames, dt = 1e-3, |Pi0| = 50.
    config.num_trajectories = 1000
    config.num_frames = 100
    config.dt = 1e-3
    # RK4 steps a frame interval; 1 keeps the relative energy drift under ~1e-7 over
    # 100 frames, 4 under ~2e-10 (BUILD_NOTES.md).
    config.substeps = 1
    config.angular_momentum_norm = 50.0
    # Trajectory i draws its initial condition from SeedSequence(seed).spawn(N)[i].
    config.seed = 0
    config.image_size = 28
    # Render processes (and MuJoCo rollout threads); 0 means one a CPU core. The output
    # bytes do not depend on it.
    config.num_workers = 0
    # Integrate an indefinite J^-1 (the paper's non-uniform cube) with a warning
    # instead of refusing it; Lie-Poisson simulator only.
    config.allow_nonphysical_inertia = False
    return config
