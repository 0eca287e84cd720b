"""The paper's uniform-density prism, J^-1 = diag(2.4, 0.71, 0.6).

    python -m datagen.generate --config=datagen/configs/uniform_prism.py --out_dir=data/uniform_prism

Produces 1000 x 100 frames at 28x28, MuJoCo physics, in about 10 s on 2 CPU cores.
The box is 4.10 : 2.06 : 1 (half-extents 0.756, 0.381, 0.184, mass 6.98): the uniform
box with exactly this J^-1. Initial momenta near the intermediate axis tumble.
"""

from datagen.configs import default


def get_config():
    """Returns the uniform prism config."""
    config = default.get_config()
    config.preset = "uniform_prism"
    return config
