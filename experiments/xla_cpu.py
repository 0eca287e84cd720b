"""The XLA CPU flags every training process starts with; import and call before jax.

XLA reads ``XLA_FLAGS`` once, when the backend starts, so the entry points
(`experiments.run`, `experiments.evaluate`, the train-step benchmarks) call
`add_training_flags` before their first ``import jax``. YNN fusion of dots made the CPU
train step 1.22-1.25x faster (BUILD_NOTES.md, "Model and training: speed"); it is a
CPU-backend flag and an experimental one, so ``SO3JAX_NO_YNN=1`` leaves it out.

The same call tells glibc's malloc to keep the memory it frees (`keep_freed_memory`):
XLA:CPU allocates every execution's temporaries with malloc, and glibc serves the large
ones with a fresh ``mmap`` and unmaps them on free, so each step faulted its temporaries
in again page by page, zeroed by the kernel (BUILD_NOTES.md, "Speed").
``SO3JAX_NO_MALLOPT=1`` leaves malloc as it is.
"""

import ctypes
import ctypes.util
import os

YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type=dot"
TRAINING_FLAGS = YNN_FLAG


# mallopt(3) parameters (malloc.h).
_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4


def keep_freed_memory() -> bool:
    """Makes glibc's malloc keep freed memory for reuse instead of handing it back.

    Allocations go to the heap rather than to an ``mmap`` each (``M_MMAP_MAX = 0``) and
    freed memory at the heap's top stays mapped (``M_TRIM_THRESHOLD`` at its largest), so
    the buffers a step frees serve the next step without page faults. The process keeps
    its peak heap resident, which a training process reaches in its first steps anyway.

    Returns:
      Whether malloc was told: False with ``SO3JAX_NO_MALLOPT=1`` or without glibc.
    """
    if os.environ.get("SO3JAX_NO_MALLOPT"):
        return False
    name = ctypes.util.find_library("c")
    try:
        mallopt = ctypes.CDLL(name).mallopt if name else None
    except (OSError, AttributeError):
        mallopt = None
    if mallopt is None:
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    # glibc takes the trim threshold as a size_t through an int argument: -1 is the largest.
    return bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, -1))


def add_training_flags() -> str:
    """Appends the training flags to ``XLA_FLAGS`` unless opted out or already there.

    Also calls `keep_freed_memory` (unless ``SO3JAX_NO_MALLOPT=1``).

    Returns:
      The resulting ``XLA_FLAGS``.
    """
    keep_freed_memory()
    flags = os.environ.get("XLA_FLAGS", "")
    if not os.environ.get("SO3JAX_NO_YNN") and "ynn_fusion_type" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {TRAINING_FLAGS}".strip()
    return os.environ.get("XLA_FLAGS", "")
