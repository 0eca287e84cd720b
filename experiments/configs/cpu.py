"""The CPU-budget recipe on any of the four datasets: the README's results tables.

    python -m experiments.run --config=experiments/configs/cpu.py:uniform_prism --workdir=runs/cpu/uniform_prism/model
    python -m experiments.run --config=experiments/configs/lstm.py:cpu/uniform_prism --workdir=runs/cpu/uniform_prism/lstm
    python -m experiments.run --config=experiments/configs/neural_ode.py:cpu/uniform_prism --workdir=...
    python -m experiments.evaluate --workdir=runs/cpu/uniform_prism/model

(`experiments/cpu_tables.sh` runs every dataset and method.) The dataset argument is one
of `PRESETS`; each is the paper-size 1000 x 100-frame dataset of that datagen preset.

The paper's backbone (mirror decoder) with CPU_STEPS steps at batch 32 x 5 frames (160
images a step, about 0.4 s on 2 cores) in place of the paper's ~249k steps at 256 x 10.
The departures from the paper's recipe, each chosen for a CPU budget: time in frames, an
autoencoder-only warm-up and a linear ramp of the other terms, and the paper's three latent
terms at a tenth of their weight (the one lever that won on the uniform prism's validation
split, BUILD_NOTES.md "Learning"). The paper's latent weights on the same budget are
``--config.loss_weights.latent_rotation=1 --config.loss_weights.latent_momentum=1
--config.loss_weights.energy=0.1``. Measured: 30-step test pixel MSE x 1e3 of 51.6
(uniform prism), 91.6 (uniform cube), 48.2 (non-uniform prism), 95.2 (non-uniform cube)
in 13-15 minutes a run on 2 CPU cores (README.md, "Results").
"""

from experiments.configs import default

PRESETS = ("uniform_prism", "uniform_cube", "nu_prism", "nu_cube")
CPU_STEPS = 2000


def get_config(preset: str = "uniform_prism"):
    """Returns the CPU recipe on a datagen preset.

    Args:
      preset: one of `PRESETS`.

    Returns:
      The config.

    Raises:
      ValueError: ``preset`` is not one of `PRESETS`.
    """
    if preset not in PRESETS:
        raise ValueError(f"cpu.py: the dataset after ':' must be one of {PRESETS}, got {preset!r}")
    config = default.get_config()
    config.dataset.generation.preset = preset
    config.model.time_unit = "frames"
    config.recipe.ae_warmup_steps = 500
    config.recipe.dynamics_ramp_steps = 500
    config.training.batch_size = 32
    config.training.seq_len = 5
    config.training.num_steps = CPU_STEPS
    config.training.log_every = 50
    config.training.eval_every = 250
    config.training.checkpoint_every = 250
    config.training.val_windows = 512
    # At full weight the latent terms pull the latent toward standing still (all three are
    # zero for a static latent) and cost the autoencoder its sharpness when they ramp in.
    config.loss_weights.latent_rotation = 0.1
    config.loss_weights.latent_momentum = 0.1
    config.loss_weights.energy = 0.01
    return config
