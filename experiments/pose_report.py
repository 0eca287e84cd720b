"""How close each pose-first stage came to the truth: ``python -m experiments.pose_report --workdir=DIR``.

    python -m experiments.pose_report --workdir=runs/pose/uniform_prism

Reads the stage caches of a pose-first run (``DIR/pose_init/``, so3jax/pose_init.py) and
scores each stage's poses of the training trajectories it labelled against the dataset's
true rotations, after the two-sided alignment of so3jax.alignment (the poses are in the
splat body's frame): mean and median angle, the fraction of frames within 0.2 rad, how
the frames beyond it gather in a few trajectories (`concentration`), and, for the stages
that fit J, the normalised moments and principal-axis angles against the truth.
``--photometric`` also renders the refined splat body at every labelled pose and asks
whether the pixels could have told the bad labels (`photometric_check`): the rank
correlation of each trajectory's pixel MSE with its angle, and the share of misses a
filter dropping the worst-fitting 10 % of trajectories would remove.
Diagnostics only: training never reads the true rotations.
"""

import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

from so3jax import alignment, data, pose_init, splats, windows

_WORKDIR = flags.DEFINE_string("workdir", None, "A pose-first run directory.", required=True)
_PHOTOMETRIC = flags.DEFINE_bool(
    "photometric", False, "also render the refined body at the labels and score the pixels as a filter of them"
)
STAGES = ("search", "refine", "label", "relabel")


def concentration(angles: np.ndarray, *, threshold: float = 0.2, worst: float = 0.1) -> dict:
    """How the frames off by more than ``threshold`` gather in a few trajectories.

    Args:
      angles: ``(N, T)`` each frame's angle to the aligned truth, radians.
      threshold: a frame beyond it is a miss.
      worst: the share of trajectories, those with the largest mean angle, counted.

    Returns:
      ``{"worst_trajectory_mean_rad", "worst_share", "share_of_misses_in_worst"}``: the
      largest mean angle of one trajectory, ``worst``, and the share of all misses that
      lie in the ``ceil(worst N)`` worst trajectories (``nan`` without misses).
    """
    angles = np.asarray(angles, np.float64)
    means = angles.mean(axis=1)
    count = int(np.ceil(worst * len(means)))
    misses = angles > threshold
    in_worst = misses[np.argsort(means)[len(means) - count :]].sum()
    return {
        "worst_trajectory_mean_rad": float(means.max()),
        "worst_share": worst,
        "share_of_misses_in_worst": float(in_worst / misses.sum()) if misses.any() else float("nan"),
    }


def rank_correlation(first: np.ndarray, second: np.ndarray) -> float:
    """Spearman's rank correlation of two 1-D arrays (ranks by sorting; ties broken by order)."""

    def ranks(values):
        return np.argsort(np.argsort(values, kind="stable"), kind="stable").astype(np.float64)

    return float(np.corrcoef(ranks(first), ranks(second))[0, 1])


def photometric_check(
    frames: np.ndarray,
    rotations: np.ndarray,
    body: splats.SplatBody,
    camera: splats.Camera,
    angles: np.ndarray,
    *,
    threshold: float = 0.2,
    worst: float = 0.1,
    chunk: int = 8,
) -> dict:
    """Could the pixels have told the labels that miss? The body rendered at each label.

    Args:
      frames: ``(N, T, H, W, 3)`` uint8 labelled trajectories.
      rotations: ``(N, T, 3, 3)`` their labels, in the body's frame.
      body: the refined splat body.
      camera: the datasets' camera.
      angles: ``(N, T)`` each label's angle to the aligned truth, radians.
      threshold: a label beyond it is a miss.
      worst: the share of trajectories, those that fit the pixels worst, a filter drops.
      chunk: trajectories rendered at a time.

    Returns:
      ``{"trajectory_mse", "rank_correlation", "share_of_misses_in_worst_fitting",
      "worst_share"}``: each trajectory's mean pixel MSE (a list), its Spearman
      correlation with the trajectory's mean angle, and the share of all misses in the
      ``ceil(worst N)`` trajectories of largest MSE (``nan`` without misses).
    """
    count, num_frames, size = frames.shape[0], frames.shape[1], frames.shape[2]
    render = jax.jit(lambda r: splats.render_many(body, r, camera, size))
    mse = np.empty(count)
    for begin in range(0, count, chunk):
        block = slice(begin, min(begin + chunk, count))
        drawn = np.asarray(render(jnp.asarray(rotations[block].reshape(-1, 3, 3), jnp.float32)))
        observed = np.asarray(frames[block], np.float32).reshape(drawn.shape) / 255.0
        mse[block] = np.mean((drawn - observed) ** 2, axis=(1, 2, 3)).reshape(-1, num_frames).mean(axis=1)
    misses = np.asarray(angles) > threshold
    dropped = np.argsort(mse, kind="stable")[count - int(np.ceil(worst * count)) :]
    share = float(misses[dropped].sum() / misses.sum()) if misses.any() else float("nan")
    return {
        "trajectory_mse": mse.tolist(),
        "rank_correlation": rank_correlation(mse, np.asarray(angles).mean(axis=1)),
        "share_of_misses_in_worst_fitting": share,
        "worst_share": worst,
    }


def stage_report(workdir: pathlib.Path, *, photometric: bool = False) -> dict:
    """``{stage: figures}`` for every stage cache present in ``workdir/pose_init``.

    With ``photometric``, the label stage's figures gain `photometric_check`'s under
    ``"photometric"`` (the refined body rendered at every label).
    """
    config_path = workdir / "config.json"
    if not config_path.is_file():
        raise FileNotFoundError(f"{config_path} not found: is {workdir} a workdir written by experiments.run?")
    config = json.loads(config_path.read_text())
    dataset = data.load_dataset(config["dataset"]["path"])
    train = windows.split_trajectories(
        dataset.images.shape[0],
        test_fraction=config["dataset"]["test_fraction"],
        val_fraction=config["dataset"]["val_fraction"],
        seed=config["seed"],
    )["train"]
    report = {}
    for stage in STAGES:
        path = workdir / "pose_init" / f"{stage}.npz"
        if not path.is_file():
            continue
        with np.load(path) as stored:
            rotations = stored["rotations"].astype(np.float64)
            fitted = stored["inertia"] if "inertia" in stored.files else None
        truth = np.asarray(dataset.rotations[train[: len(rotations)]], np.float64)
        fit = alignment.align_latent_frame(rotations, truth)
        figures = {
            "trajectories": int(len(rotations)),
            "mean_rad": fit.residual_rad,
            "median_rad": float(np.median(fit.angles_rad)),
            "fraction_within_0.2_rad": float(np.mean(fit.angles_rad < 0.2)),
            **concentration(fit.angles_rad.reshape(rotations.shape[:2])),
        }
        if fitted is not None:
            figures["inertia"] = alignment.compare_inertia(fitted, np.linalg.inv(dataset.inverse_inertia), fit.body)
        refined = workdir / "pose_init" / "refine.npz"
        if photometric and stage == "label" and refined.is_file():
            with np.load(refined) as stored:
                body = pose_init.body_from_arrays(stored)
            figures["photometric"] = photometric_check(
                dataset.images[train[: len(rotations)]], rotations, body, splats.Camera.from_metadata(dataset.metadata),
                fit.angles_rad.reshape(rotations.shape[:2]),
            )  # fmt: skip
        report[stage] = figures
    return report


def main(argv):
    del argv
    try:
        report = stage_report(pathlib.Path(_WORKDIR.value), photometric=_PHOTOMETRIC.value)
    except (FileNotFoundError, ValueError) as error:
        raise app.UsageError(str(error)) from None
    for stage, figures in report.items():
        line = (
            f"{stage:7s} {figures['trajectories']:4d} trajectories: mean {figures['mean_rad']:.3f} rad, median "
            f"{figures['median_rad']:.3f}, within 0.2 rad {100 * figures['fraction_within_0.2_rad']:.1f} %"
        )
        if figures["fraction_within_0.2_rad"] < 1:
            line += (
                f"; {100 * figures['share_of_misses_in_worst']:.0f} % of the frames beyond it in the worst "
                f"{100 * figures['worst_share']:.0f} % of trajectories (worst mean "
                f"{figures['worst_trajectory_mean_rad']:.2f} rad)"
            )
        if "inertia" in figures:
            moments = ", ".join(f"{m:.3f}" for m in figures["inertia"]["learned_normalised_moments"])
            truth = ", ".join(f"{m:.3f}" for m in figures["inertia"]["true_normalised_moments"])
            angles = ", ".join(f"{a:.1f}" for a in figures["inertia"]["axis_angles_deg"])
            line += f"; J moments {moments} (truth {truth}), axes {angles} deg"
        if "photometric" in figures:
            check = figures["photometric"]
            line += (
                f"; the body at the labels: trajectory pixel MSE x1e3 median "
                f"{1e3 * np.median(check['trajectory_mse']):.2f}, rank correlation with the angle "
                f"{check['rank_correlation']:.2f}, misses in the worst-fitting {100 * check['worst_share']:.0f} % "
                f"{100 * check['share_of_misses_in_worst_fitting']:.0f} %"
            )
        print(line)


if __name__ == "__main__":
    app.run(main)
