"""The paper's Neural ODE baseline on a dataset config's data, backbone and budget.

    python -m experiments.run --config=experiments/configs/neural_ode.py:cpu/uniform_prism --workdir=runs/cpu/uniform_prism/neural_ode

dz/ds = MLP(z), 6 -> 50 -> 50 -> 6 with ELU, RK4 one step a frame (so3jax/baselines.py);
trained on L_ae, L_dyn and the latent MSE from the first frame of each window, and
evaluated from 1 conditioning frame.
"""

from experiments.configs import methods


def get_config(base: str = ""):
    """Returns the Neural ODE config over ``experiments/configs/<base>.py``."""
    config = methods.base_config(base)
    config.model.dynamics = "neural_ode"
    return config
