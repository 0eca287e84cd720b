r"""Writes a rigid-body image dataset: ``python -m datagen.generate --config=... --out_dir=DIR``.

Example, the paper's uniform cube (1000 x 100 frames at 28x28, ~10 s on 2 cores)::

    python -m datagen.generate --config=datagen/configs/uniform_cube.py --out_dir=data/uniform_cube
    python -m datagen.generate --config=datagen/configs/tiny.py --out_dir=/tmp/tiny \
        --config.num_trajectories=8 --config.image_size=64

A box of your own, the ``custom`` preset (`datagen.custom_body`: its fields, their
meaning and their checks)::

    python -m datagen.generate --config=datagen/configs/default.py --config.preset=custom \
        --config.body.half_extents=0.6,0.4,0.2 --config.body.inclusions='0.3,0.2,0.1,2.0,0.1' --out_dir=DIR

This file is the boundary where the ConfigDict is unpacked: everything below it takes
plain arguments. All input is checked before any work starts (`plan_generation`);
simulation runs in float64 in this process, and frames are rendered by
``num_workers`` processes, each with its own renderer, straight into a memory-mapped
``images.npy``. The dataset is written to a hidden sibling directory and renamed into
place at the end, so an interrupted run never leaves a directory that looks whole.
Every frame depends only on its stored rotation and every trajectory only on its own
seed, so the arrays are byte-identical whatever the number of workers.
"""

import dataclasses
import datetime
import glob
import json
import math
import os
import shlex
import shutil
import socket
import sys
import time
import warnings
from pathlib import Path

import ml_collections
import numpy as np
import tqdm
from absl import app, flags
from ml_collections import config_flags

from datagen import custom_body, render, scene, simulate
from so3jax import command_line, data, networks


@dataclasses.dataclass(frozen=True)
class GenerationRequest:
    """Everything that defines a dataset, as plain values (see datagen/configs/default.py)."""

    preset: str
    simulator: str
    num_trajectories: int
    num_frames: int
    dt: float
    substeps: int
    angular_momentum_norm: float
    seed: int
    image_size: int
    num_workers: int
    allow_nonphysical_inertia: bool
    out_dir: Path
    body: custom_body.BodyFields = custom_body.BodyFields()
    overwrite: bool = False
    command: str = ""


def request_from_config(
    config: ml_collections.ConfigDict, *, out_dir: str | Path, overwrite: bool = False, command: str = ""
) -> GenerationRequest:
    """Unpacks a dataset config into a `GenerationRequest` (no validation yet).

    Args:
      config: a config from ``datagen/configs``.
      out_dir: the dataset directory to create.
      overwrite: replace an existing dataset at ``out_dir``.
      command: the command line, recorded in the metadata.

    Returns:
      The request.
    """
    not_top_level = {"out_dir", "body", "overwrite", "command"}
    fields = {field.name for field in dataclasses.fields(GenerationRequest)} - not_top_level
    return GenerationRequest(
        **{name: config[name] for name in sorted(fields)},
        out_dir=Path(out_dir),
        body=custom_body.BodyFields.from_mapping(config.get("body")),
        overwrite=overwrite,
        command=command,
    )


@dataclasses.dataclass(frozen=True)
class GenerationPlan:
    """A validated request with what it resolved to."""

    request: GenerationRequest
    preset: scene.Preset
    simulator: simulate.LiePoissonSimulator | simulate.MujocoSimulator
    scene_xml: str
    num_workers: int
    renderer_info: dict


def _is_int(value) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool)


def _basic_problems(request: GenerationRequest) -> list[str]:
    problems = []
    positive_ints = {"num_trajectories": 1, "num_frames": 2, "substeps": 1, "num_workers": 0, "seed": 0}
    for name, minimum in positive_ints.items():
        value = getattr(request, name)
        if not _is_int(value) or value < minimum:
            problems.append(f"{name} must be an int >= {minimum}, got {value!r}")
    for name in ("dt", "angular_momentum_norm"):
        value = getattr(request, name)
        if not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
            problems.append(f"{name} must be a positive finite number, got {value!r}")
    size = request.image_size
    if not _is_int(size) or not render.MIN_IMAGE_SIZE <= size <= render.MAX_IMAGE_SIZE:
        problems.append(
            f"image_size must be an int in [{render.MIN_IMAGE_SIZE}, {render.MAX_IMAGE_SIZE}] "
            f"(smaller frames do not show the orientation), got {size!r}"
        )
    if request.preset == custom_body.PRESET_NAME:
        problems += custom_body.body_problems(request.body)
    elif request.preset in scene.PRESETS:
        problems += custom_body.fields_differ_from_defaults(request.body)
    else:
        problems.append(f"unknown preset {request.preset!r}; known presets: {', '.join(custom_body.PRESET_NAMES)}")
    if request.simulator not in simulate.SIMULATORS:
        problems.append(f"unknown simulator {request.simulator!r}; known simulators: {', '.join(simulate.SIMULATORS)}")
    out_dir = request.out_dir
    if out_dir.exists():
        if not out_dir.is_dir():
            problems.append(f"out_dir {out_dir} exists and is not a directory")
        elif (out_dir / data.METADATA_FILE).exists():
            if not request.overwrite:
                problems.append(f"out_dir {out_dir} already holds a dataset; pass --overwrite to replace it")
        elif entries := sorted(path.name for path in out_dir.iterdir()):
            shown = ", ".join(entries[:4]) + (", ..." if len(entries) > 4 else "")
            problems.append(
                f"out_dir {out_dir} exists and is not empty ({shown}) but has no {data.METADATA_FILE}, so it is not "
                "a dataset; refusing to touch it: remove it, or choose another out_dir "
                "(config.dataset.path for experiments.run)"
            )
    elif not out_dir.parent.is_dir():
        problems.append(f"the parent of out_dir, {out_dir.parent}, is not a directory")
    return problems


def dataset_bytes(num_trajectories: int, num_frames: int, image_size: int) -> int:
    """Bytes on disk of a dataset, excluding the small metadata and .npy headers.

    Args:
      num_trajectories: ``N``.
      num_frames: ``T``.
      image_size: frame side in pixels.

    Returns:
      Bytes of images, rotations and momenta together.
    """
    per_frame = image_size * image_size * 3 + (9 + 3) * 8
    return num_trajectories * num_frames * per_frame


def plan_generation(request: GenerationRequest) -> GenerationPlan:
    """Checks every input before any work starts.

    Args:
      request: the request.

    Returns:
      The `GenerationPlan`.

    Raises:
      ValueError: every problem found, one a line (bad fields, unknown preset or
        simulator, bad custom body fields or body fields set for another preset, an
        inertia the simulator refuses, an unusable out_dir, too little disk space).
      RuntimeError: rendering does not work on this machine.

    Warns:
      FastSpinWarning: a custom body that turns further a frame than the presets' bodies.
    """
    problems = _basic_problems(request)
    if problems:
        raise ValueError("invalid dataset request:\n  " + "\n  ".join(problems))
    preset = custom_body.resolve_preset(request.preset, request.body)
    if request.preset == custom_body.PRESET_NAME:
        check_mujoco_inertia(preset)
        message = custom_body.fast_spin_message(
            preset, angular_momentum_norm=request.angular_momentum_norm, dt=request.dt
        )
        if message:
            warnings.warn(message, custom_body.FastSpinWarning, stacklevel=2)
    num_workers = render.resolve_num_workers(request.num_workers, request.num_trajectories)
    simulator = simulate.make_simulator(
        request.simulator,
        preset,
        num_threads=num_workers,
        allow_nonphysical_inertia=request.allow_nonphysical_inertia,
    )
    needed = dataset_bytes(request.num_trajectories, request.num_frames, request.image_size)
    free = shutil.disk_usage(request.out_dir.parent).free
    if needed > free:
        raise ValueError(
            f"the dataset needs {needed / 1e9:.2f} GB but {request.out_dir.parent} has {free / 1e9:.2f} GB free"
        )
    scene_xml = scene.scene_xml(preset.body, image_size=request.image_size)
    renderer_info = render.check_scene_renders(scene_xml, request.image_size)
    return GenerationPlan(request, preset, simulator, scene_xml, num_workers, renderer_info)


def check_mujoco_inertia(preset: scene.Preset) -> None:
    """Checks that MuJoCo computes a mass-distribution preset's ``J``, mass and centre from its geoms.

    The simulators take ``J`` from different places (MuJoCo from the geoms, Lie-Poisson
    from `datagen.scene.inertia_from_mass_distribution`); this holds them together for
    a body no test has seen.

    Args:
      preset: a preset whose ``inertia_source`` is ``"mass distribution"``.

    Raises:
      RuntimeError: they disagree (a bug, not a user error).
    """
    model = simulate.MujocoSimulator(scene.scene_xml(preset.body)).model(1e-3)
    from_geoms = simulate.mujoco_body_inertia(model)
    scale = float(np.trace(preset.inertia))
    if (
        not np.allclose(from_geoms, preset.inertia, rtol=0, atol=1e-10 * scale)
        or not np.allclose(model.body_ipos[1], 0.0, atol=1e-10)
        or not math.isclose(model.body_mass[1], preset.body.total_mass, rel_tol=1e-10)
    ):
        raise RuntimeError(
            f"MuJoCo's inertia from the geoms, {from_geoms.tolist()} (centre {model.body_ipos[1].tolist()}, mass "
            f"{model.body_mass[1]}), differs from the mass distribution's, {preset.inertia.tolist()} "
            f"(mass {preset.body.total_mass}): a bug in datagen.scene"
        )


def _render_in_process(plan: GenerationPlan, rotations: np.ndarray, images: np.ndarray, bar: tqdm.tqdm) -> None:
    with render.FrameRenderer(plan.scene_xml, plan.request.image_size) as renderer:
        for start, stop in render.trajectory_ranges(len(rotations), 1):
            renderer.render_many(rotations[start:stop], out=images[start:stop])
            bar.update((stop - start) * rotations.shape[1])


def camera_metadata(body: scene.RigidBody) -> dict:
    """The camera and lighting, as a JSON-ready dict for a dataset's metadata.

    Args:
      body: the body the camera frames.

    Returns:
      Position, target, field of view, projection, image axes, lighting, background.
    """
    return {
        "position": [0.0, 0.0, scene.camera_distance(body)],
        "looks_at": [0.0, 0.0, 0.0],
        "fovy_degrees": scene.CAMERA_FOVY_DEGREES,
        "projection": "perspective",
        "image_axes": "world +x is image right, world +y is image up, the camera looks along world -z",
        "lighting": "directional key light along the view axis (0.65) plus headlight ambient (0.35), no specular",
        "background": "black",
    }


def dataset_metadata(plan: GenerationPlan, drift: dict[str, float]) -> dict:
    """The metadata.json content, except ``provenance`` (which varies between runs).

    Args:
      plan: the validated plan.
      drift: `datagen.simulate.invariant_drift` of the simulated trajectories.

    Returns:
      JSON-ready dict.
    """
    request, preset, body = plan.request, plan.preset, plan.preset.body
    metadata = {
        "format_version": data.FORMAT_VERSION,
        "preset": preset.name,
        "description": preset.description,
        "shape": body.shape,
        "half_extents": list(body.half_extents),
        "mass_distribution": {
            "matrix_mass": body.matrix_mass,
            "inclusion_pairs": [dataclasses.asdict(pair) for pair in body.inclusions],
        },
        "inertia_source": preset.inertia_source,
        "inertia": preset.inertia.tolist(),
        "inverse_inertia": np.asarray(preset.inverse_inertia, dtype=np.float64).tolist(),
        "principal_moments": np.linalg.eigvalsh(preset.inertia).tolist(),
        "simulator": request.simulator,
        "integrator": "RK4",
        "substeps": request.substeps,
        "dt": request.dt,
        "num_frames": request.num_frames,
        "num_trajectories": request.num_trajectories,
        "angular_momentum_norm": request.angular_momentum_norm,
        "seed": request.seed,
        "initial_conditions": "R0 uniform on SO(3), Pi0 uniform on S2 times angular_momentum_norm; "
        "trajectory i seeded by numpy.random.SeedSequence(seed).spawn(N)[i]",
        "image_size": request.image_size,
        "renderer": plan.renderer_info,
        "camera": camera_metadata(body),
        "face_colours": {face: list(rgb) for face, rgb in scene.FACE_COLOURS.items()},
        "conventions": {
            "rotations": "R_t maps body to world coordinates; columns are the body axes in the world frame",
            "angular_momentum": "Pi_t in the body frame; Omega = J^-1 Pi; R_{t+1} ~ R_t exp(dt hat(Omega_t))",
            "images": "images[n, t] shows rotations[n, t]; row 0 is the top of the image",
        },
        "invariant_drift": drift,
    }
    if preset.name == custom_body.PRESET_NAME:
        # The fields as given (masses per unit matrix mass); mass_distribution has them scaled.
        metadata["custom_body"] = custom_body.parse_body(request.body).as_dict()
    return metadata


def _write_dataset(plan: GenerationPlan, directory: Path, show_progress: bool) -> None:
    request = plan.request
    started = time.perf_counter()
    q0, pi0 = simulate.initial_conditions(request.seed, request.num_trajectories, request.angular_momentum_norm)
    trajectories = plan.simulator.simulate(
        q0, pi0, dt=request.dt, num_frames=request.num_frames, substeps=request.substeps
    )
    np.save(directory / data.ROTATIONS_FILE, trajectories.rotations)
    np.save(directory / data.ANGULAR_MOMENTUM_FILE, trajectories.angular_momentum)
    size = request.image_size
    shape = (request.num_trajectories, request.num_frames, size, size, 3)
    images = np.lib.format.open_memmap(directory / data.IMAGES_FILE, mode="w+", dtype=np.uint8, shape=shape)
    total_frames = request.num_trajectories * request.num_frames
    with tqdm.tqdm(total=total_frames, unit="frame", desc=f"render {request.preset}", disable=not show_progress) as bar:
        if plan.num_workers == 1:
            _render_in_process(plan, trajectories.rotations, images, bar)
        else:
            images.flush()
            render.render_in_workers(
                plan.scene_xml,
                request.image_size,
                rotations_path=directory / data.ROTATIONS_FILE,
                images_path=directory / data.IMAGES_FILE,
                num_workers=plan.num_workers,
                on_frames=bar.update,
            )
    images.flush()
    del images
    metadata = dataset_metadata(plan, simulate.invariant_drift(trajectories, np.asarray(plan.preset.inverse_inertia)))
    metadata["provenance"] = {
        "command": request.command,
        "num_workers": plan.num_workers,
        "created_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "wall_seconds": round(time.perf_counter() - started, 3),
    }
    (directory / data.METADATA_FILE).write_text(json.dumps(metadata, indent=2) + "\n")


def _pid_is_running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, someone else's
        return True
    return True


def _scratch_name(out_dir: Path, kind: str, pid: int) -> str:
    # Hidden sibling directories: .NAME.partial-HOST-PID (being written), .NAME.replaced-HOST-PID.
    return f".{out_dir.name}.{kind}-{socket.gethostname()}-{pid}"


def remove_stale_scratch(out_dir: Path, *, notify=print) -> list[Path]:
    """Removes the hidden partial (and replaced) directories of dead generators of ``out_dir``.

    Only directories named for ``out_dir`` by this module, on this host, whose PID is not
    running are removed; a live generator's, another host's and anything else are left.

    Args:
      out_dir: the dataset directory about to be written.
      notify: receives one line for each directory removed.

    Returns:
      The directories removed.
    """
    removed = []
    if not out_dir.parent.is_dir():
        return removed
    for kind in ("partial", "replaced"):
        prefix = _scratch_name(out_dir, kind, 0)[: -len("0")]
        for path in out_dir.parent.glob(f"{glob.escape(prefix)}*"):
            pid_text = path.name[len(prefix) :]
            if not pid_text.isdigit() or not path.is_dir() or _pid_is_running(int(pid_text)):
                continue
            size = sum(entry.stat().st_size for entry in path.rglob("*") if entry.is_file())
            shutil.rmtree(path, ignore_errors=True)
            notify(
                f"removed {path} ({size / 1e6:.1f} MB), left by a generator of {out_dir.name} (PID {pid_text}) "
                "that is no longer running"
            )
            removed.append(path)
    return removed


def write_planned_dataset(plan: GenerationPlan, *, show_progress: bool = True, notify=print) -> Path:
    """Simulates, renders and atomically writes the dataset of a validated plan.

    The stale hidden directories of earlier, killed generators of the same ``out_dir``
    are removed first (`remove_stale_scratch`).

    Args:
      plan: from `plan_generation`.
      show_progress: draw a progress bar on stderr.
      notify: receives the lines about stale directories removed.

    Returns:
      The dataset directory, complete.

    Raises:
      RuntimeError: a render worker failed; no partial dataset is left behind.
    """
    out_dir = plan.request.out_dir
    remove_stale_scratch(out_dir, notify=notify)
    partial = out_dir.parent / _scratch_name(out_dir, "partial", os.getpid())
    replaced = out_dir.parent / _scratch_name(out_dir, "replaced", os.getpid())
    partial.mkdir()
    try:
        _write_dataset(plan, partial, show_progress)
        if (out_dir / data.METADATA_FILE).exists():  # validated: overwrite was asked for
            out_dir.rename(replaced)
        partial.rename(out_dir)  # POSIX rename also replaces an empty directory
    finally:
        shutil.rmtree(partial, ignore_errors=True)
        shutil.rmtree(replaced, ignore_errors=True)
    return out_dir


def generate_dataset(request: GenerationRequest, *, show_progress: bool = True) -> Path:
    """Validates a request, then writes its dataset: `plan_generation` + `write_planned_dataset`.

    Args:
      request: the request.
      show_progress: draw a progress bar on stderr.

    Returns:
      The dataset directory, complete.

    Raises:
      ValueError: bad input, before any work starts (see `plan_generation`).
      RuntimeError: rendering does not work, or a render worker failed.
    """
    return write_planned_dataset(plan_generation(request), show_progress=show_progress)


def _define_flags() -> dict:
    # Defined only when this module is the program, so that importing it (as
    # experiments/ does, next to its own --config) defines no flags.
    return {
        "config": config_flags.DEFINE_config_file(
            "config", "datagen/configs/default.py", "Dataset config.", lock_config=True
        ),
        "out_dir": flags.DEFINE_string("out_dir", None, "Directory to create for the dataset."),
        "overwrite": flags.DEFINE_bool("overwrite", False, "Replace out_dir if it already holds a dataset."),
    }


def main(argv: list[str], command_flags: dict) -> None:
    """Entry point: flags -> `GenerationRequest` -> `generate_dataset`.

    Args:
      argv: unused positional arguments (absl).
      command_flags: the flag holders from `_define_flags`.
    """
    del argv
    if command_flags["out_dir"].value is None:
        raise app.UsageError("--out_dir is required")
    command = shlex.join(["python", "-m", "datagen.generate", *sys.argv[1:]])
    request = request_from_config(
        command_flags["config"].value,
        out_dir=command_flags["out_dir"].value,
        overwrite=command_flags["overwrite"].value,
        command=command,
    )
    size = request.image_size
    unfit = {kind: networks.image_size_problem(size, kind) for kind in networks.DECODER_KINDS} if _is_int(size) else {}
    if any(unfit.values()):
        fits = [kind for kind, problem in unfit.items() if problem is None]
        print(
            f"note: only the {' and '.join(fits)} decoder(s) train on {size}x{size} frames "
            f"(config.model.decoder_kind): {'; '.join(problem for problem in unfit.values() if problem)}"
        )
    try:
        out_dir = generate_dataset(request)
    except command_line.USER_ERRORS as error:  # bad input, a full disk: the message is the whole story
        command_line.exit_with(error)
    print(f"wrote {out_dir} ({request.num_trajectories} x {request.num_frames} frames)")


if __name__ == "__main__":
    _COMMAND_FLAGS = _define_flags()
    app.run(lambda argv: main(argv, _COMMAND_FLAGS), flags_parser=command_line.parse_flags)
