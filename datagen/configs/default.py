"""The embedded default: the paper's uniform cube, full size.

    python -m datagen.generate --config=datagen/configs/default.py --out_dir=data/uniform_cube

Produces 1000 trajectories x 100 frames of 28x28 RGB (235 MB) simulated by MuJoCo
(RK4, dt = 1e-3, |Pi0| = 50), in about 10 s on 2 CPU cores with Mesa's llvmpipe
(BUILD_NOTES.md, "Datagen"). Every other config imports this one and overrides a few
fields; any field can be overridden on the command line, e.g.
``--config.num_trajectories=8 --config.image_size=64``.

A box of your own is ``preset = "custom"`` with the ``body`` fields
(`datagen.custom_body` has their meaning and checks)::

    python -m datagen.generate --config=datagen/configs/default.py --config.preset=custom \
        --config.body.half_extents=0.6,0.4,0.2 --config.body.inclusions='0.3,0.2,0.1,2.0,0.1' --out_dir=DIR

Every other preset refuses ``body`` fields set away from their defaults.
"""

import ml_collections


def get_config() -> ml_collections.ConfigDict:
    """Returns the default dataset config."""
    config = ml_collections.ConfigDict()
    # Which body and inertia (datagen.scene.PRESETS, or "custom": config.body) and which physics.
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
    # The body of preset "custom" (only that preset reads these; the others refuse them set).
    config.body = ml_collections.ConfigDict()
    # (a, b, c) along body x, y, z; "--config.body.half_extents=0.6,0.4,0.2" on the command line.
    config.body.half_extents = (0.5, 0.5, 0.5)
    # Sphere pairs at +p and -p: "x,y,z,excess_mass,radius", ";" between pairs, "" none.
    # excess_mass is each sphere's, beyond the matrix it displaces, per unit matrix mass.
    config.body.inclusions = ""
    # All masses are scaled so that tr J is this; 1.0 is the uniform cube's (a thin body
    # then spins faster than the presets' bodies, and datagen warns with the trace to use).
    config.body.inertia_trace = 1.0
    return config
