"""The paper's non-uniform cube J^-1, verbatim; it is indefinite, so this refuses by default.

    python -m datagen.generate --config=datagen/configs/paper_nu_cube.py --out_dir=data/paper_nu_cube

exits with so3jax.inertia's "not positive definite" error: the tensor's eigenvalues are
about -1.02, 0.76 and 6.0, and no mass distribution has it. To reproduce the paper's
dataset anyway (Lie-Poisson only; the "energy" is then an indefinite quadratic form)::

    python -m datagen.generate --config=datagen/configs/paper_nu_cube.py --out_dir=data/paper_nu_cube \
        --config.allow_nonphysical_inertia=True

which warns and writes 1000 x 100 frames at 28x28 in about 10 s on 2 CPU cores.
MuJoCo refuses the tensor in every case.
"""

from datagen.configs import default


def get_config():
    """Returns the paper's non-uniform cube config (Lie-Poisson simulator)."""
    config = default.get_config()
    config.preset = "paper_nu_cube"
    config.simulator = "lie_poisson"
    return config
