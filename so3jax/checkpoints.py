"""Orbax checkpoints of a run: the last few, and the best by validation loss.

``WORKDIR/checkpoints/latest/<step>`` keeps the newest ``keep`` states, from which a run
resumes; ``WORKDIR/checkpoints/best/<step>`` keeps the one state with the lowest
validation total. Orbax writes each step to a temporary directory and renames it when
complete, so an interrupted save never looks like a checkpoint.
"""

import pathlib
from typing import Any

import jax
import orbax.checkpoint as ocp


class RunCheckpoints:
    """The latest-and-best checkpoint pair of one workdir.

    Args:
      workdir: the run's directory.
      keep: how many of the latest checkpoints to keep.
    """

    def __init__(self, workdir: str | pathlib.Path, keep: int = 3):
        root = pathlib.Path(workdir).absolute() / "checkpoints"
        self.latest = ocp.CheckpointManager(
            root / "latest", options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True)
        )
        self.best = ocp.CheckpointManager(
            root / "best",
            options=ocp.CheckpointManagerOptions(
                max_to_keep=1, best_fn=lambda metrics: metrics["val_total"], best_mode="min", create=True
            ),
        )

    def latest_step(self) -> int | None:
        """Step of the newest complete checkpoint, or None."""
        return self.latest.latest_step()

    def save(self, step: int, state: Any, *, val_total: float | None = None) -> None:
        """Saves ``state`` as the latest, and as the best when ``val_total`` beats it.

        Args:
          step: the step number (``state.step``).
          state: the train state pytree.
          val_total: validation total loss at this step, if measured.
        """
        self.latest.save(step, args=ocp.args.StandardSave(state), force=True)
        if val_total is not None:
            self.best.save(step, args=ocp.args.StandardSave(state), metrics={"val_total": float(val_total)}, force=True)

    def restore(self, target: Any, step: int | None = None, *, best: bool = False) -> Any:
        """Restores a state shaped (and sharded) like ``target``.

        Args:
          target: a state with the right structure, shapes, dtypes and shardings.
          step: which step; the newest (or the best) when None.
          best: restore from the best-by-validation manager instead.

        Returns:
          The restored state.
        """
        manager = self.best if best else self.latest
        if step is None:
            step = manager.best_step() if best else manager.latest_step()
        if step is None:
            raise FileNotFoundError(f"no {'best' if best else 'latest'} checkpoint in {manager.directory}")
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, target)
        return manager.restore(step, args=ocp.args.StandardRestore(abstract))

    def close(self) -> None:
        """Waits for pending asynchronous saves and releases the managers."""
        self.latest.wait_until_finished()
        self.best.wait_until_finished()
        self.latest.close()
        self.best.close()
