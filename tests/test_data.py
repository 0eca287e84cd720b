"""so3jax.data.load_dataset: a round trip, and a clear error for every corruption."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from so3jax import data

N, T, SIZE = 3, 4, 16


def _write_dataset(directory, **metadata_overrides):
    # Written by hand from the documented format, independently of datagen.
    directory.mkdir()
    rng = np.random.default_rng(0)
    rotations = Rotation.random(N * T, random_state=1).as_matrix().reshape(N, T, 3, 3)
    momenta = rng.standard_normal((N, T, 3))
    momenta *= 50.0 / np.linalg.norm(momenta, axis=-1, keepdims=True)
    images = rng.integers(0, 256, (N, T, SIZE, SIZE, 3), dtype=np.uint8)
    np.save(directory / data.IMAGES_FILE, images)
    np.save(directory / data.ROTATIONS_FILE, rotations)
    np.save(directory / data.ANGULAR_MOMENTUM_FILE, momenta)
    inverse_inertia = np.diag([2.4, 0.71, 0.6])
    metadata = {
        "format_version": data.FORMAT_VERSION,
        "preset": "uniform_prism",
        "num_trajectories": N,
        "num_frames": T,
        "image_size": SIZE,
        "dt": 1e-3,
        "angular_momentum_norm": 50.0,
        "inertia": np.linalg.inv(inverse_inertia).tolist(),
        "inverse_inertia": inverse_inertia.tolist(),
    }
    metadata.update(metadata_overrides)
    (directory / data.METADATA_FILE).write_text(json.dumps(metadata))
    return images, rotations, momenta


@pytest.fixture
def dataset_dir(tmp_path):
    directory = tmp_path / "dataset"
    _write_dataset(directory)
    return directory


def test_round_trip_memory_maps_read_only_arrays(tmp_path):
    images, rotations, momenta = _write_dataset(tmp_path / "dataset")
    dataset = data.load_dataset(tmp_path / "dataset")
    np.testing.assert_array_equal(dataset.images, images)
    np.testing.assert_array_equal(dataset.rotations, rotations)
    np.testing.assert_array_equal(dataset.angular_momentum, momenta)
    assert isinstance(dataset.images, np.memmap) and not dataset.images.flags.writeable
    assert dataset.dt == 1e-3 and dataset.metadata["preset"] == "uniform_prism"
    np.testing.assert_array_equal(dataset.inverse_inertia, np.diag([2.4, 0.71, 0.6]))
    with pytest.raises(TypeError):
        dataset.metadata["preset"] = "other"  # metadata is read-only too
    eager = data.load_dataset(tmp_path / "dataset", mmap=False)
    assert not isinstance(eager.images, np.memmap)
    np.testing.assert_array_equal(eager.images, images)


def test_a_missing_directory_is_named(tmp_path):
    with pytest.raises(data.DatasetError, match="no such dataset directory"):
        data.load_dataset(tmp_path / "nowhere")


@pytest.mark.parametrize("name", data.DATASET_FILES)
def test_a_missing_file_is_named(dataset_dir, name):
    (dataset_dir / name).unlink()
    with pytest.raises(data.DatasetError, match=f"{name}: missing"):
        data.load_dataset(dataset_dir)


def _rewrite_metadata(directory, **changes):
    path = directory / data.METADATA_FILE
    metadata = json.loads(path.read_text())
    metadata.update(changes)
    path.write_text(json.dumps(metadata))


def test_corrupt_json_is_named(dataset_dir):
    (dataset_dir / data.METADATA_FILE).write_text('{"format_version": 1,')
    with pytest.raises(data.DatasetError, match="metadata.json: not valid JSON"):
        data.load_dataset(dataset_dir)


def test_a_newer_format_version_is_refused(dataset_dir):
    _rewrite_metadata(dataset_dir, format_version=data.FORMAT_VERSION + 1)
    with pytest.raises(data.DatasetError, match="metadata.json: format_version 2 is newer"):
        data.load_dataset(dataset_dir)


def test_missing_metadata_keys_are_listed(dataset_dir):
    path = dataset_dir / data.METADATA_FILE
    metadata = json.loads(path.read_text())
    del metadata["dt"]
    path.write_text(json.dumps(metadata))
    with pytest.raises(data.DatasetError, match="metadata.json: missing keys \\['dt'\\]"):
        data.load_dataset(dataset_dir)


@pytest.mark.parametrize(
    ("name", "replacement", "problem"),
    [
        (data.IMAGES_FILE, np.zeros((N, T, SIZE, SIZE, 3), np.int16), "dtype is int16, expected uint8"),
        (data.ROTATIONS_FILE, np.zeros((N, T, 3, 3), np.float32), "dtype is float32, expected float64"),
        (data.ROTATIONS_FILE, np.zeros((N, T, 9)), "shape is \\(3, 4, 9\\), expected \\(N, T, 3, 3\\)"),
        (data.ANGULAR_MOMENTUM_FILE, np.zeros((N, T, 4)), "shape is \\(3, 4, 4\\), expected \\(N, T, 3\\)"),
        (data.IMAGES_FILE, np.zeros((N, T, SIZE, SIZE), np.uint8), "shape is .*expected \\(N, T, H, W, 3\\)"),
    ],
)
def test_wrong_dtypes_and_shapes_are_named(dataset_dir, name, replacement, problem):
    np.save(dataset_dir / name, replacement)
    with pytest.raises(data.DatasetError, match=f"{name}: {problem}"):
        data.load_dataset(dataset_dir)


@pytest.mark.parametrize("name", [data.IMAGES_FILE, data.ROTATIONS_FILE])
def test_a_truncated_array_is_named(dataset_dir, name):
    path = dataset_dir / name
    path.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(data.DatasetError, match=f"{name}: truncated, \\d+ bytes on disk but its header needs \\d+"):
        data.load_dataset(dataset_dir)


def test_a_file_that_is_not_npy_is_named(dataset_dir):
    (dataset_dir / data.ROTATIONS_FILE).write_bytes(b"not a numpy file at all")
    with pytest.raises(data.DatasetError, match="rotations.npy: not a readable .npy file"):
        data.load_dataset(dataset_dir)


@pytest.mark.parametrize(
    ("changes", "problem"),
    [
        ({"num_trajectories": N + 1}, "images.npy: shape \\(3, 4, 16, 16, 3\\) disagrees with .*metadata.json"),
        ({"num_frames": T - 1}, "images.npy: shape .* disagrees"),
        ({"image_size": 28}, "images.npy: shape .* disagrees .*image_size=28"),
        ({"inverse_inertia": np.eye(3).tolist()}, "metadata.json: inertia and inverse_inertia are not inverses"),
        ({"dt": 0.0}, "metadata.json: dt must be positive"),
        ({"angular_momentum_norm": 40.0}, "angular_momentum.npy: \\|Pi_0\\| .* angular_momentum_norm=40.0"),
    ],
)
def test_metadata_that_disagrees_with_the_arrays_is_named(dataset_dir, changes, problem):
    _rewrite_metadata(dataset_dir, **changes)
    with pytest.raises(data.DatasetError, match=problem):
        data.load_dataset(dataset_dir)


def test_matrices_that_are_not_rotations_are_refused(dataset_dir):
    rotations = np.load(dataset_dir / data.ROTATIONS_FILE)
    rotations[1, 2] *= -1.0  # orthogonal, determinant -1: a reflection
    np.save(dataset_dir / data.ROTATIONS_FILE, rotations)
    with pytest.raises(data.DatasetError, match="rotations.npy: not rotation matrices .*min det = -1"):
        data.load_dataset(dataset_dir)


def test_non_finite_values_are_refused(dataset_dir):
    momenta = np.load(dataset_dir / data.ANGULAR_MOMENTUM_FILE)
    momenta[0, 3, 1] = np.nan
    np.save(dataset_dir / data.ANGULAR_MOMENTUM_FILE, momenta)
    with pytest.raises(data.DatasetError, match="angular_momentum.npy: contains non-finite values"):
        data.load_dataset(dataset_dir)
