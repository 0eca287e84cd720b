"""The rollout from the aligned true state: ``python -m experiments.state_oracle --workdir=DIR``.

    python -m experiments.state_oracle --workdir=runs/pose/uniform_prism --split=val

Splits an evaluated run's 30-step error into what its parts cost
(`so3jax.report.rollouts_from_aligned_truth`): each trajectory's state taken from the
aligned truth at its first conditioning frame (the rotation, and the dataset's momentum as a
body rate) and rolled out with the learned ``J`` and with the true one, each without and
with the fit of that state to the conditioning pixels.
Reads ``DIR/eval.json`` for the split's alignment (so run ``experiments.evaluate`` first)
and prints the pixel MSE x1e3 and the angle to the aligned truth at a few horizons.
Diagnostics only: training and evaluation never read the true rotations.
"""

import json
import pathlib

from absl import app, flags

from experiments import xla_cpu

# Before jax is imported: malloc on huge pages and XLA's training flags (experiments/xla_cpu.py).
xla_cpu.prepare_process(__name__)

from so3jax import report  # noqa: E402

_WORKDIR = flags.DEFINE_string("workdir", None, "An evaluated run directory.", required=True)
_SPLIT = flags.DEFINE_enum("split", "val", ["val", "test"], "The split whose trajectories are rolled out.")
_TRAJECTORIES = flags.DEFINE_integer("trajectories", 100, "The split's first N trajectories.", lower_bound=1)
_FIT_STEPS = flags.DEFINE_integer(
    "fit_steps",
    None,
    "Iterations of the fitted rows (default: the run's initial_state_fit_steps, else 5).",
    lower_bound=1,
)


def main(argv):
    del argv
    workdir = pathlib.Path(_WORKDIR.value)
    evaluation_path = workdir / "eval.json"
    if not evaluation_path.is_file():
        raise app.UsageError(f"{evaluation_path} is missing: run python -m experiments.evaluate --workdir={workdir}")
    evaluation = json.loads(evaluation_path.read_text())
    pose = (evaluation.get("latent" if _SPLIT.value == "test" else "latent_val") or {}).get("alignment")
    if pose is None:
        raise app.UsageError(f"{evaluation_path} holds no alignment of the {_SPLIT.value} split")
    run = report.load_run(workdir)
    spec, protocol = run.spec, run.protocol
    fit_steps = _FIT_STEPS.value or spec.initial_state_fit_steps or 5
    index = run.splits[_SPLIT.value][: _TRAJECTORIES.value]
    rows = report.rollouts_from_aligned_truth(
        spec, run.variables, run.dataset, index, pose, protocol, fit_steps=fit_steps
    )
    shown = sorted({0, 4, 9, 19, protocol.horizon - 1})
    print(f"{workdir}, {_SPLIT.value} split, {len(index)} trajectories; the fitted rows {fit_steps} iterations")
    own = evaluation["pixel_mse"][_SPLIT.value]["prediction"]["per_trajectory"][: len(index)]
    print(f"the run's own {protocol.horizon}-step error on these trajectories: {sum(own) / len(own):.2f}")
    for name, row in rows.items():
        steps = ", ".join(f"{row['per_step_mean'][t]:.2f}" for t in shown)
        angles = ", ".join(f"{row['angle_rad_per_step_mean'][t]:.3f}" for t in shown)
        print(
            f"{name:>24}: {protocol.horizon}-step {row['mean']:.2f}; steps {[t + 1 for t in shown]}: {steps}; rad {angles}"
        )


if __name__ == "__main__":
    app.run(main)
