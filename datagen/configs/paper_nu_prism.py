"""The paper's non-uniform prism J^-1, verbatim: positive definite but not a real body.

    python -m datagen.generate --config=datagen/configs/paper_nu_prism.py --out_dir=data/paper_nu_prism

Writes 1000 x 100 frames at 28x28 with the Lie-Poisson simulator in about 10 s on 2 CPU
cores, with a NonPhysicalInertiaWarning: J's principal moments (about 0.405, 1.260,
2.273) break J1 + J2 >= J3. MuJoCo's compiler refuses the tensor, so
``--config.simulator=mujoco`` is an error.
"""

from datagen.configs import default


def get_config():
    """Returns the paper's non-uniform prism config (Lie-Poisson simulator)."""
    config = default.get_config()
    config.preset = "paper_nu_prism"
    config.simulator = "lie_poisson"
    return config
