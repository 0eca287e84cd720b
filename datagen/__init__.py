"""datagen: simulate and render the four rigid-body datasets of the paper, or a custom body, on MuJoCo.

Entry points::

    python -m datagen.generate --config=datagen/configs/uniform_cube.py --out_dir=DIR
    python -m datagen.generate --config=datagen/configs/default.py --config.preset=custom \
        --config.body.half_extents=0.6,0.4,0.2 --config.body.inclusions='0.3,0.2,0.1,2.0,0.1' --out_dir=DIR
    python -m datagen.benchmark

Modules:
  scene      bodies (shape, face colours, mass distribution), presets, and their MJCF
  custom_body  the "custom" preset: a box and inclusion pairs from config.body, checked
  render     headless mujoco.Renderer frames of stored orientations
  simulate   initial-condition samplers, the MuJoCo and Lie-Poisson simulators
  generate   the command line: config -> validated request -> dataset directory
  benchmark  simulated and rendered frames per second, measured separately

The headless OpenGL backend is chosen here, before anything imports ``mujoco``:
MuJoCo reads ``MUJOCO_GL`` once, when it is first imported, and Mesa reads
``LP_NUM_THREADS`` when it makes its first context. Values already in the environment
win, so ``MUJOCO_GL=osmesa python -m datagen.generate ...`` still works.
"""

import ctypes.util
import os
from collections.abc import Callable


def default_gl_backend(find_library: Callable[[str], str | None] = ctypes.util.find_library) -> str:
    """The ``MUJOCO_GL`` value to use when the user has not set one.

    EGL works on Mesa's software rasteriser (llvmpipe) with no display, and on a GPU
    driver when there is one; OSMesa is the fallback when no EGL library is installed.

    Args:
      find_library: how to look a shared library up (injectable for tests).

    Returns:
      ``"egl"`` or ``"osmesa"``.
    """
    return "egl" if find_library("EGL") else "osmesa"


def configure_headless_gl() -> None:
    """Sets ``MUJOCO_GL`` and ``LP_NUM_THREADS`` defaults in ``os.environ``.

    ``LP_NUM_THREADS=0`` makes llvmpipe rasterise on the calling thread: for 28x28
    frames its worker threads cost more in hand-offs than they save (measured ~5x faster
    single-threaded on 2 cores, BUILD_NOTES.md), and datagen already runs one process a core.
    It only affects Mesa's software rasteriser.
    """
    os.environ.setdefault("MUJOCO_GL", default_gl_backend())
    os.environ.setdefault("LP_NUM_THREADS", "0")


configure_headless_gl()
