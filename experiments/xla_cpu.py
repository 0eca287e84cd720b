"""The XLA CPU flags every training process starts with; import and call before jax.

XLA reads ``XLA_FLAGS`` once, when the backend starts, so the entry points
(`experiments.run`, `experiments.evaluate`, the train-step benchmarks) call
`add_training_flags` before their first ``import jax``. YNN fusion of dots made the CPU
train step 1.22-1.25x faster (BUILD_NOTES.md, "Model and training: speed"); it is a
CPU-backend flag and an experimental one, so ``SO3JAX_NO_YNN=1`` leaves it out.
"""

import os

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
