"""The XLA CPU flags every training process starts with; import and call before jax.

XLA reads ``XLA_FLAGS`` once, when the backend starts, so the entry points
(`experiments.run`, `experiments.evaluate`, the train-step benchmarks) call
`add_training_flags` before their first ``import jax``. YNN fusion of dots made the CPU
train step 1.22-1.25x faster (BUILD_NOTES.md, "Model and training: speed"); it is a
CPU-backend flag and an experimental one, so ``SO3JAX_NO_YNN=1`` leaves it out.

`restart_with_huge_pages` is the other process setting: glibc's malloc on transparent
huge pages (``GLIBC_TUNABLES=glibc.malloc.hugetlb=1``). Without it the kernel faults the
memory of the step's buffers in 4 KiB at a time on every step: 32,000 minor faults a step
at batch 32 x 10, 237,000 at 256 x 10 (the pages are new each step because XLA maps each
execution's temporary buffer afresh, 131 MB at 32 x 10, and unmaps it after:
BUILD_NOTES.md, "Speed"). With the tunable, 400 and 800; the paper-architecture step
1.11-1.18x faster, the pose-first amortisation 1.3-1.6x. glibc reads its tunables once, when the
process starts, so the entry points restart themselves with it (``SO3JAX_NO_HUGE_PAGES=1``
leaves the process as it is); the Makefile sets it for everything it runs.
"""

import os
import platform
import sys

YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type=dot"
TRAINING_FLAGS = YNN_FLAG


def add_training_flags() -> str:
    """Appends the training flags to ``XLA_FLAGS`` unless opted out or already there.

    Returns:
      The resulting ``XLA_FLAGS``.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if not os.environ.get("SO3JAX_NO_YNN") and "ynn_fusion_type" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {TRAINING_FLAGS}".strip()
    return os.environ.get("XLA_FLAGS", "")


HUGE_PAGES_TUNABLE = "glibc.malloc.hugetlb=1"


def huge_page_tunables(tunables: str) -> str:
    """``GLIBC_TUNABLES`` ``tunables`` with malloc's huge pages added, unless it sets them already."""
    if "glibc.malloc.hugetlb" in tunables:
        return tunables
    return f"{tunables}:{HUGE_PAGES_TUNABLE}" if tunables else HUGE_PAGES_TUNABLE


def restart_with_huge_pages() -> None:
    """Re-executes this process, the same command line, once, with malloc on huge pages.

    Call it first thing in an entry point's ``__main__`` (nothing is lost: no work has
    started). It returns at once where ``GLIBC_TUNABLES`` already sets the tunable, where
    ``SO3JAX_NO_HUGE_PAGES`` is set, and off Linux's glibc.
    """
    if os.environ.get("SO3JAX_NO_HUGE_PAGES") or not sys.platform.startswith("linux"):
        return
    if platform.libc_ver()[0] != "glibc":
        return
    current = os.environ.get("GLIBC_TUNABLES", "")
    wanted = huge_page_tunables(current)
    if wanted != current:
        os.environ["GLIBC_TUNABLES"] = wanted
        os.execv(sys.executable, [sys.executable, *sys.orig_argv[1:]])


def prepare_process(module_name: str) -> None:
    """An entry point's first call, before its first ``import jax``.

    As ``__main__`` the process restarts once with malloc on huge pages
    (`restart_with_huge_pages`); imported too (by a test or another entry point), the
    training flags are added to ``XLA_FLAGS`` (`add_training_flags`).

    Args:
      module_name: the caller's ``__name__``.
    """
    if module_name == "__main__":
        restart_with_huge_pages()
    add_training_flags()
