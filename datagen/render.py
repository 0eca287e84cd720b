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

import os
import queue
import traceback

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


__all__ = ["MAX_IMAGE_SIZE", "MIN_IMAGE_SIZE", "FrameRenderer", "check_scene_renders", "render_worker"]
