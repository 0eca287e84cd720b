"""The uniform prism at a budget this 2-core CPU carries: the runs behind README's table.

    python -m experiments.run --config=experiments/configs/uniform_prism_cpu.py --workdir=runs/prism_cpu/model
    python -m experiments.evaluate --workdir=runs/prism_cpu/model

The paper's 1000 x 100-frame uniform-prism dataset and backbone (mirror decoder), with
CPU_STEPS steps at batch 32 x 5 frames (160 images a step, about 0.4 s on 2 cores) in
place of the paper's ~249k steps at 256 x 10. The departures from the paper's recipe are
those of quickstart.py, chosen there for a CPU budget: time in frames, an
autoencoder-only warm-up and a linear ramp of the other terms. The baselines, the
ablation and the leaky decoder on the same budget:

    python -m experiments.run --config=experiments/configs/lstm.py:uniform_prism_cpu --workdir=runs/prism_cpu/lstm
    python -m experiments.run --config=experiments/configs/neural_ode.py:uniform_prism_cpu --workdir=runs/prism_cpu/neural_ode
    python -m experiments.run --config=experiments/configs/no_dyn.py:uniform_prism_cpu --workdir=runs/prism_cpu/no_dyn
    python -m experiments.run --config=experiments/configs/leaky_decoder.py:uniform_prism_cpu --workdir=runs/prism_cpu/leaky
    python -m experiments.table --workdirs runs/prism_cpu/*

(`experiments/prism_cpu_table.sh` runs all of it.) Measured results: README.md, "Results".
"""

from experiments.configs import default

CPU_STEPS = 2000


def get_config():
    """Returns the CPU-budget uniform-prism config."""
    config = default.get_config()
    config.dataset.generation.preset = "uniform_prism"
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
    return config
