"""The paper's LSTM baseline on a dataset config's data, backbone and budget.

    python -m experiments.run --config=experiments/configs/lstm.py:cpu/uniform_prism --workdir=runs/cpu/uniform_prism/lstm

Three LSTM layers of 50 units on the 6-d latent (so3jax/baselines.py), trained on L_ae,
L_dyn and the latent MSE, teacher-forced one step ahead; evaluated recursively from 9
conditioning frames. It needs windows of 10 frames (9 to read, 1 to predict) as in the
paper: a shorter base window is lengthened to 10 and its batch shrunk to keep the images
a step (and so the budget) of the base config.
"""

from experiments.configs import methods

LSTM_WINDOW = 10


def get_config(base: str = ""):
    """Returns the LSTM config over ``experiments/configs/<base>.py``."""
    config = methods.base_config(base)
    config.model.dynamics = "lstm"
    # The LSTM reads 9 frames before it predicts: it trains on its fixed 10-frame windows.
    config.recipe.seq_len_curriculum = ""
    training = config.training
    if training.seq_len < LSTM_WINDOW:
        training.batch_size = max(1, training.batch_size * training.seq_len // LSTM_WINDOW)
        training.seq_len = LSTM_WINDOW
    return config
