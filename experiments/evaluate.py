"""Evaluates a trained run: ``python -m experiments.evaluate --workdir=DIR``.

    python -m experiments.evaluate --workdir=runs/cpu/uniform_prism/model [--checkpoint=best]
        [--initial_state_fit_steps=N] [--[no]initial_state_symmetry_check] [--initial_state_consensus_angle=RAD]
        [--initial_state_consensus_starts=RAD,...|none] [--initial_state_pair_starts=N]
        [--initial_state_fit_rolls=1|2|4] [--noscore_train]

Scores the train and test splits with the paper's 30-step rollout protocol (the frames
are in so3jax/evaluate.py's docstring), writes ``DIR/eval.json`` and ``DIR/figures/``
(image strips, a rollout GIF, the latent on S2 x S2, per-step error curves, loss curves,
the pose residual by the camera's angle from face-on, and for the model the inertia,
momentum and energy plots) and prints a summary.
``python -m experiments.table --workdirs DIR...`` turns eval.json files into the tables.
"""

import os

from experiments import xla_cpu

# Before jax is imported: malloc on huge pages and XLA's training flags (experiments/xla_cpu.py).
xla_cpu.prepare_process(__name__)

from absl import app, flags, logging  # noqa: E402

from experiments.configs import default  # noqa: E402
from so3jax import command_line, report  # noqa: E402

_WORKDIR = flags.DEFINE_string("workdir", None, "A run directory written by experiments.run.", required=True)
_CHECKPOINT = flags.DEFINE_enum("checkpoint", "latest", ["latest", "best"], "Which checkpoint to evaluate.")
_FIT_STEPS = flags.DEFINE_integer(
    "initial_state_fit_steps",
    None,
    "Overrides the run's config.model.initial_state_fit_steps: Levenberg-Marquardt iterations fitting the "
    "rollout's state to the conditioning frames' pixels (so3jax/state_fit.py; 0: the encodings' state).",
)

_SYMMETRY_CHECK = flags.DEFINE_boolean(
    "initial_state_symmetry_check",
    None,
    "Overrides the run's config.model.initial_state_symmetry_check: an encoding the rollout's state is taken "
    "from, off by a symmetry of J, turned back to agree with the majority (so3jax/state_fit.py).",
)


_CONSENSUS = flags.DEFINE_float(
    "initial_state_consensus_angle",
    None,
    "Overrides the run's config.model.initial_state_consensus_angle: the encodings the rollout's state is "
    "taken from that lie further than this many radians from the window's consensus line are replaced by "
    "the line through the others (so3jax/state_fit.py; 0: off).",
)


_CONSENSUS_STARTS = flags.DEFINE_list(
    "initial_state_consensus_starts",
    None,
    "Overrides the run's config.model.initial_state_consensus_starts: comma-separated angles in radians, "
    "each adding a start to the state's fit (the window's consensus at that angle); the lowest pixel cost "
    "on the conditioning frames is kept (so3jax/evaluate.py; 'none': one start).",
)


_PAIR_STARTS = flags.DEFINE_integer(
    "initial_state_pair_starts",
    None,
    "Overrides the run's config.model.initial_state_pair_starts: this many more starts for the state's fit, "
    "the lines of constant rate through a pair of the window's encodings that draw the conditioning frames "
    "best unfitted (so3jax/state_fit.py; 0: none).",
)


_FIT_ROLLS = flags.DEFINE_integer(
    "initial_state_fit_rolls",
    None,
    "Overrides the run's config.model.initial_state_fit_rolls: 2 or 4 refits the state the fit kept to the "
    "conditioning frames and their quarter-turn rolls, each against the decoder at the rolled pose "
    "(so3jax/state_fit.py; 1: the frames alone).",
)


_SCORE_TRAIN = flags.DEFINE_boolean(
    "score_train",
    True,
    "Roll out the training split too; --noscore_train scores validation and test alone (the training "
    "split's rows choose nothing, and with the default's state fit it is two thirds of the time).",
)


def _angles(values: list[str] | None) -> tuple[float, ...] | None:
    """The ``--initial_state_consensus_starts`` angles, or None when the flag is not given."""
    if values is None:
        return None
    if values == ["none"]:
        return ()
    try:
        return tuple(float(value) for value in values)
    except ValueError:
        command_line.exit_with(
            ValueError(
                f"--initial_state_consensus_starts must be angles in radians or 'none', got {','.join(values)!r}"
            )
        )


def main(argv):
    del argv
    logging.set_verbosity(logging.WARNING)
    command_line.quiet_orbax()
    try:
        result = report.evaluate_workdir(
            _WORKDIR.value,
            checkpoint=_CHECKPOINT.value,
            defaults=default.get_config(),
            initial_state_fit_steps=_FIT_STEPS.value,
            initial_state_symmetry_check=_SYMMETRY_CHECK.value,
            initial_state_consensus_angle=_CONSENSUS.value,
            initial_state_consensus_starts=_angles(_CONSENSUS_STARTS.value),
            initial_state_pair_starts=_PAIR_STARTS.value,
            initial_state_fit_rolls=_FIT_ROLLS.value,
            score_train=_SCORE_TRAIN.value,
            notify=print,
        )
    except command_line.USER_ERRORS as error:
        command_line.exit_with(error)
    method = result["method"]
    print(
        f"{method['label']} at step {result['checkpoint']['step']} ({result['checkpoint']['which']}); "
        f"{method['dynamics_parameter_count']} dynamics parameters, {method['conditioning_frames']} conditioning frames"
    )
    for split, rows in result["pixel_mse"].items():
        cells = ", ".join(f"{name} {row['mean']:.2f} +- {row['std']:.2f}" for name, row in rows.items())
        print(f"  {split} pixel MSE x1e3 over frames {result['protocol']['scored_frames']}: {cells}")
    starts, pairs = method["initial_state_consensus_starts"], method.get("initial_state_pair_starts", 0)
    for name, first, count in (
        (f"the window's consensus at {starts} rad", 1, len(starts)),
        ("a pair of the window's encodings", 1 + len(starts), pairs),
    ):
        if count:
            chosen = ", ".join(
                f"{split} {sum(counts[first : first + count])} of {sum(counts)}"
                for split, counts in result["initial_state_starts"].items()
            )
            print(f"  the state's fit kept a start from {name} on: {chosen}")
    latent = result["latent"]
    print(f"  latent speed {latent['encoded_rad_per_frame']:.4f} rad/frame (truth {latent['true_rad_per_frame']:.4f})")
    clear = latent.get("speed_clear_of_face_on")
    if clear and clear["speed_ratio"] is not None:
        print(
            f"    over the truth: {latent['speed_ratio']:.3f} on all pairs, {clear['speed_ratio']:.3f} on the "
            f"{100 * clear['fraction_of_pairs']:.0f} % of pairs more than {clear['clear_deg']:g} deg from face-on, "
            f"median over median {clear['median_speed_ratio']:.3f}"
        )
    turn = latent.get("turn_rate")
    if turn and turn["rate_ratio"] is not None:
        ratios = ", ".join(f"{span} {ratio:.3f}" for span, ratio in zip(turn["spans"], turn["ratio"], strict=True))
        print(
            f"    turn rate over the truth {turn['rate_ratio']:.3f} (slope of the mean turn from "
            f"{turn['spans'][-2]} to {turn['spans'][-1]} frames, the encoder's jitter left out); "
            f"mean turn over the truth by span: {ratios}"
        )
    pose = latent["alignment"]
    print(
        f"  pose residual {pose['residual_rad']:.3f} rad (median {pose['residual_median_rad']:.3f}), "
        f"{100 * pose['fraction_within_0.2_rad']:.1f} % of test frames within 0.2 rad"
    )
    rollout_angle = pose.get("rollout_angle_rad")
    if rollout_angle:
        steps = rollout_angle["per_step_mean"]
        picked = ", ".join(f"{step} {steps[step - 1]:.3f}" for step in sorted({1, min(10, len(steps)), len(steps)}))
        print(
            f"  rollout's angle to the aligned truth {rollout_angle['mean']:.3f} rad over the scored steps "
            f"(median trajectory {rollout_angle['median_trajectory']:.3f}); at step {picked}"
        )
    at_truth = pose.get("decoder_at_aligned_truth")
    if at_truth:
        print(
            f"  decoder at the aligned true pose: pixel MSE x1e3 {at_truth['mean']:.2f} +- {at_truth['std']:.2f} "
            f"(autoencoder {result['pixel_mse']['test']['autoencoder']['mean']:.2f}): the floor less the encoder's error"
        )
    for row in pose.get("by_face_on_view", []):
        if row["mean_rad"] is not None:
            low, high = row["face_on_deg"]
            print(
                f"    {low:g}-{high:g} deg from face-on: {100 * row['fraction_of_frames']:.1f} % of frames, "
                f"residual {row['mean_rad']:.3f} rad, {100 * row['fraction_within_0.2_rad']:.1f} % within 0.2, "
                f"{100 * row['share_of_misses']:.1f} % of the misses"
            )
    if "inertia" in latent:
        learned = ", ".join(f"{x:.3f}" for x in latent["inertia"]["learned_normalised_moments"])
        true = ", ".join(f"{x:.3f}" for x in latent["inertia"]["true_normalised_moments"])
        print(f"  normalised moments {learned} (truth {true})")
    print(
        f"  wrote {os.path.join(_WORKDIR.value, report.EVAL_FILE)} and {os.path.join(_WORKDIR.value, report.FIGURES_DIR)}/"
    )


if __name__ == "__main__":
    app.run(main, flags_parser=command_line.parse_flags)
