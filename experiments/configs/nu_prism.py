"""The paper's model and recipe on the non-uniform prism dataset (datagen preset `nu_prism`).

    python -m experiments.run --config=experiments/configs/nu_prism.py --workdir=runs/nu_prism

Paper hyper-parameters (see default.py): seed 17, batch 256, seq_len 10, 1000 epochs;
the reference schedule, GPU-sized. Generates the 1000 x 100-frame dataset first when
it is not on disk.
"""

from experiments.configs import default


def get_config():
    """Returns the non-uniform prism config."""
    config = default.get_config()
    config.dataset.generation.preset = "nu_prism"
    return config
