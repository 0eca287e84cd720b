"""A CPU-sized run that shows the autoencoder learning: what `make run` does.

    python -m experiments.run --config=experiments/configs/quickstart.py --workdir=runs/quickstart
    python -m experiments.evaluate --workdir=runs/quickstart

Generates 200 uniform-prism trajectories x 100 frames (a few seconds), then trains
QUICKSTART_STEPS steps at batch 32 x 5 frames on the CPU (0.32 s a step on 2 idle cores)
and prints the reconstruction MSE of the val and test trajectories next to the mean-image
MSE; `make run` then evaluates the 30-step rollouts and writes the figures.
Departures from the paper's recipe, each chosen because it made the first minutes of
learning visible on a CPU (BUILD_NOTES.md, "Model"): time measured in frames (so pi and
the energy are O(0.1-1), not O(100-1e4), and do not swamp the image terms), an
autoencoder-only warm-up with a linear ramp of the other terms after it, and windows of 5
frames. Measured (2026-12-16): test reconstruction MSE 0.036 against 0.060 for the mean
training image; 30-step rollout MSE x 1e3 59.4 against 81.7 for repeating the last frame
(BUILD_NOTES.md, "Quickstart").
"""

from experiments.configs import default

QUICKSTART_STEPS = 1000


def get_config():
    """Returns the quickstart config."""
    config = default.get_config()
    generation = config.dataset.generation
    generation.preset = "uniform_prism"
    generation.num_trajectories = 200
    config.model.decoder_kind = "mirror"
    config.model.time_unit = "frames"
    config.recipe.ae_warmup_steps = 500
    config.recipe.dynamics_ramp_steps = 500
    config.training.batch_size = 32
    config.training.seq_len = 5
    config.training.num_steps = QUICKSTART_STEPS
    config.training.log_every = 50
    config.training.eval_every = 250
    config.training.checkpoint_every = 250
    config.training.val_windows = 256
    return config
