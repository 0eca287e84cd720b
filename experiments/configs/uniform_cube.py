"""The paper's model and recipe on the uniform cube dataset (datagen preset `uniform_cube`).

    python -m experiments.run --config=experiments/configs/uniform_cube.py --workdir=runs/uniform_cube

Paper hyper-parameters (see default.py): seed 17, batch 256, seq_len 10, 1000 epochs;
the reference schedule, GPU-sized. Generates the 1000 x 100-frame dataset first when
it is not on disk.
"""

from experiments.configs import default


def get_config():
    """Returns the uniform cube config."""
    config = default.get_config()
    config.dataset.generation.preset = "uniform_cube"
    return config
