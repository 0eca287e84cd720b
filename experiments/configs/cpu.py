"""The CPU-budget recipe of issue 5 on any of the four datasets: the four-dataset tables.

    python -m experiments.run --config=experiments/configs/cpu.py:uniform_prism --workdir=runs/cpu/uniform_prism/model
    python -m experiments.run --config=experiments/configs/lstm.py:cpu/uniform_prism --workdir=runs/cpu/uniform_prism/lstm
    python -m experiments.run --config=experiments/configs/neural_ode.py:cpu/uniform_prism --workdir=...
    python -m experiments.evaluate --workdir=runs/cpu/uniform_prism/model

(`experiments/cpu_tables.sh` runs every dataset and method.) The dataset argument is one
of `PRESETS`; each is the paper-size 1000 x 100-frame dataset of that datagen preset. The
recipe is uniform_prism_cpu.py's (issue 4) with the levers of BUILD_NOTES.md, "Learning in
a CPU budget", that won on the validation split of the uniform prism.
"""

from experiments.configs import uniform_prism_cpu

PRESETS = ("uniform_prism", "uniform_cube", "nu_prism", "nu_cube")


def get_config(preset: str = "uniform_prism"):
    """Returns the CPU recipe on the datagen preset ``preset``."""
    if preset not in PRESETS:
        raise ValueError(f"cpu.py: the dataset after ':' must be one of {PRESETS}, got {preset!r}")
    config = uniform_prism_cpu.get_config()
    config.dataset.generation.preset = preset
    # The one lever that won on validation (BUILD_NOTES.md, "Learning in a CPU budget"):
    # the paper's latent terms at a tenth of their weight. At full weight they pull the
    # latent toward standing still and cost the autoencoder its sharpness.
    config.loss_weights.latent_rotation = 0.1
    config.loss_weights.latent_momentum = 0.1
    config.loss_weights.energy = 0.01
    return config
