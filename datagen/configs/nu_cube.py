"""The cube with two point-symmetric pairs of dense inclusions: J non-diagonal, physical.

    python -m datagen.generate --config=datagen/configs/nu_cube.py --out_dir=data/nu_cube

Produces 1000 x 100 frames at 28x28, MuJoCo physics (inertia from the geoms), in about
10 s on 2 CPU cores. Looks exactly like the uniform cube; its principal axes are ~45
degrees off the cube's edges (BUILD_NOTES.md has J and the layout).
"""

from datagen.configs import default


def get_config():
    """Returns the non-uniform cube config."""
    config = default.get_config()
    config.preset = "nu_cube"
    return config
