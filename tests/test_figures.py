"""so3jax.figures: every figure is written atomically, opens as the right format, checks shapes."""

import stat

import numpy as np
import pytest
from matplotlib._pylab_helpers import Gcf
from matplotlib.figure import Figure
from PIL import Image

from so3jax import figures

T, SIZE = 5, 8


def _rotations(rng, count):
    # QR of a Gaussian matrix, signs fixed so that the factor is unique, then det = +1.
    q, r = np.linalg.qr(rng.standard_normal((count, 3, 3)))
    q = q * np.sign(np.diagonal(r, axis1=-2, axis2=-1))[:, None, :]
    q[np.linalg.det(q) < 0, :, 2] *= -1
    return q


def _binary_images(rng, shape):
    # Values in {0, 1}: at most 8 colours, so the GIF's palette holds them exactly.
    return rng.integers(0, 2, shape).astype(float)


def _opened(path, fmt):
    """Checks ``path`` is a complete ``fmt`` image and returns it opened afresh (use ``with``)."""
    assert path.is_file() and path.stat().st_size > 0
    with Image.open(path) as image:
        image.verify()  # a truncated or corrupt file raises here
    image = Image.open(path)
    assert image.format == fmt
    return image


def _size(path):
    with Image.open(path) as image:
        return image.size


def _names(directory):
    return sorted(entry.name for entry in directory.iterdir())


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def _png_calls(rng):
    """File name -> (function, args, kwargs) of one call of every PNG figure."""
    rotations = _rotations(rng, 3 * T).reshape(3, T, 3, 3)
    times = np.arange(T)
    momenta = rng.standard_normal((3, T, 3))
    momenta[1, ::2] = np.nan  # encoded momenta at every other frame only
    invariants = rng.uniform(0.5, 1.5, (6, T))
    records = [{"step": s, "split": "train", "total": 1.0 / (s + 1), "ae": 0.5 / (s + 1)} for s in range(4)]
    moments = np.array([0.2, 0.35, 0.45])
    images = rng.uniform(size=(2, 2, T, SIZE, SIZE, 3))
    invariant_names = (
        "true_energy",
        "encoded_energy",
        "predicted_energy",
        "true_norm",
        "encoded_norm",
        "predicted_norm",
    )
    horizon = {"model": (np.linspace(1, 3, T), np.full(T, 0.3)), "repeat last frame": (np.full(T, 4.0), np.ones(T))}
    by_view = [  # an empty bin (no frames there) has no statistics
        {"face_on_deg": [0.0, 10.0], "fraction_of_frames": 0.0, "mean_rad": None, "median_rad": None,
         "fraction_within_0.2_rad": None, "share_of_misses": 0.0},
        {"face_on_deg": [10.0, 55.0], "fraction_of_frames": 1.0, "mean_rad": 0.3, "median_rad": 0.2,
         "fraction_within_0.2_rad": 0.6, "share_of_misses": 1.0},
    ]  # fmt: skip
    return {
        "strip.png": (figures.save_image_strip, tuple(images), {"frame_indices": range(10, 10 + T), "title": "strip"}),
        "s2s2.png": (figures.save_s2s2_trajectories, tuple(rotations[:2]), {"true_rotations": rotations[2]}),
        "inertia.png": (figures.save_inertia_comparison, (moments, moments[::-1]), {"axis_angles_deg": [3, 45, 89]}),
        "momentum.png": (figures.save_momentum_trajectories, (times, *momenta), {}),
        "energy.png": (figures.save_energy_and_casimir, (times,), dict(zip(invariant_names, invariants, strict=True))),
        "loss.png": (figures.save_loss_curves, (records,), {}),
        "horizon.png": (figures.save_horizon_curves, (horizon,), {"scored_frames": range(2, 2 + T)}),
        "grid.png": (figures.save_image_grid, (images[0, 0],), {"columns": 2, "labels": [str(t) for t in range(T)]}),
        "by_view.png": (figures.save_residual_by_view, (by_view,), {}),
        "axes.png": (
            figures.save_principal_axes,
            (images[0, 0], rng.uniform(0, SIZE, size=(T, 3, 2)), rng.uniform(0, SIZE, size=(T, 3, 2))),
            {"frame_indices": range(T), "title": "axes"},
        ),
    }


@pytest.mark.parametrize(
    "name",
    [
        "strip.png",
        "s2s2.png",
        "inertia.png",
        "momentum.png",
        "energy.png",
        "loss.png",
        "horizon.png",
        "grid.png",
        "by_view.png",
        "axes.png",
    ],
)
def test_every_png_figure_is_written_whole_and_alone(tmp_path, rng, name):
    function, args, kwargs = _png_calls(rng)[name]
    target = tmp_path / "nested" / "dir" / name  # parent directories are created
    written = function(str(target), *args, **kwargs)  # a str path is accepted, a Path returned
    assert written == target
    with _opened(target, "PNG") as image:
        assert image.width > 100 and image.height > 100
    assert _names(target.parent) == [name]  # no temporary file left beside it
    assert stat.S_IMODE(target.stat().st_mode) & 0o044, "mkstemp's owner-only mode leaked to the figure"
    assert Gcf.get_num_fig_managers() == 0  # nothing registered with pyplot


def test_image_strip_shows_the_frames_and_grows_with_trajectories(tmp_path):
    # Truth pure red, prediction pure green: nearest interpolation keeps them pure in the PNG.
    red = np.zeros((1, 3, SIZE, SIZE, 3))
    red[..., 0] = 1.0
    green = np.roll(red, 1, axis=-1)
    one = figures.save_image_strip(tmp_path / "one.png", red, green, frame_indices=[0, 4, 8])
    with _opened(one, "PNG") as image:
        pixels = np.asarray(image.convert("RGB")).reshape(-1, 3)
    assert (pixels == [255, 0, 0]).all(axis=1).sum() > 100
    assert (pixels == [0, 255, 0]).all(axis=1).sum() > 100
    two = figures.save_image_strip(
        tmp_path / "two.png", np.concatenate([red, red]), np.concatenate([green, green]), frame_indices=[0, 4, 8]
    )
    assert _size(two)[1] > _size(one)[1]


def test_rollout_gif_has_every_frame_truth_left_prediction_right(tmp_path, rng):
    scale = 3
    truth = _binary_images(rng, (T, SIZE, SIZE, 3))
    prediction = _binary_images(rng, (T, SIZE, SIZE, 3))
    assert all((truth[t] != truth[t + 1]).any() for t in range(T - 1))  # consecutive frames differ
    path = figures.save_rollout_gif(tmp_path / "rollout.gif", truth, prediction, scale=scale, frame_duration_ms=120)
    assert _names(tmp_path) == ["rollout.gif"]
    side = SIZE * scale
    with _opened(path, "GIF") as image:
        assert image.n_frames == T
        assert image.size == (2 * side + 2, side)
        assert image.info["loop"] == 0
        for t in (0, T - 1):
            image.seek(t)
            frame = np.asarray(image.convert("RGB"))
            assert frame[:, :side][::scale, ::scale].tolist() == (truth[t] * 255).astype(np.uint8).tolist()
            assert frame[:, side + 2 :][::scale, ::scale].tolist() == (prediction[t] * 255).astype(np.uint8).tolist()
            assert (frame[:, side : side + 2] == 255).all()  # the white gap
            assert image.info["duration"] == 120
    # Nearest-neighbour upscaling: every block of scale x scale pixels is one colour.
    blocks = frame[:, :side].reshape(SIZE, scale, SIZE, scale, 3)
    assert (blocks == blocks[:, :1, :, :1]).all()


def test_rollout_gif_merges_repeated_frames_but_keeps_the_playing_time(tmp_path, rng):
    # Pillow always merges a frame identical to its predecessor (documented behaviour).
    truth = _binary_images(rng, (T, SIZE, SIZE, 3))
    truth[2] = truth[1]
    prediction = truth.copy()
    durations = []
    with Image.open(
        figures.save_rollout_gif(tmp_path / "still.gif", truth, prediction, frame_duration_ms=100)
    ) as image:
        assert image.n_frames == T - 1
        for t in range(image.n_frames):
            image.seek(t)
            durations.append(image.info["duration"])
    assert sum(durations) == T * 100


def test_s2s2_figure_accepts_no_true_curve(tmp_path, rng):
    rotations = _rotations(rng, 2 * T).reshape(2, T, 3, 3)
    np.testing.assert_allclose(np.linalg.det(rotations), 1.0, atol=1e-12)
    path = figures.save_s2s2_trajectories(tmp_path / "s2.png", rotations[0], rotations[1])
    assert _size(path)[0] > 100


def test_inertia_figure_is_wider_with_the_axis_angles(tmp_path):
    moments = [0.2, 0.3, 0.5]
    alone = figures.save_inertia_comparison(tmp_path / "alone.png", moments, moments)
    both = figures.save_inertia_comparison(tmp_path / "both.png", moments, moments, axis_angles_deg=[1.0, 2.0, 3.0])
    assert _size(both)[0] > _size(alone)[0]


def _metrics_records():
    # As MetricsLog writes them: floats, and lists for tensors, which the figure must ignore.
    records = []
    for step in range(0, 500, 50):
        records.append({
            "step": step, "split": "train", "total": 2.0 / (step + 1), "ae": 1.0 / (step + 1),
            "dyn": 0.5 / (step + 1), "latent_rotation": 0.0, "learning_rate": 1e-3,
            "inverse_inertia": [[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 3.0]],
        })  # fmt: skip
        if step % 100 == 0:
            records.append({"step": step, "split": "val", "total": 2.5 / (step + 1), "ae": 1.2 / (step + 1)})
    return records


def test_loss_curves_plot_the_loss_keys_and_ignore_the_rest(tmp_path):
    records = _metrics_records()
    many = figures.save_loss_curves(tmp_path / "many.png", records)
    with _opened(many, "PNG") as image:
        assert image.width > 100
    # Only "total" and lists: one panel, as large as a log with "total" alone.
    total_only = [{"step": r["step"], "split": r["split"], "total": r["total"]} for r in records]
    with_lists = [{**r, "inverse_inertia": [1.0, 2.0], "energy": [0.1, 0.2]} for r in total_only]
    single = figures.save_loss_curves(tmp_path / "single.png", total_only)
    single_with_lists = figures.save_loss_curves(tmp_path / "lists.png", with_lists)
    assert _size(single_with_lists) == _size(single)
    # Three positive loss keys (total, ae, dyn) take more room than one; latent_rotation,
    # 0 throughout, does not apply and gets no panel.
    assert _size(many)[0] > _size(single)[0]
    without_zero_term = [{k: v for k, v in r.items() if k != "latent_rotation"} for r in records]
    assert _size(figures.save_loss_curves(tmp_path / "no_zero.png", without_zero_term)) == _size(many)
    assert sorted(entry.name for entry in tmp_path.iterdir()) == ["lists.png", "many.png", "no_zero.png", "single.png"]


def test_loss_curves_refuse_records_without_losses(tmp_path):
    records = [{"step": 0, "split": "train", "learning_rate": 1e-3, "inverse_inertia": [1.0, 2.0, 3.0]}]
    with pytest.raises(ValueError, match="no record"):
        figures.save_loss_curves(tmp_path / "loss.png", records)
    with pytest.raises(ValueError, match="no record"):
        figures.save_loss_curves(tmp_path / "loss.png", [{"step": 0, "split": "val", "total": [1.0]}])
    with pytest.raises(ValueError, match=r"records\[0\] has no 'step'"):
        figures.save_loss_curves(tmp_path / "loss.png", [{"split": "train", "total": 1.0}])
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda p: figures.save_image_strip(p, np.zeros((1, 3, 4, 4, 3)), np.zeros((1, 2, 4, 4, 3)), frame_indices=[0, 1, 2]),
         r"predicted must have shape \(n, T, H, W, 3\) with n=1, T=3, H=4, W=4, got \(1, 2, 4, 4, 3\)"),
        (lambda p: figures.save_image_strip(p, np.zeros((1, 3, 4, 4, 3)), np.zeros((1, 3, 4, 4, 3)), frame_indices=[0, 1]),
         r"frame_indices must have shape .*got \(2,\)"),
        (lambda p: figures.save_image_strip(p, np.zeros((3, 4, 4, 3)), np.zeros((3, 4, 4, 3)), frame_indices=[0, 1, 2]),
         r"ground_truth must have shape .*got \(3, 4, 4, 3\)"),
        (lambda p: figures.save_rollout_gif(p, np.zeros((3, 4, 4, 3)), np.zeros((3, 4, 5, 3))),
         r"predicted must have shape .*got \(3, 4, 5, 3\)"),
        (lambda p: figures.save_rollout_gif(p, np.zeros((3, 4, 4, 4)), np.zeros((3, 4, 4, 4))),
         r"ground_truth must have shape \(T, H, W, 3\), got \(3, 4, 4, 4\)"),
        (lambda p: figures.save_rollout_gif(p, np.zeros((0, 4, 4, 3)), np.zeros((0, 4, 4, 3))), r"ground_truth .*got \(0,"),
        (lambda p: figures.save_rollout_gif(p, np.zeros((2, 4, 4, 3)), np.zeros((2, 4, 4, 3)), scale=0), "scale"),
        (lambda p: figures.save_s2s2_trajectories(p, np.zeros((4, 3, 3)), np.zeros((4, 3, 3)), true_rotations=np.zeros((5, 3, 3))),
         r"true_rotations .*got \(5, 3, 3\)"),
        (lambda p: figures.save_inertia_comparison(p, np.ones(3), np.ones(4)), r"true_moments .*got \(4,\)"),
        (lambda p: figures.save_inertia_comparison(p, np.ones(3), np.ones(3), axis_angles_deg=[1.0]), "axis_angles_deg"),
        (lambda p: figures.save_momentum_trajectories(p, np.arange(4), np.zeros((4, 3)), np.zeros((4, 2)), np.zeros((4, 3))),
         r"encoded_momenta .*got \(4, 2\)"),
        (lambda p: figures.save_energy_and_casimir(
            p, np.arange(4), true_energy=np.ones(4), encoded_energy=np.ones(4), predicted_energy=np.ones(3),
            true_norm=np.ones(4), encoded_norm=np.ones(4), predicted_norm=np.ones(4)),
         r"predicted_energy must have shape \(T,\) with T=4, got \(3,\)"),
        (lambda p: figures.save_horizon_curves(p, {"model": (np.ones(3), np.ones(2))}, scored_frames=[1, 2, 3]),
         r"curves\['model'\]\[1\] .*got \(2,\)"),
        (lambda p: figures.save_horizon_curves(p, {"model": np.ones(3)}, scored_frames=[1, 2, 3]), r"curves\['model'\]"),
        (lambda p: figures.save_horizon_curves(p, {}, scored_frames=[1, 2, 3]), "curves"),
        (lambda p: figures.save_image_grid(p, np.zeros((3, 4, 4)), columns=2), r"images must have shape"),
        (lambda p: figures.save_image_grid(p, np.zeros((3, 4, 4, 3)), columns=2, labels=["a"]), "labels"),
        (lambda p: figures.save_principal_axes(p, np.zeros((2, 4, 4, 3)), np.zeros((2, 2, 2)), frame_indices=[0, 1]),
         r"learned_axes must have shape \(n, 3, 2\) with n=2"),
        (lambda p: figures.save_loss_curves(p.with_suffix(".nope"), [{"step": 0, "split": "train", "total": 1.0}]), "path"),
    ],
)  # fmt: skip
def test_bad_inputs_raise_naming_the_argument_before_writing(tmp_path, call, message):
    target = tmp_path / "out" / "figure.png"
    with pytest.raises(ValueError, match=message):
        call(target)
    assert not (tmp_path / "out").exists()  # refused before any directory or file was made


def test_failed_write_keeps_the_old_figure_and_leaves_no_temporary(tmp_path, monkeypatch):
    target = tmp_path / "momentum.png"
    target.write_bytes(b"old figure")

    def interrupted(self, stream, **kwargs):
        stream.write(b"\x89PNG half a figure")
        raise KeyboardInterrupt

    monkeypatch.setattr(Figure, "savefig", interrupted)
    with pytest.raises(KeyboardInterrupt):
        figures.save_momentum_trajectories(target, np.arange(3), *np.zeros((3, 3, 3)))
    assert target.read_bytes() == b"old figure"
    assert _names(tmp_path) == ["momentum.png"]


def test_principal_axis_overlays_project_through_the_datasets_camera():
    # J's smallest moment along body x, at the identity pose: that axis points to image
    # right of the centre, the largest (z) at the camera, i.e. onto the centre itself.
    import types

    from so3jax import report

    dataset = types.SimpleNamespace(metadata={"camera": {"position": [0.0, 0.0, 3.6], "fovy_degrees": 30.0}})
    latent = {
        "alignment": {"body_rotation": np.eye(3).tolist()},
        "inertia": {
            "learned_inertia": np.diag([0.1, 0.4, 0.5]).tolist(),
            "true_inertia": np.diag([1.0, 4.0, 5.0]).tolist(),
        },
    }
    learned, true = report._axis_overlays(dataset, np.eye(3)[None], np.eye(3)[None], latent, 28)
    centre = 13.5
    assert learned[0, 0, 0] > centre + 3 and abs(learned[0, 0, 1] - centre) < 1e-9  # x: right
    assert learned[0, 1, 1] < centre - 3 and abs(learned[0, 1, 0] - centre) < 1e-9  # y: up (rows grow downward)
    np.testing.assert_allclose(learned[0, 2], [centre, centre], atol=1e-9)  # z: toward the camera
    np.testing.assert_allclose(np.abs(true - centre), np.abs(learned - centre), atol=1e-9)
