"""Figures of an evaluation: image strips, rollout GIFs, latent curves, inertia and losses.

Every function takes plain numpy arrays (images are floats in [0, 1], ``(..., H, W, 3)``),
checks their shapes before doing anything, and writes exactly one file at ``path``,
creating its directory. Files are written atomically: to a temporary file in the same
directory, renamed onto ``path`` when complete, so an interrupted run never leaves a
half-written figure (and an existing figure survives a failed rewrite).

Figures are `matplotlib.figure.Figure` objects, never registered with pyplot: no backend
is switched and no global figure list grows, so there is nothing left open to close.
The GIF is written with Pillow. Colours are the same in every figure: ground truth
black, encoded (from the encoder) tab:blue, predicted (from the dynamics rollout)
tab:orange.
"""

import itertools
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO

import numpy as np
from matplotlib.backend_bases import FigureCanvasBase
from matplotlib.figure import Figure
from PIL import Image

from so3jax import atomic

TRUTH_COLOR = "black"
ENCODED_COLOR = "tab:blue"
PREDICTED_COLOR = "tab:orange"
LOSS_KEYS = ("total", "ae", "dyn", "latent_rotation", "latent_momentum", "energy", "latent_vector")

_DPI = 100
# The model's curve first, in the predicted colour; baselines avoid blue (encoded) and black (truth).
_HORIZON_COLORS = (PREDICTED_COLOR, "tab:green", "tab:purple", "tab:red", "tab:brown", "tab:pink", "tab:olive")
_STYLES = {
    "truth": {"color": TRUTH_COLOR, "linewidth": 1.5, "label": "truth"},
    "encoded": {"color": ENCODED_COLOR, "linestyle": ":", "marker": ".", "markersize": 4, "label": "encoded"},
    "predicted": {"color": PREDICTED_COLOR, "linewidth": 1.5, "label": "predicted"},
}


def _shaped(name: str, value, spec: tuple[int | str, ...], dims: dict[str, int]) -> np.ndarray:
    """``value`` as a float array of shape ``spec``; named sizes must agree across calls via ``dims``."""
    array = np.asarray(value, dtype=float)
    known = dict(dims)
    ok = array.ndim == len(spec)
    if ok:
        for size, want in zip(array.shape, spec, strict=True):
            if isinstance(want, int):
                ok = ok and size == want
            else:  # a named size: non-empty, and bound by its first use
                ok = ok and size >= 1 and size == dims.setdefault(want, size)
    if not ok:
        bound = ", ".join(f"{key}={size}" for key, size in known.items())
        expected = str(tuple(spec)).replace("'", "") + (f" with {bound}" if bound else "")
        raise ValueError(f"{name} must have shape {expected}, got {array.shape}")
    return array


def _save_figure(figure: Figure, path: str | Path) -> Path:
    # The format comes from the suffix; given a file object, matplotlib would not append
    # ".png" to a suffix-less name, which would break the rename.
    fmt = Path(path).suffix.lstrip(".").lower() or "png"
    if fmt not in FigureCanvasBase.get_supported_filetypes():
        raise ValueError(f"path must end in a matplotlib format such as .png, got {str(path)!r}")
    return atomic.write_with(path, lambda stream: figure.savefig(stream, format=fmt, dpi=_DPI))


def _to_uint8(images: np.ndarray) -> np.ndarray:
    return np.round(np.clip(np.nan_to_num(images), 0.0, 1.0) * 255.0).astype(np.uint8)


def save_image_strip(path, ground_truth, predicted, *, frame_indices, title: str = "") -> Path:
    """A PNG grid of frames: for each trajectory a row of truth above a row of predictions.

    Args:
      path: the file to write (a ``.png``; the suffix picks the format).
      ground_truth: ``(n, T, H, W, 3)`` true frames in [0, 1].
      predicted: ``(n, T, H, W, 3)`` predicted frames in [0, 1].
      frame_indices: ``T`` ints, the trajectory frame of each column (labels ``t=9``).
      title: an optional title above the grid.

    Returns:
      The path written.
    """
    dims: dict[str, int] = {}
    truth = _shaped("ground_truth", ground_truth, ("n", "T", "H", "W", 3), dims)
    prediction = _shaped("predicted", predicted, ("n", "T", "H", "W", 3), dims)
    columns = _shaped("frame_indices", frame_indices, ("T",), dims)
    n, num_frames = dims["n"], dims["T"]
    figure = Figure(figsize=(0.9 * num_frames + 0.8, 1.8 * n + (0.7 if title else 0.3)), layout="tight")
    axes = figure.subplots(2 * n, num_frames, squeeze=False)
    for trajectory in range(n):
        for row, (label, images) in enumerate((("truth", truth), ("predicted", prediction))):
            for column in range(num_frames):
                ax = axes[2 * trajectory + row, column]
                ax.imshow(np.clip(images[trajectory, column], 0.0, 1.0), interpolation="nearest")
                ax.set_xticks([])
                ax.set_yticks([])
            axes[2 * trajectory + row, 0].set_ylabel(label if n == 1 else f"#{trajectory} {label}")
    for column, index in enumerate(columns):
        axes[0, column].set_title(f"t={int(index)}", fontsize=9)
    if title:
        figure.suptitle(title)
    return _save_figure(figure, path)


def save_rollout_gif(path, ground_truth, predicted, *, scale: int = 4, frame_duration_ms: int = 200) -> Path:
    """An animated GIF of truth (left) and prediction (right), looping forever.

    Pillow merges a frame identical to the one before it into that frame (adding up their
    durations), and no option turns this off: the GIF has ``T`` frames when consecutive
    frames differ, fewer otherwise, and always plays for ``T * frame_duration_ms``.

    Args:
      path: the file to write (GIF whatever the suffix).
      ground_truth: ``(T, H, W, 3)`` true frames in [0, 1] (clipped to it; NaN is black).
      predicted: ``(T, H, W, 3)`` predicted frames in [0, 1] (the same).
      scale: the integer nearest-neighbour upscaling of each frame.
      frame_duration_ms: the display time of each frame (GIFs store 10 ms units).

    Returns:
      The path written.
    """
    dims: dict[str, int] = {}
    truth = _to_uint8(_shaped("ground_truth", ground_truth, ("T", "H", "W", 3), dims))
    prediction = _to_uint8(_shaped("predicted", predicted, ("T", "H", "W", 3), dims))
    if int(scale) != scale or scale < 1:
        raise ValueError(f"scale must be a positive integer, got {scale!r}")
    if frame_duration_ms <= 0:
        raise ValueError(f"frame_duration_ms must be positive, got {frame_duration_ms!r}")
    scale = int(scale)
    truth, prediction = (np.repeat(np.repeat(x, scale, axis=1), scale, axis=2) for x in (truth, prediction))
    gap = np.full((dims["T"], dims["H"] * scale, 2, 3), 255, np.uint8)
    frames = [Image.fromarray(frame) for frame in np.concatenate([truth, gap, prediction], axis=2)]

    def write(stream: IO[bytes]) -> None:
        frames[0].save(
            stream,
            format="GIF",
            save_all=True,
            append_images=frames[1:],
            duration=int(frame_duration_ms),
            loop=0,
            optimize=False,  # no palette trimming or transparent deltas: plain frames for any viewer
        )

    return atomic.write_with(path, write)


def save_s2s2_trajectories(path, encoded_rotations, predicted_rotations, *, true_rotations=None) -> Path:
    """The latent curves on S2 x S2: the first and second columns of each rotation, in 3D.

    Args:
      path: the file to write (a ``.png``).
      encoded_rotations: ``(T, 3, 3)`` rotations from the encoder (columns: body axes).
      predicted_rotations: ``(T, 3, 3)`` rotations from the dynamics rollout.
      true_rotations: optional ``(T, 3, 3)`` true rotations, drawn in black.

    Returns:
      The path written.
    """
    dims: dict[str, int] = {}
    curves = {
        "encoded": _shaped("encoded_rotations", encoded_rotations, ("T", 3, 3), dims),
        "predicted": _shaped("predicted_rotations", predicted_rotations, ("T", 3, 3), dims),
    }
    if true_rotations is not None:
        curves = {"truth": _shaped("true_rotations", true_rotations, ("T", 3, 3), dims), **curves}
    figure = Figure(figsize=(10, 5), layout="constrained")
    longitude, latitude = np.meshgrid(np.linspace(0, 2 * np.pi, 25), np.linspace(0, np.pi, 13))
    sphere = (np.cos(longitude) * np.sin(latitude), np.sin(longitude) * np.sin(latitude), np.cos(latitude))
    for column, title in enumerate(("u (first column)", "v (second column)")):
        ax = figure.add_subplot(1, 2, column + 1, projection="3d")
        ax.plot_wireframe(*sphere, color="0.75", linewidth=0.3, alpha=0.5)
        for name, rotations in curves.items():
            points = rotations[:, :, column]
            style = {key: value for key, value in _STYLES[name].items() if key != "marker"}
            ax.plot(*points.T, **style)
            ax.scatter(*points[0], color=style["color"], marker="o", s=30)  # where the curve starts
        ax.set(xlim=(-1, 1), ylim=(-1, 1), zlim=(-1, 1), xlabel="x", ylabel="y", zlabel="z", title=title)
        ax.set_box_aspect((1, 1, 1))
    figure.axes[0].legend(loc="upper left")
    return _save_figure(figure, path)


def save_inertia_comparison(path, learned_moments, true_moments, *, axis_angles_deg=None) -> Path:
    """Learned against true normalised principal moments, optionally with principal-axis angles.

    Args:
      path: the file to write (a ``.png``).
      learned_moments: ``(3,)`` sorted eigenvalues of the learned J over their sum.
      true_moments: ``(3,)`` the same for the true inertia.
      axis_angles_deg: optional ``(3,)`` angles in degrees (0-90) between each learned
        principal axis and the true one, after aligning the latent frame.

    Returns:
      The path written.
    """
    dims: dict[str, int] = {}
    learned = _shaped("learned_moments", learned_moments, (3,), dims)
    true = _shaped("true_moments", true_moments, (3,), dims)
    angles = None if axis_angles_deg is None else _shaped("axis_angles_deg", axis_angles_deg, (3,), dims)
    figure = Figure(figsize=(5 if angles is None else 10, 4), layout="constrained")
    axes = figure.subplots(1, 1 if angles is None else 2, squeeze=False)[0]
    positions = np.arange(3)
    # The learned J is a parameter of the dynamics, so it gets the "predicted" colour.
    for offset, values, label, color in ((-0.2, learned, "learned", PREDICTED_COLOR), (0.2, true, "true", TRUTH_COLOR)):
        bars = axes[0].bar(positions + offset, values, width=0.4, label=label, color=color)
        axes[0].bar_label(bars, fmt="%.3f", padding=2, fontsize=8)
    top = np.nanmax(np.concatenate([learned, true, [0.0]]))  # room above the tallest bar for its label
    labels = [rf"$\lambda_{i}$" for i in (1, 2, 3)]
    axes[0].set(xticks=positions, xticklabels=labels, ylim=(0, 1.2 * top if top > 0 else 1.0))
    axes[0].set(ylabel="principal moment / sum", title="normalised principal moments")
    axes[0].legend()
    if angles is not None:
        bars = axes[1].bar(positions, angles, width=0.5, color=PREDICTED_COLOR)
        axes[1].bar_label(bars, fmt="%.1f°", padding=2, fontsize=8)
        axes[1].set(xticks=positions, xticklabels=[f"axis {i}" for i in (1, 2, 3)], ylim=(0, 90))
        axes[1].set(ylabel="angle to true axis (degrees)", title="principal axes after aligning the latent frame")
    return _save_figure(figure, path)


def save_residual_by_view(path, rows: Sequence[Mapping]) -> Path:
    """The pose residual by how face-on the camera sees the box (`so3jax.alignment.residual_by_view`).

    Args:
      path: the file to write (a ``.png``).
      rows: the bins of `so3jax.alignment.residual_by_view`, in order.

    Returns:
      The path written.
    """
    labels = [f"{row['face_on_deg'][0]:g}-{row['face_on_deg'][1]:g}" for row in rows]
    number = lambda value: np.nan if value is None else float(value)  # noqa: E731
    panels = (
        ("share of test frames (%)", [100 * row["fraction_of_frames"] for row in rows], "%.1f"),
        ("mean residual (rad)", [number(row["mean_rad"]) for row in rows], "%.2f"),
        ("within 0.2 rad (%)", [100 * number(row["fraction_within_0.2_rad"]) for row in rows], "%.0f"),
        ("share of the misses, > 0.2 rad (%)", [100 * row["share_of_misses"] for row in rows], "%.0f"),
    )
    figure = Figure(figsize=(12, 3.4), layout="constrained")
    axes = figure.subplots(1, len(panels))
    positions = np.arange(len(rows))
    for ax, (title, values, fmt) in zip(axes, panels, strict=True):
        bars = ax.bar(positions, np.nan_to_num(values), width=0.6, color=PREDICTED_COLOR)
        ax.bar_label(bars, labels=[("" if np.isnan(v) else fmt % v) for v in values], padding=2, fontsize=8)
        top = np.nanmax(np.concatenate([np.asarray(values, float), [0.0]]))
        ax.set(xticks=positions, xticklabels=labels, xlabel="degrees from face-on", title=title)
        ax.set(ylim=(0, 1.2 * top if top > 0 else 1.0))
    figure.suptitle("encoder's pose against the aligned truth, by the camera's angle from the nearest face-on view")
    return _save_figure(figure, path)


def _plot_three(ax, x: np.ndarray, truth: np.ndarray, encoded: np.ndarray, predicted: np.ndarray) -> None:
    # Truth first so that the model's curves are drawn over it.
    for name, values in (("truth", truth), ("encoded", encoded), ("predicted", predicted)):
        ax.plot(x, values, **_STYLES[name])


def save_momentum_trajectories(path, times, true_momenta, encoded_momenta, predicted_momenta) -> Path:
    """The three body-frame momentum components over time, truth against encoded and predicted.

    Args:
      path: the file to write (a ``.png``).
      times: ``(T,)`` frame indices (or times) of the samples.
      true_momenta: ``(T, 3)`` true body-frame momenta, aligned and resampled by the caller.
      encoded_momenta: ``(T, 3)`` momenta from the encoder; NaN entries are left out.
      predicted_momenta: ``(T, 3)`` momenta of the dynamics rollout.

    Returns:
      The path written.
    """
    dims: dict[str, int] = {}
    x = _shaped("times", times, ("T",), dims)
    given = {"true_momenta": true_momenta, "encoded_momenta": encoded_momenta, "predicted_momenta": predicted_momenta}
    momenta = [_shaped(name, value, ("T", 3), dims) for name, value in given.items()]
    figure = Figure(figsize=(7, 6.5), layout="constrained")
    axes = figure.subplots(3, 1, sharex=True)
    for component, ax in enumerate(axes):
        _plot_three(ax, x, *(values[:, component] for values in momenta))
        ax.set_ylabel(rf"$\Pi_{component + 1}$")
    axes[0].set_title("angular momentum (body frame)")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("frame")
    return _save_figure(figure, path)


def save_energy_and_casimir(
    path, times, *, true_energy, encoded_energy, predicted_energy, true_norm, encoded_norm, predicted_norm
) -> Path:
    """The two invariants of the free rigid body over time: the energy and ``|pi|``.

    Args:
      path: the file to write (a ``.png``).
      times: ``(T,)`` frame indices (or times).
      true_energy, encoded_energy, predicted_energy: ``(T,)`` energies ``1/2 pi . J^-1 pi``.
      true_norm, encoded_norm, predicted_norm: ``(T,)`` momentum norms ``|pi|``.

    Returns:
      The path written.
    """
    dims: dict[str, int] = {}
    x = _shaped("times", times, ("T",), dims)
    names = ("true_energy", "encoded_energy", "predicted_energy", "true_norm", "encoded_norm", "predicted_norm")
    given = (true_energy, encoded_energy, predicted_energy, true_norm, encoded_norm, predicted_norm)
    series = [_shaped(name, value, ("T",), dims) for name, value in zip(names, given, strict=True)]
    figure = Figure(figsize=(11, 4), layout="constrained")
    axes = figure.subplots(1, 2)
    titles = (r"energy $h(\pi) = \frac{1}{2}\,\pi \cdot J^{-1} \pi$", r"$|\pi|$ (Casimir)")
    for ax, title, curves in zip(axes, titles, (series[:3], series[3:]), strict=True):
        _plot_three(ax, x, *curves)
        ax.set(title=title, xlabel="frame")
    axes[0].legend(fontsize=8)
    return _save_figure(figure, path)


def save_loss_curves(path, records: Sequence[Mapping]) -> Path:
    """One log-scale panel per loss in a metrics log: train as a line, validation as markers.

    Args:
      path: the file to write (a ``.png``).
      records: dicts as read from ``metrics.jsonl``, each with ``"step"`` and ``"split"``
        and numbers for some of `LOSS_KEYS`; other keys and list values are ignored, and
        values that are not positive are left out of the log scale, and a loss that is
        never positive gets no panel.

    Returns:
      The path written.

    Raises:
      ValueError: if a record has no ``"step"`` or no record has a number for any loss.
    """
    points: dict[str, dict[str, list[tuple[int, float]]]] = {}
    for index, record in enumerate(records):
        if "step" not in record:
            raise ValueError(f"records[{index}] has no 'step', keys {sorted(record)}")
        for key in LOSS_KEYS:
            value = record.get(key)
            if isinstance(value, int | float) and not isinstance(value, bool):
                split_points = points.setdefault(key, {}).setdefault(str(record.get("split", "train")), [])
                if math.isfinite(value) and value > 0:
                    split_points.append((int(record["step"]), float(value)))
    if not points:
        raise ValueError(f"no record has a number for any of {LOSS_KEYS}")
    # A term that is 0 throughout does not apply to this method (a baseline's momentum
    # terms, the model's latent_vector): no panel, unless every term is like that.
    applicable = {key: splits for key, splits in points.items() if any(splits.values())}
    points = applicable or points
    columns = min(3, len(points))
    rows = math.ceil(len(points) / columns)
    figure = Figure(figsize=(4.2 * columns, 3.2 * rows), layout="constrained")
    axes = figure.subplots(rows, columns, squeeze=False).ravel()
    for ax, (key, splits) in zip(axes, points.items(), strict=False):
        for split, pairs in sorted(splits.items(), key=lambda item: item[0] != "train"):
            if pairs:
                steps, values = zip(*sorted(pairs), strict=True)
                # Neutral colours: blue and orange mean encoded and predicted in the other figures.
                style = {"color": "0.3"} if split == "train" else {"color": "tab:red", "marker": "o", "linestyle": "--"}
                ax.plot(steps, values, markersize=3, label=split, **style)
        if not ax.lines:
            ax.text(0.5, 0.5, "no positive values", transform=ax.transAxes, ha="center", color="0.4")
        ax.set_yscale("log")
        ax.set(title=key, xlabel="step")
        if ax.lines:
            ax.legend(fontsize=8)
    for ax in axes[len(points) :]:
        ax.set_visible(False)
    return _save_figure(figure, path)


def save_horizon_curves(path, curves: Mapping, *, scored_frames, ylabel: str = "pixel MSE x 1e3") -> Path:
    """The error at each predicted step, one line with a +-std band per method.

    Args:
      path: the file to write (a ``.png``).
      curves: row label (e.g. ``"model"``, ``"repeat last frame"``) -> ``(mean, std)``,
        each ``(H,)`` per scored step. The first gets the predicted colour: list the model first.
      scored_frames: ``H`` frame indices, the x-axis.
      ylabel: the y-axis label.

    Returns:
      The path written.
    """
    dims: dict[str, int] = {}
    x = _shaped("scored_frames", scored_frames, ("H",), dims)
    if not curves:
        raise ValueError("curves must map at least one label to (mean, std), got an empty mapping")
    checked = {}
    for label, pair in curves.items():
        try:
            mean, std = pair
        except (TypeError, ValueError):
            raise ValueError(f"curves[{label!r}] must be a (mean, std) pair, got {type(pair).__name__}") from None
        checked[label] = (
            _shaped(f"curves[{label!r}][0]", mean, ("H",), dims),
            _shaped(f"curves[{label!r}][1]", std, ("H",), dims),
        )
    figure = Figure(figsize=(7, 4.5), layout="constrained")
    ax = figure.subplots()
    for (label, (mean, std)), color in zip(checked.items(), itertools.cycle(_HORIZON_COLORS), strict=False):
        ax.plot(x, mean, marker="o", markersize=3, color=color, label=label)
        ax.fill_between(x, mean - std, mean + std, color=color, alpha=0.2)
    ax.set(title="rollout error per predicted step", xlabel="predicted frame", ylabel=ylabel)
    ax.legend()
    return _save_figure(figure, path)


def save_image_grid(path, images, *, columns: int, title: str = "", labels: Sequence[str] | None = None) -> Path:
    """A PNG grid of images, ``columns`` a row (e.g. a learned body rendered over a grid of poses).

    Args:
      path: the file to write.
      images: ``(n, H, W, 3)`` in [0, 1].
      columns: images a row.
      title: an optional title.
      labels: optional ``n`` captions.

    Returns:
      The path written.
    """
    dims: dict[str, int] = {}
    array = _shaped("images", images, ("n", "H", "W", 3), dims)
    if columns < 1:
        raise ValueError(f"columns must be positive, got {columns}")
    if labels is not None and len(labels) != dims["n"]:
        raise ValueError(f"labels must have {dims['n']} entries, got {len(labels)}")
    rows = math.ceil(dims["n"] / columns)
    figure = Figure(figsize=(1.1 * columns + 0.2, 1.2 * rows + (0.5 if title else 0.1)), layout="tight")
    axes = figure.subplots(rows, columns, squeeze=False)
    for index, ax in enumerate(axes.ravel()):
        ax.set_xticks([])
        ax.set_yticks([])
        if index < dims["n"]:
            ax.imshow(np.clip(array[index], 0.0, 1.0), interpolation="nearest")
            if labels is not None:
                ax.set_title(labels[index], fontsize=7)
        else:
            ax.axis("off")
    if title:
        figure.suptitle(title, fontsize=10)
    return _save_figure(figure, path)


AXIS_COLORS = ("tab:red", "tab:green", "tab:blue")


def save_principal_axes(path, frames, learned_axes, true_axes=None, *, frame_indices, title: str = "") -> Path:
    """Test frames with the principal axes of ``J`` drawn over them, learned and true.

    Args:
      path: the file to write.
      frames: ``(n, H, W, 3)`` frames in [0, 1].
      learned_axes: ``(n, 3, 2)`` image-plane end points (pixel column, row) of the three
        learned principal axes (smallest moment first) drawn from the image centre.
      true_axes: optional ``(n, 3, 2)`` the same for the true axes (dashed).
      frame_indices: ``n`` labels.
      title: an optional title.

    Returns:
      The path written.
    """
    dims: dict[str, int] = {}
    images = _shaped("frames", frames, ("n", "H", "W", 3), dims)
    learned = _shaped("learned_axes", learned_axes, ("n", 3, 2), dims)
    truth = None if true_axes is None else _shaped("true_axes", true_axes, ("n", 3, 2), dims)
    labels = _shaped("frame_indices", frame_indices, ("n",), dims)
    figure = Figure(figsize=(1.6 * dims["n"] + 0.2, 2.0 + (0.4 if title else 0.0)), layout="tight")
    axes = figure.subplots(1, dims["n"], squeeze=False)[0]
    centre = (dims["W"] - 1) / 2.0, (dims["H"] - 1) / 2.0
    for index, ax in enumerate(axes):
        ax.imshow(np.clip(images[index], 0.0, 1.0), interpolation="nearest")
        for axis in range(3):
            for points, style in ((learned, "-"), (truth, "--")):
                if points is None:
                    continue
                end = points[index, axis]
                ax.plot([centre[0], end[0]], [centre[1], end[1]], style, color=AXIS_COLORS[axis], linewidth=1.2)
        ax.set_xlim(-0.5, dims["W"] - 0.5)
        ax.set_ylim(dims["H"] - 0.5, -0.5)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(f"t={int(labels[index])}", fontsize=8)
    if title:
        figure.suptitle(title, fontsize=9)
    return _save_figure(figure, path)
