"""Headless frames of a body at stored orientations, with ``mujoco.Renderer``.

Orientation is set directly: ``qpos`` gets the quaternion of the stored ``R`` (body to
world) and ``mj_forward`` recomputes the geoms, the camera and the light (with
``mj_kinematics`` alone the camera and light are stale and frames come out black), so
frame t shows exactly the stored ``R_t``. The body's position stays at the origin.

The OpenGL backend is the one `datagen` chose on import (``MUJOCO_GL``, EGL by default,
OSMesa as fallback); the same code uses a GPU's EGL driver when there is one.
Renderers hold an OpenGL context: use `FrameRenderer` as a context manager, or call
``close``.
"""

import contextlib
import multiprocessing
import os
import queue
import sys
import traceback
from collections.abc import Callable

import mujoco
import numpy as np

# Below this a box's faces are a handful of pixels and orientations stop being visible.
MIN_IMAGE_SIZE = 16
MAX_IMAGE_SIZE = 1024


class FrameRenderer:
    """Renders RGB frames of one scene; one instance a process (it owns a GL context).

    Args:
      scene_xml: MJCF from `datagen.scene.scene_xml`, with a free joint and a camera
        named ``"camera"``.
      image_size: frames are ``image_size x image_size``.

    Raises:
      RuntimeError: no OpenGL context could be made; the message says how to choose a
        backend.
    """

    def __init__(self, scene_xml: str, image_size: int):
        self.scene_xml = scene_xml
        self.model = mujoco.MjModel.from_xml_string(scene_xml)
        self.data = mujoco.MjData(self.model)
        self.image_size = int(image_size)
        self._quaternion = np.zeros(4)
        try:
            self._renderer = mujoco.Renderer(self.model, height=self.image_size, width=self.image_size)
        except Exception as error:
            backend = os.environ.get("MUJOCO_GL", "<unset>")
            raise RuntimeError(
                f"cannot make an OpenGL context with MUJOCO_GL={backend}: {error}. Headless rendering needs "
                "Mesa's EGL (libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1) or MUJOCO_GL=osmesa with libosmesa6; "
                "MUJOCO_GL must be set before mujoco is first imported (importing datagen first does it)"
            ) from error

    def __enter__(self) -> "FrameRenderer":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def close(self) -> None:
        """Releases the OpenGL context; the renderer cannot render afterwards."""
        self._renderer.close()

    def render(self, rotation: np.ndarray, *, out: np.ndarray | None = None) -> np.ndarray:
        """One frame of the body at orientation ``rotation``.

        Args:
          rotation: ``(3, 3)`` body-to-world rotation matrix.
          out: optional C-contiguous ``(H, W, 3)`` uint8 array to render into (e.g. a
            slice of a memory-mapped dataset).

        Returns:
          ``(H, W, 3)`` uint8 RGB frame, row 0 at the top of the image.
        """
        matrix = np.ascontiguousarray(rotation, dtype=np.float64).reshape(9)
        mujoco.mju_mat2Quat(self._quaternion, matrix)
        self.data.qpos[:3] = 0.0
        self.data.qpos[3:7] = self._quaternion
        mujoco.mj_forward(self.model, self.data)
        self._renderer.update_scene(self.data, camera="camera")
        return self._renderer.render(out=out)

    def render_many(self, rotations: np.ndarray, *, out: np.ndarray | None = None) -> np.ndarray:
        """Frames for a stack of orientations.

        Args:
          rotations: ``(..., 3, 3)`` body-to-world rotations.
          out: optional ``(..., H, W, 3)`` uint8 array to fill.

        Returns:
          ``(..., H, W, 3)`` uint8 frames.
        """
        rotations = np.asarray(rotations)
        if out is None:
            out = np.empty((*rotations.shape[:-2], self.image_size, self.image_size, 3), dtype=np.uint8)
        flat_rotations = rotations.reshape(-1, 3, 3)
        flat_out = out.reshape(-1, self.image_size, self.image_size, 3)
        for index, rotation in enumerate(flat_rotations):
            self.render(rotation, out=flat_out[index])
        return out


def renderer_metadata(renderer: FrameRenderer) -> dict:
    """What rendered a dataset (the pixels depend on it), as a JSON-ready dict.

    Args:
      renderer: a live renderer; its GL context is queried for the driver strings.

    Returns:
      Backend, OpenGL vendor/renderer strings where readable, multisampling, MuJoCo version.
    """
    info = {
        "name": "mujoco.Renderer",
        "mujoco_version": mujoco.__version__,
        "mujoco_gl": os.environ.get("MUJOCO_GL", ""),
        "lp_num_threads": os.environ.get("LP_NUM_THREADS", ""),
        "multisamples": int(renderer.model.vis.quality.offsamples),
    }
    try:
        from OpenGL import GL  # PyOpenGL ships with mujoco; only used for these strings

        info["gl_vendor"] = GL.glGetString(GL.GL_VENDOR).decode()
        info["gl_renderer"] = GL.glGetString(GL.GL_RENDERER).decode()
    except Exception:  # noqa: BLE001 - the strings are informative, never required
        info["gl_renderer"] = "unknown"
    return info


def render_worker(
    scene_xml: str,
    image_size: int,
    rotations_path: str,
    images_path: str,
    tasks: "queue.Queue",
    progress: "queue.Queue",
) -> None:
    """A render process: takes ``(start, stop)`` trajectory ranges until it gets ``None``.

    Reads orientations from the memory-mapped ``rotations.npy`` and writes frames into
    the memory-mapped ``images.npy`` in place, so nothing large is pickled. Each frame
    depends only on its stored ``R``, which is what makes the bytes independent of how
    trajectories are spread over workers.

    Args:
      scene_xml: MJCF of the scene.
      image_size: frame size.
      rotations_path: ``(N, T, 3, 3)`` float64 ``.npy`` file.
      images_path: ``(N, T, H, W, 3)`` uint8 ``.npy`` file, already allocated.
      tasks: queue of ``(start, stop)`` or ``None`` to stop.
      progress: gets ``("frames", count)`` after each range, ``("error", text)`` on failure
        and ``("done", None)`` at the end.
    """
    try:
        rotations = np.load(rotations_path, mmap_mode="r")
        images = np.load(images_path, mmap_mode="r+")
        with FrameRenderer(scene_xml, image_size) as renderer:
            while (task := tasks.get()) is not None:
                start, stop = task
                renderer.render_many(rotations[start:stop], out=images[start:stop])
                progress.put(("frames", (stop - start) * rotations.shape[1]))
        images.flush()
        del images
        progress.put(("done", None))
    except BaseException:  # noqa: BLE001 - reported to the parent, which raises
        progress.put(("error", traceback.format_exc()))


def check_scene_renders(scene_xml: str, image_size: int) -> dict:
    """Renders one frame before any work starts, to fail fast on a broken GL set-up.

    Args:
      scene_xml: MJCF of the scene.
      image_size: frame size.

    Returns:
      `renderer_metadata` of the renderer that succeeded.

    Raises:
      RuntimeError: no GL context, or the test frame is blank (all one colour).
    """
    with FrameRenderer(scene_xml, image_size) as renderer:
        frame = renderer.render(np.eye(3))
        if np.all(frame == frame[0, 0]):
            raise RuntimeError(f"the test frame rendered blank with MUJOCO_GL={os.environ.get('MUJOCO_GL')}")
        return renderer_metadata(renderer)


def resolve_num_workers(num_workers: int, num_trajectories: int) -> int:
    """Worker processes to use: ``num_workers``, or one a CPU core for 0; at most one a trajectory.

    Args:
      num_workers: the config's value (0 means one a CPU core).
      num_trajectories: trajectories to render.

    Returns:
      A worker count >= 1.
    """
    return max(1, min(num_workers or os.cpu_count() or 1, num_trajectories))


def trajectory_ranges(num_trajectories: int, num_workers: int) -> list[tuple[int, int]]:
    """Contiguous ``(start, stop)`` trajectory ranges to hand out to workers.

    Args:
      num_trajectories: trajectories to cover.
      num_workers: workers that will share the ranges.

    Returns:
      Ranges covering ``0 .. num_trajectories - 1`` once, in order.
    """
    # Several ranges a worker so the progress bar moves and the load stays balanced.
    chunk = max(1, min(16, num_trajectories // (4 * num_workers)))
    return [(start, min(start + chunk, num_trajectories)) for start in range(0, num_trajectories, chunk)]


@contextlib.contextmanager
def _main_module_hidden_from_children():
    # Spawn and forkserver children re-import the parent's __main__ (datagen.generate,
    # hence JAX: ~2 s a worker) unless it has neither __spec__ nor __file__; render workers
    # need only datagen.render. Hidden only while the workers start.
    main = sys.modules["__main__"]
    saved = {key: main.__dict__.pop(key) for key in ("__spec__", "__file__") if key in main.__dict__}
    main.__spec__ = None
    try:
        yield
    finally:
        del main.__spec__
        main.__dict__.update(saved)


def render_in_workers(
    scene_xml: str,
    image_size: int,
    *,
    rotations_path: str | os.PathLike,
    images_path: str | os.PathLike,
    num_workers: int,
    on_frames: Callable[[int], object] = lambda count: None,
) -> None:
    """Renders a ``rotations.npy`` into an allocated ``images.npy`` with worker processes.

    Args:
      scene_xml: MJCF of the scene.
      image_size: frame size.
      rotations_path: ``(N, T, 3, 3)`` float64 ``.npy``.
      images_path: ``(N, T, H, W, 3)`` uint8 ``.npy``, already allocated.
      num_workers: render processes to start.
      on_frames: called with the number of frames each time a range is done.

    Raises:
      RuntimeError: a worker failed or died; all workers are stopped first.
    """
    # forkserver preloading only datagen.render: workers start from a fresh interpreter,
    # not a fork of this JAX-threaded process (unsafe), and without JAX.
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(["datagen.render"])
    num_trajectories = np.load(rotations_path, mmap_mode="r").shape[0]
    tasks, progress = context.Queue(), context.Queue()
    for task in trajectory_ranges(num_trajectories, num_workers):
        tasks.put(task)
    for _ in range(num_workers):
        tasks.put(None)
    arguments = (scene_xml, image_size, str(rotations_path), str(images_path), tasks, progress)
    workers = [context.Process(target=render_worker, args=arguments, daemon=True) for _ in range(num_workers)]
    with _main_module_hidden_from_children():
        for worker in workers:
            worker.start()
    try:
        finished = 0
        while finished < len(workers):
            try:
                kind, value = progress.get(timeout=1.0)
            except queue.Empty:
                crashed = [worker.exitcode for worker in workers if worker.exitcode not in (None, 0)]
                if crashed:
                    raise RuntimeError(f"a render worker died with exit code {crashed[0]}") from None
                continue
            if kind == "frames":
                on_frames(value)
            elif kind == "error":
                raise RuntimeError(f"a render worker failed:\n{value}")
            else:
                finished += 1
    finally:
        for worker in workers:
            if worker.is_alive():
                worker.terminate()
            worker.join()
