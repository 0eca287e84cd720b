"""The prism with two point-symmetric pairs of dense inclusions: J non-diagonal, physical.

    python -m datagen.generate --config=datagen/configs/nu_prism.py --out_dir=data/nu_prism

Produces 1000 x 100 frames at 28x28, MuJoCo physics (inertia from the geoms), in about
10 s on 2 CPU cores. Looks exactly like the uniform prism; its principal axes are
19-28 degrees off the edges (the thin axis resists tilting; BUILD_NOTES.md has J).
"""

from datagen.configs import default


def get_config():
    """Returns the non-uniform prism config."""
    config = default.get_config()
    config.preset = "nu_prism"
    return config
