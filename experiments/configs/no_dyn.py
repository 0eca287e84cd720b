"""The paper's ablation: the model without L_dyn, on a dataset config's data and budget.

    python -m experiments.run --config=experiments/configs/no_dyn.py:cpu/uniform_prism --workdir=runs/cpu/uniform_prism/no_dyn

Everything as the base config except loss_weights.dyn = 0: the predicted rotations are
tied to the images only through the latent losses.
"""

from experiments.configs import methods


def get_config(base: str = ""):
    """Returns the ablation config over ``experiments/configs/<base>.py``."""
    config = methods.base_config(base)
    config.loss_weights.dyn = 0.0
    return config
