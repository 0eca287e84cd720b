"""A seconds-long run for the tests: 6 trajectories x 12 frames, 8 steps.

    python -m experiments.run --config=experiments/configs/test.py --workdir=/tmp/so3jax_test

Exercises every piece (generation, sharded train step, validation, checkpoint, resume)
on a tiny uniform-prism dataset; it learns nothing worth reading.
"""

from experiments.configs import default


def get_config():
    """Returns the test config."""
    config = default.get_config()
    generation = config.dataset.generation
    generation.preset = "uniform_prism"
    generation.num_trajectories = 10
    generation.num_frames = 12
    generation.num_workers = 1
    config.training.batch_size = 4
    config.training.seq_len = 4
    config.training.num_steps = 8
    config.training.log_every = 2
    config.training.eval_every = 4
    config.training.checkpoint_every = 4
    config.training.val_windows = 8
    config.eval.horizon = 3  # frames 9 .. 11 of the 12
    return config
