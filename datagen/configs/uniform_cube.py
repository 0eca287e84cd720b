"""The paper's uniform-density cube, J^-1 = 3 I (unit cube of mass 2).

    python -m datagen.generate --config=datagen/configs/uniform_cube.py --out_dir=data/uniform_cube

Produces 1000 x 100 frames at 28x28, MuJoCo physics, in about 10 s on 2 CPU cores.
The angular momentum and velocity are constant in the body frame (a spherical top).
"""

from datagen.configs import default


def get_config():
    """Returns the uniform cube config."""
    config = default.get_config()
    config.preset = "uniform_cube"
    return config
