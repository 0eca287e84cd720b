"""A tiny dataset for tests and smoke runs: 4 trajectories x 8 frames at 28x28.

    python -m datagen.generate --config=datagen/configs/tiny.py --out_dir=/tmp/tiny

Runs in a few seconds (mostly start-up) on one CPU core; the uniform prism, so frames
change visibly from step to step.
"""

from datagen.configs import default


def get_config():
    """Returns the tiny config."""
    config = default.get_config()
    config.preset = "uniform_prism"
    config.num_trajectories = 4
    config.num_frames = 8
    config.num_workers = 1
    return config
