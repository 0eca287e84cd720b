"""Prints the paper's tables as Markdown from eval.json files.

    python -m experiments.table --workdirs runs/cpu/uniform_prism/model runs/cpu/uniform_prism/lstm ...
    python -m experiments.table --split=val --workdirs ...   (to choose a recipe on)

Table 1 (the paper's "pixel MSE over a 30 step unroll", x 1e3, mean +- std over
trajectories) groups runs by dataset, with the reference rows of each dataset ("repeat
last frame", "mean training image"), each run's budget, and its autoencoder floor (the
test MSE of ``D(E(I_t))`` on the scored frames: what a perfect latent prediction through
that run's decoder would score). The ablation table sets each model run beside its run without
L_dyn. A per-horizon table shows the test error at a few horizons, and the latent table
the learned inertia and latent speed. The paired table subtracts each dataset's first run
trajectory by trajectory (the runs of a dataset score the same trajectories), with the
standard error of the mean difference. Rows that use the paper's leaky decoder are marked
with a dagger: their frames are unpooled with the ground truth's pooling indices, so they
are not predictions.
"""

import json
import pathlib

import numpy as np
from absl import app, flags

_WORKDIRS = flags.DEFINE_list(
    "workdirs", None, "Run directories that hold an eval.json (comma-separated, or followed by more).", required=True
)
flags.DEFINE_alias("w", "workdirs")
_SPLIT = flags.DEFINE_enum(
    "split", "test", ["test", "val"], "The split of the tables: 'val' is what recipes and variants are chosen on."
)

REFERENCE_ROWS = {
    "repeat_last_frame": "repeat last conditioning frame (reference)",
    "mean_training_image": "mean training image (reference)",
}
HORIZONS = (1, 5, 10, 20, 30)
LEAK_MARK = " †"
LEAK_NOTE = (
    "† leaky decoder: predicted frames are max-unpooled with the encoder's pooling indices of the ground-truth "
    "frame (the paper's public code); not a prediction from the latent alone."
)


def load(workdir: str) -> dict:
    """The eval.json of a workdir, with its path kept for error messages."""
    path = pathlib.Path(workdir) / "eval.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: run `python -m experiments.evaluate --workdir={workdir}` first")
    result = json.loads(path.read_text())
    result["workdir"] = workdir
    return result


def cell(row: dict | None) -> str:
    """``mean ± std`` of a summarised row, or a dash."""
    return "–" if row is None else f"{row['mean']:.2f} ± {row['std']:.2f}"


def label(result: dict) -> str:
    """The run's method label, with the leak mark when it applies."""
    return result["method"]["label"] + (LEAK_MARK if result["method"]["leaky_decoder"] else "")


def budget(result: dict) -> str:
    """Steps, batch x window and minutes of a run."""
    b = result["budget"]
    return f"{b['train_steps']} steps, {b['batch_size']}x{b['seq_len']} frames, {b['train_minutes']:.0f} min"


def dataset_name(result: dict) -> str:
    """The dataset's preset and size."""
    d = result["dataset"]
    return f"{d['preset']} ({d['num_trajectories']} traj.)"


def latent_of(result: dict, split: str) -> dict:
    """The latent report of a split (``latent`` is the test split's)."""
    latent = result["latent"] if split == "test" else result.get("latent_val")
    if latent is None:
        raise ValueError(f"{result['workdir']}/eval.json has no {split} latent report: re-run experiments.evaluate")
    return latent


def _by_dataset(results: list[dict]) -> dict[str, list[dict]]:
    """The runs grouped by dataset, in their order."""
    groups: dict[str, list[dict]] = {}
    for result in results:
        groups.setdefault(dataset_name(result), []).append(result)
    return groups


def _rows(results: list[dict], split: str) -> list[str]:
    lines = []
    for name, group in _by_dataset(results).items():
        for result in group:
            mse = result["pixel_mse"]
            lines.append(
                f"| {name} | {label(result)} | {cell(mse.get('train', {}).get('prediction'))} | "
                f"{cell(mse[split]['prediction'])} | {mse[split]['autoencoder']['mean']:.2f} | "
                f"{result['method']['dynamics_parameter_count']} | "
                f"{result['method']['conditioning_frames']} | {budget(result)} | `{result['workdir']}` |"
            )
        reference = group[0]["pixel_mse"]
        for key, text in REFERENCE_ROWS.items():
            train_row = reference.get("train", {}).get(key)
            lines.append(f"| {name} | {text} | {cell(train_row)} | {cell(reference[split][key])} | – | – | – | – | |")
    return lines


def _check_split(results: list[dict], split: str) -> None:
    for result in results:
        if split not in result["pixel_mse"]:
            raise ValueError(f"{result['workdir']}/eval.json has no {split} split: re-run experiments.evaluate")


def table_1(results: list[dict], split: str = "test") -> str:
    """Pixel MSE of every run, with the reference rows of each dataset."""
    _check_split(results, split)
    name = split.capitalize()
    header = [
        f"| Dataset | Method | Train | {name} | AE floor ({split}) | Dynamics params | Conditioning frames | Budget "
        "| Workdir |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    return "\n".join(header + _rows(results, split))


def ablation_table(results: list[dict], split: str = "test") -> str:
    """The Lie-Poisson runs with and without L_dyn (leak-free runs only)."""
    _check_split(results, split)
    chosen = [r for r in results if r["method"]["dynamics"] == "lie_poisson" and not r["method"]["leaky_decoder"]]
    header = [f"| Dataset | Method | Train | {split.capitalize()} | Budget |", "|---|---|---|---|---|"]
    lines = [
        f"| {dataset_name(r)} | {label(r)} | {cell(r['pixel_mse'].get('train', {}).get('prediction'))} | "
        f"{cell(r['pixel_mse'][split]['prediction'])} | {budget(r)} |"
        for r in sorted(chosen, key=lambda r: (dataset_name(r), r["method"]["without_dynamics_loss"]))
    ]
    return "\n".join(header + lines)


def horizon_table(results: list[dict], split: str = "test") -> str:
    """Pixel MSE (x 1e3) at a few horizons, after each dataset's reference rows."""
    _check_split(results, split)
    horizons = [h for h in HORIZONS if h <= results[0]["protocol"]["horizon"]]
    header = [
        "| Dataset | Method | " + " | ".join(f"step {h}" for h in horizons) + " |",
        "|---|---|" + "---|" * len(horizons),
    ]

    def line(name, text, row):
        return f"| {name} | {text} | " + " | ".join(f"{row['per_step_mean'][h - 1]:.2f}" for h in horizons) + " |"

    lines, seen = [], set()
    for result in results:
        name = dataset_name(result)
        lines.append(line(name, label(result), result["pixel_mse"][split]["prediction"]))
    for result in results:
        name = dataset_name(result)
        if name not in seen:
            seen.add(name)
            for key in ("repeat_last_frame", "mean_training_image"):
                lines.append(line(name, REFERENCE_ROWS[key], result["pixel_mse"][split][key]))
    return "\n".join(header + lines)


def _per_trajectory(result: dict, split: str, key: str) -> np.ndarray:
    row = result["pixel_mse"][split][key]
    if "per_trajectory" not in row:
        raise ValueError(
            f"{result['workdir']}/eval.json has no per-trajectory {split} errors: re-run experiments.evaluate"
        )
    return np.asarray(row["per_trajectory"], np.float64)


def paired_table(results: list[dict], split: str = "test") -> str:
    """Each run against the first run of its dataset, trajectory by trajectory.

    The runs of a dataset score the same trajectories, so the difference of their
    per-trajectory means spreads far less than either: its standard error, not the rows'
    std over trajectories, says whether one method beats another. The reference rows are
    compared too. Positive differences mean the first run is better.

    Raises:
      ValueError: an eval.json lacks per-trajectory errors, or two runs of a dataset
        scored different trajectories (their repeat-last-frame errors differ).
    """
    _check_split(results, split)
    header = [
        f"| Dataset | Method | minus the first run ({split}) | ± standard error | first run better on |",
        "|---|---|---|---|---|",
    ]
    lines = []
    for name, (first, *others) in _by_dataset(results).items():
        base = _per_trajectory(first, split, "prediction")
        repeat = _per_trajectory(first, split, "repeat_last_frame")
        compared = []
        for other in others:
            other_repeat = _per_trajectory(other, split, "repeat_last_frame")
            if other_repeat.shape != repeat.shape or not np.allclose(other_repeat, repeat, rtol=1e-6, atol=1e-9):
                raise ValueError(
                    f"{other['workdir']} and {first['workdir']} scored different {split} trajectories "
                    "(their repeat-last-frame errors differ): a paired comparison needs one split"
                )
            compared.append((label(other), _per_trajectory(other, split, "prediction")))
        compared += [(text, _per_trajectory(first, split, key)) for key, text in REFERENCE_ROWS.items()]
        lines.append(f"| {name} | {label(first)} (the first run) | 0 | – | – |")
        for text, errors in compared:
            difference = errors - base
            standard_error = difference.std(ddof=1) / np.sqrt(len(difference)) if len(difference) > 1 else np.nan
            lines.append(
                f"| {name} | {text} | {difference.mean():+.2f} | {standard_error:.2f} | "
                f"{int((difference > 0).sum())} of {len(difference)} |"
            )
    return "\n".join(header + lines)


def below_from(errors, reference) -> int | None:
    """The first step (1-based) from which ``errors`` stays below ``reference`` to the end."""
    not_below = np.flatnonzero(np.asarray(errors) >= np.asarray(reference))
    if not len(not_below):
        return 1
    step = int(not_below[-1]) + 2  # the step after the last one not below
    return step if step <= len(errors) else None


def targets_table(results: list[dict], split: str = "test") -> str:
    """The learning targets of each run: horizons, latent speed, inertia.

    Args:
      results: eval.json contents.
      split: the split to read.

    Returns:
      A Markdown table: the 30-step ratio to repeating the last frame, the first step from
      which the run stays below it, the latent speed ratio, the inertia error and the
      alignment residual.
    """
    _check_split(results, split)
    header = [
        "| Dataset | Method | 30-step / repeat-last | below repeat-last from step | latent speed / true "
        "| moments: max rel. error | alignment residual (rad) |",
        "|---|---|---|---|---|---|---|",
    ]
    lines = []
    for r in results:
        rows, latent = r["pixel_mse"][split], latent_of(r, split)
        step = below_from(rows["prediction"]["per_step_mean"], rows["repeat_last_frame"]["per_step_mean"])
        inertia = latent.get("inertia")
        lines.append(
            f"| {dataset_name(r)} | {label(r)} | {rows['prediction']['mean'] / rows['repeat_last_frame']['mean']:.2f} | "
            f"{'never' if step is None else step} | "
            f"{latent['encoded_rad_per_frame'] / latent['true_rad_per_frame']:.2f} | "
            f"{'–' if not inertia else format(inertia['max_relative_error'], '.0%')} | "
            f"{latent['alignment']['residual_rad']:.2f} |"
        )
    return "\n".join(header + lines)


def _format(value, spec: str) -> str:
    """``value`` formatted by ``spec``, or a dash where an older eval.json lacks it."""
    return "–" if value is None else format(value, spec)


def within_beyond(by_view: list[dict] | None, degrees: float) -> float | None:
    """The fraction within 0.2 rad of the frames at least ``degrees`` from face-on (eval.json's bins), or None."""
    rows = [row for row in by_view or [] if row["face_on_deg"][0] >= degrees and row["mean_rad"] is not None]
    total = sum(row["fraction_of_frames"] for row in rows)
    if not total:
        return None
    return sum(row["fraction_of_frames"] * row["fraction_within_0.2_rad"] for row in rows) / total


def latent_table(results: list[dict], split: str = "test") -> str:
    """Learned vs true normalised moments and the latent speed of each run."""
    header = [
        "| Dataset | Method | Normalised moments (learned) | (true) | Max rel. error | Axis angles (deg) "
        "| Latent rad/frame (true) | Pose residual: mean, median (rad) | within 0.2 rad (beyond 20 deg of face-on) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    lines = []
    for r in results:
        latent = latent_of(r, split)
        inertia = latent.get("inertia")

        def numbers(values):
            return ", ".join(f"{v:.3f}" for v in values)

        moments = ("–", "–", "–", "–")
        if inertia:
            moments = (
                numbers(inertia["learned_normalised_moments"]), numbers(inertia["true_normalised_moments"]),
                f"{inertia['max_relative_error']:.0%}", ", ".join(f"{a:.0f}" for a in inertia["axis_angles_deg"]),
            )  # fmt: skip
        pose = latent["alignment"]
        lines.append(
            f"| {dataset_name(r)} | {label(r)} | " + " | ".join(moments) + f" | {latent['encoded_rad_per_frame']:.3f} "
            f"({latent['true_rad_per_frame']:.3f}) | {pose['residual_rad']:.3f}, "
            f"{_format(pose.get('residual_median_rad'), '.3f')} | {_format(pose.get('fraction_within_0.2_rad'), '.1%')} "
            f"({_format(within_beyond(pose.get('by_face_on_view'), 20.0), '.1%')}) |"
        )
    return "\n".join(header + lines)


def main(argv):
    # `--workdirs a,b` and `--workdirs a b c` both work: extra arguments are workdirs too.
    try:
        results = [load(workdir) for workdir in _WORKDIRS.value + argv[1:]]
    except FileNotFoundError as error:
        raise app.UsageError(str(error)) from None
    protocol = results[0]["protocol"]
    for result in results[1:]:
        if result["protocol"]["scored_frames"] != protocol["scored_frames"]:
            raise app.UsageError(
                f"{result['workdir']} scored frames {result['protocol']['scored_frames']} but {results[0]['workdir']} "
                f"scored {protocol['scored_frames']}: rows of one table must share the scored frames"
            )
    print(
        f"Pixel MSE x 1e3 over the {protocol['horizon']}-step rollout, frames {protocol['scored_frames'][0]}.."
        f"{protocol['scored_frames'][1]} of each trajectory, mean ± std over trajectories.\n"
    )
    split = _SPLIT.value
    try:
        tables = (
            f"Table 1: prediction ({split} split)\n\n" + table_1(results, split),
            f"Ablation: without L_dyn ({split} split)\n\n" + ablation_table(results, split),
            f"Error per predicted step ({split} split)\n\n" + horizon_table(results, split),
            f"Latent space ({split} split)\n\n" + latent_table(results, split),
            f"Targets ({split} split; met: < 1, <= 5, within 0.9-1.1, <= 10 %)\n\n" + targets_table(results, split),
        )
    except ValueError as error:
        raise app.UsageError(str(error)) from None
    try:
        paired = paired_table(results, split)
    except ValueError as error:  # older eval.json files: the other tables still print
        paired = f"(not printed: {error})"
    tables += (f"Paired differences: each run minus the first run of its dataset ({split} split)\n\n" + paired,)
    print("\n\n".join(tables) + "\n")
    if any(r["method"]["leaky_decoder"] for r in results):
        print(LEAK_NOTE)


if __name__ == "__main__":
    app.run(main)
