"""Rigid-body image datasets on disk: the format, and a loader that checks it.

A dataset is one directory written by ``python -m datagen.generate``::

    images.npy            uint8    (N, T, H, W, 3)  RGB frames, row 0 at the top
    rotations.npy         float64  (N, T, 3, 3)     R_t, body to world (so3jax.so3)
    angular_momentum.npy  float64  (N, T, 3)        Pi_t in the body frame
    metadata.json         format_version, preset, inertia, inverse_inertia, dt, ...

Frame ``images[n, t]`` shows the body at ``rotations[n, t]``; ``angular_momentum[n, t]``
is the momentum at the same instant, frames ``dt`` apart. Physics is simulated in
float64 and stored in float64 (a few MB; cast to float32 where a model wants it).

`load_dataset` memory-maps the arrays (the images of a paper-size 28x28 dataset are
235 MB, larger sizes GBs) and refuses, with the file and the problem named: a missing
file, bad JSON, a newer format version, wrong dtypes or shapes, a truncated array,
metadata that disagrees with the arrays, non-finite values, or matrices that are not
rotations.
"""

import dataclasses
import json
import math
import types
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from jaxtyping import Float, UInt8

FORMAT_VERSION = 1
IMAGES_FILE = "images.npy"
ROTATIONS_FILE = "rotations.npy"
ANGULAR_MOMENTUM_FILE = "angular_momentum.npy"
METADATA_FILE = "metadata.json"
DATASET_FILES = (IMAGES_FILE, ROTATIONS_FILE, ANGULAR_MOMENTUM_FILE, METADATA_FILE)
REQUIRED_METADATA = (
    "format_version",
    "preset",
    "num_trajectories",
    "num_frames",
    "image_size",
    "dt",
    "angular_momentum_norm",
    "inertia",
    "inverse_inertia",
)

ImageArray = UInt8[np.ndarray, "trajectory time height width 3"]
RotationArray = Float[np.ndarray, "trajectory time 3 3"]
MomentumArray = Float[np.ndarray, "trajectory time 3"]

# Stored rotations are float64 products of a unit quaternion; anything further from
# orthonormal than this was not written by datagen.
_ORTHONORMALITY_TOLERANCE = 1e-6


# Generation fields that define a dataset's content; num_workers, for one, does not.
DEFINING_FIELDS = (
    "preset",
    "simulator",
    "num_trajectories",
    "num_frames",
    "dt",
    "angular_momentum_norm",
    "seed",
    "image_size",
)


class DatasetError(ValueError):
    """A dataset directory that is incomplete, corrupt or inconsistent."""


def check_generation(path: str | Path, metadata: Mapping, generation: Mapping, *, source: str) -> None:
    """Refuses a dataset whose metadata contradicts the generation fields a config asks for.

    Args:
      path: the dataset directory, for the message.
      metadata: its ``metadata.json``.
      generation: ``config.dataset.generation`` (or its dict).
      source: where the config comes from, for the message (``"the config"``, a config.json path).

    Raises:
      DatasetError: naming the first field that differs, both values and what to do.
    """
    for field in DEFINING_FIELDS:
        stored, wanted = metadata.get(field), generation.get(field)
        if stored is not None and wanted is not None and stored != wanted:
            raise DatasetError(
                f"dataset {path} has {field}={stored!r} but config.dataset.generation.{field}={wanted!r} in {source}; "
                "it is not the data this config describes: point config.dataset.path elsewhere or remove the directory"
            )


@dataclasses.dataclass(frozen=True)
class RigidBodyDataset:
    """A loaded dataset; arrays are read-only memory maps unless loaded eagerly.

    Attributes:
      images: ``(N, T, H, W, 3)`` uint8 frames.
      rotations: ``(N, T, 3, 3)`` body-to-world rotations.
      angular_momentum: ``(N, T, 3)`` body-frame angular momenta.
      metadata: the parsed ``metadata.json``, read-only.
    """

    images: ImageArray
    rotations: RotationArray
    angular_momentum: MomentumArray
    metadata: Mapping

    @property
    def inverse_inertia(self) -> np.ndarray:
        """``(3, 3)`` body-frame ``J^-1`` the data was simulated with."""
        return np.asarray(self.metadata["inverse_inertia"], dtype=np.float64)

    @property
    def dt(self) -> float:
        """Time between consecutive frames."""
        return float(self.metadata["dt"])


def _open_array(path: Path, dtype: np.dtype, dims: tuple[str | int, ...], mmap: bool) -> np.ndarray:
    # Reads the .npy header first so a truncated file is reported as such, with sizes,
    # rather than as numpy's mmap length error. ``dims`` names free axes by a string.
    try:
        with path.open("rb") as file:
            version = np.lib.format.read_magic(file)
            if version == (1, 0):
                shape, fortran_order, stored_dtype = np.lib.format.read_array_header_1_0(file)
            else:
                shape, fortran_order, stored_dtype = np.lib.format.read_array_header_2_0(file)
            header_bytes = file.tell()
    except (OSError, ValueError) as error:
        raise DatasetError(f"{path}: not a readable .npy file ({error})") from error
    if stored_dtype != dtype:
        raise DatasetError(f"{path}: dtype is {stored_dtype}, expected {np.dtype(dtype)}")
    fixed_dims_match = all(isinstance(d, str) or d == n for d, n in zip(dims, shape, strict=False))
    if len(shape) != len(dims) or not fixed_dims_match:
        raise DatasetError(f"{path}: shape is {shape}, expected ({', '.join(map(str, dims))})")
    expected_bytes = header_bytes + math.prod(shape) * stored_dtype.itemsize
    actual_bytes = path.stat().st_size
    if actual_bytes < expected_bytes:
        raise DatasetError(f"{path}: truncated, {actual_bytes} bytes on disk but its header needs {expected_bytes}")
    if fortran_order:
        raise DatasetError(f"{path}: stored in Fortran order; datagen writes C order")
    return np.load(path, mmap_mode="r" if mmap else None)


def _read_metadata(path: Path) -> dict:
    try:
        metadata = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise DatasetError(f"{path}: not valid JSON ({error})") from error
    if not isinstance(metadata, dict):
        raise DatasetError(f"{path}: expected a JSON object, got {type(metadata).__name__}")
    missing = [key for key in REQUIRED_METADATA if key not in metadata]
    if missing:
        raise DatasetError(f"{path}: missing keys {missing}")
    version = metadata["format_version"]
    if not isinstance(version, int) or version < 1:
        raise DatasetError(f"{path}: format_version must be a positive int, got {version!r}")
    if version > FORMAT_VERSION:
        raise DatasetError(
            f"{path}: format_version {version} is newer than this so3jax reads ({FORMAT_VERSION}); update so3jax"
        )
    return metadata


def _check_against_metadata(directory: Path, arrays: dict[str, np.ndarray], metadata: dict) -> None:
    expected = {
        IMAGES_FILE: (
            metadata["num_trajectories"],
            metadata["num_frames"],
            metadata["image_size"],
            metadata["image_size"],
            3,
        ),
        ROTATIONS_FILE: (metadata["num_trajectories"], metadata["num_frames"], 3, 3),
        ANGULAR_MOMENTUM_FILE: (metadata["num_trajectories"], metadata["num_frames"], 3),
    }
    for name, shape in expected.items():
        if arrays[name].shape != shape:
            raise DatasetError(
                f"{directory / name}: shape {arrays[name].shape} disagrees with {directory / METADATA_FILE} "
                f"(num_trajectories={metadata['num_trajectories']}, num_frames={metadata['num_frames']}, "
                f"image_size={metadata['image_size']} give {shape})"
            )
    inertia = np.asarray(metadata["inertia"], dtype=np.float64)
    inverse_inertia = np.asarray(metadata["inverse_inertia"], dtype=np.float64)
    if inertia.shape != (3, 3) or inverse_inertia.shape != (3, 3):
        raise DatasetError(f"{directory / METADATA_FILE}: inertia and inverse_inertia must be 3x3")
    if not np.allclose(inertia @ inverse_inertia, np.eye(3), atol=1e-8):
        raise DatasetError(f"{directory / METADATA_FILE}: inertia and inverse_inertia are not inverses")
    if not float(metadata["dt"]) > 0:
        raise DatasetError(f"{directory / METADATA_FILE}: dt must be positive, got {metadata['dt']!r}")


def _check_physics(directory: Path, rotations: np.ndarray, momenta: np.ndarray, momentum_norm: float) -> None:
    for name, array in ((ROTATIONS_FILE, rotations), (ANGULAR_MOMENTUM_FILE, momenta)):
        if not np.all(np.isfinite(array)):
            raise DatasetError(f"{directory / name}: contains non-finite values")
    gram = np.einsum("ntki,ntkj->ntij", rotations, rotations)
    orthonormality_error = float(np.max(np.abs(gram - np.eye(3)), initial=0.0))
    determinants = np.linalg.det(rotations)
    if orthonormality_error > _ORTHONORMALITY_TOLERANCE or np.any(determinants < 0):
        raise DatasetError(
            f"{directory / ROTATIONS_FILE}: not rotation matrices (max |R^T R - I| = {orthonormality_error:.3g}, "
            f"min det = {float(np.min(determinants, initial=1.0)):.3g})"
        )
    initial_norms = np.linalg.norm(momenta[:, 0], axis=-1)
    if not np.allclose(initial_norms, momentum_norm, rtol=1e-6):
        raise DatasetError(
            f"{directory / ANGULAR_MOMENTUM_FILE}: |Pi_0| ranges over [{initial_norms.min():.6g}, "
            f"{initial_norms.max():.6g}] but {directory / METADATA_FILE} says angular_momentum_norm={momentum_norm}"
        )


def load_dataset(path: str | Path, *, mmap: bool = True) -> RigidBodyDataset:
    """Loads and checks a dataset directory written by ``datagen.generate``.

    Args:
      path: the dataset directory.
      mmap: memory-map the arrays (read-only) instead of reading them into memory.

    Returns:
      The `RigidBodyDataset`.

    Raises:
      DatasetError: (a ValueError) naming the offending file and the problem.
    """
    directory = Path(path)
    if not directory.is_dir():
        raise DatasetError(f"{directory}: no such dataset directory")
    for name in DATASET_FILES:
        if not (directory / name).is_file():
            raise DatasetError(f"{directory / name}: missing; a complete dataset has {', '.join(DATASET_FILES)}")
    metadata = _read_metadata(directory / METADATA_FILE)
    arrays = {
        IMAGES_FILE: _open_array(directory / IMAGES_FILE, np.dtype(np.uint8), ("N", "T", "H", "W", 3), mmap),
        ROTATIONS_FILE: _open_array(directory / ROTATIONS_FILE, np.dtype(np.float64), ("N", "T", 3, 3), mmap),
        ANGULAR_MOMENTUM_FILE: _open_array(
            directory / ANGULAR_MOMENTUM_FILE, np.dtype(np.float64), ("N", "T", 3), mmap
        ),
    }
    _check_against_metadata(directory, arrays, metadata)
    _check_physics(
        directory, arrays[ROTATIONS_FILE], arrays[ANGULAR_MOMENTUM_FILE], float(metadata["angular_momentum_norm"])
    )
    return RigidBodyDataset(
        images=arrays[IMAGES_FILE],
        rotations=arrays[ROTATIONS_FILE],
        angular_momentum=arrays[ANGULAR_MOMENTUM_FILE],
        metadata=types.MappingProxyType(metadata),
    )
