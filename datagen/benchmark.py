"""Simulated and rendered frames per second, measured separately, on a dataset config.

    python -m datagen.benchmark                       # the embedded default (uniform cube, 28x28)
    python -m datagen.benchmark --config.image_size=64 --config.num_trajectories=200

Prints one line a measurement: both simulators on all ``N x T`` frames (the
Lie-Poisson figure once with and once without its jit compilation), their invariant
drift and their disagreement, then rendering on one process and on ``num_workers``
processes. ``--config.num_workers=1`` skips the multi-process figure. Nothing is written to disk except a
temporary ``rotations.npy``/``images.npy`` pair for the multi-process figure.
Figures on this project's 2-core machine are in BUILD_NOTES.md, "Datagen".
"""

import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from absl import app
from ml_collections import config_flags

from datagen import custom_body, render, scene, simulate
from so3jax import data, so3

_CONFIG = config_flags.DEFINE_config_file("config", "datagen/configs/default.py", "Dataset config.", lock_config=True)


def _report(what: str, frames: int, seconds: float, cpu_seconds: float | None = None) -> None:
    # Frames per CPU-second is what one process gets from a core of its own; it stays
    # meaningful when other jobs share the machine, wall-clock frames/s does not.
    line = f"{what:<44s} {frames:>9,d} frames {seconds:8.3f} s {frames / seconds:>12,.0f} frames/s"
    if cpu_seconds:
        line += f" ({frames / cpu_seconds:,.0f} a CPU-second)"
    print(line, flush=True)


def benchmark_simulation(
    preset: scene.Preset,
    q0: np.ndarray,
    pi0: np.ndarray,
    *,
    dt: float,
    num_frames: int,
    substeps: int,
    num_threads: int,
) -> dict[str, simulate.Trajectories]:
    """Times both simulators (those that accept the preset) on the same initial conditions.

    Args:
      preset: the dataset preset.
      q0: ``(N, 4)`` initial quaternions.
      pi0: ``(N, 3)`` initial body momenta.
      dt: time between frames.
      num_frames: frames per trajectory.
      substeps: RK4 steps a frame interval.
      num_threads: MuJoCo rollout threads.

    Returns:
      The trajectories of each simulator that ran, by name.
    """
    frames = len(q0) * num_frames
    runs = {}
    for name in simulate.SIMULATORS:
        try:
            simulator = simulate.make_simulator(name, preset, num_threads=num_threads)
        except ValueError as error:
            print(f"simulate {name}: refused ({error})")
            continue
        for label in ("first call, compile included", "second call") if name == "lie_poisson" else ("",):
            started = time.perf_counter()
            runs[name] = simulator.simulate(q0, pi0, dt=dt, num_frames=num_frames, substeps=substeps)
            _report(f"simulate {name} {label}".strip(), frames, time.perf_counter() - started)
    return runs


def report_accuracy(preset: scene.Preset, runs: dict[str, simulate.Trajectories]) -> None:
    """Prints each simulator's invariant drift and, with both, how far apart they end up.

    Args:
      preset: the preset simulated (its ``J^-1`` defines the energy).
      runs: trajectories by simulator name, from the same initial conditions.
    """
    for name, trajectories in runs.items():
        drift = simulate.invariant_drift(trajectories, np.asarray(preset.inverse_inertia))
        print(
            f"drift {name:<12s}"
            + "".join(f"  {key.removeprefix('max_relative_')} {value:.2e}" for key, value in drift.items())
        )
    if len(runs) == 2:
        mujoco_run, lie_poisson_run = runs["mujoco"], runs["lie_poisson"]
        with jax.enable_x64(True):
            relative = jnp.asarray(np.swapaxes(mujoco_run.rotations, -1, -2) @ lie_poisson_run.rotations)
            angle = float(jnp.max(so3.rotation_angle(relative)))
        momentum = np.linalg.norm(mujoco_run.angular_momentum - lie_poisson_run.angular_momentum, axis=-1)
        norm = np.linalg.norm(lie_poisson_run.angular_momentum, axis=-1)
        print(
            f"mujoco vs lie_poisson: max rotation angle {angle:.2e} rad, max |dPi|/|Pi| {np.max(momentum / norm):.2e}"
        )


def benchmark_rendering(scene_xml: str, image_size: int, rotations: np.ndarray, num_workers: int) -> None:
    """Times rendering all frames in this process, then in ``num_workers`` processes.

    Args:
      scene_xml: MJCF of the scene.
      image_size: frame size.
      rotations: ``(N, T, 3, 3)`` orientations to render.
      num_workers: processes for the second figure (skipped below 2).
    """
    frames = rotations.shape[0] * rotations.shape[1]
    with render.FrameRenderer(scene_xml, image_size) as renderer:
        renderer.render(np.eye(3))  # the first frame compiles llvmpipe's shaders
        started, started_cpu = time.perf_counter(), time.process_time()
        renderer.render_many(rotations)
        seconds, cpu_seconds = time.perf_counter() - started, time.process_time() - started_cpu
        _report(f"render {image_size}x{image_size}, 1 process", frames, seconds, cpu_seconds)
    if num_workers < 2:
        return
    with tempfile.TemporaryDirectory() as directory:
        np.save(Path(directory) / data.ROTATIONS_FILE, rotations)
        shape = (*rotations.shape[:2], image_size, image_size, 3)
        np.lib.format.open_memmap(Path(directory) / data.IMAGES_FILE, mode="w+", dtype=np.uint8, shape=shape).flush()
        started = time.perf_counter()
        render.render_in_workers(
            scene_xml,
            image_size,
            rotations_path=Path(directory) / data.ROTATIONS_FILE,
            images_path=Path(directory) / data.IMAGES_FILE,
            num_workers=num_workers,
        )
        _report(
            f"render {image_size}x{image_size}, {num_workers} processes (start-up included)",
            frames,
            time.perf_counter() - started,
        )


def main(argv: list[str]) -> None:
    """Entry point: runs both benchmarks on the config's preset and sizes.

    Args:
      argv: unused positional arguments (absl).
    """
    del argv
    config = _CONFIG.value
    try:
        preset = custom_body.resolve_preset(config.preset, custom_body.BodyFields.from_mapping(config.get("body")))
    except ValueError as error:  # bad input: the message is the whole story
        raise app.UsageError(str(error)) from None
    num_workers = render.resolve_num_workers(config.num_workers, config.num_trajectories)
    q0, pi0 = simulate.initial_conditions(config.seed, config.num_trajectories, config.angular_momentum_norm)
    print(
        f"preset {preset.name}: {config.num_trajectories} trajectories x {config.num_frames} frames, dt={config.dt}, substeps={config.substeps}"
    )
    runs = benchmark_simulation(
        preset, q0, pi0, dt=config.dt, num_frames=config.num_frames, substeps=config.substeps, num_threads=num_workers
    )
    report_accuracy(preset, runs)
    rotations = next(iter(runs.values())).rotations
    scene_xml = scene.scene_xml(preset.body, image_size=config.image_size)
    benchmark_rendering(scene_xml, config.image_size, rotations, num_workers)


if __name__ == "__main__":
    app.run(main)
