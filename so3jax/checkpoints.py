"""Orbax checkpoints of a run: the last few, and the best by validation loss.

``WORKDIR/checkpoints/latest/<step>`` keeps the newest ``keep`` states, from which a run
resumes; ``WORKDIR/checkpoints/best/<step>`` keeps the one state with the lowest
validation total. Orbax writes each step to a temporary directory and renames it when
complete, so an interrupted save never looks like a checkpoint.

A checkpoint that is complete but damaged (a file truncated or overwritten) is skipped:
`RunCheckpoints.restore` falls back to the newest one that restores, and says which it
skipped and why. Before each save the free space of the workdir's file system is
checked, so a full disk stops a run with one line instead of orbax's tracebacks.
"""

import logging
import pathlib
import shutil
from collections.abc import Callable
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

DAMAGED_DIR = "damaged"
# Headroom over the raw bytes of a state: orbax's metadata files and file-system blocks.
_SPACE_FACTOR, _SPACE_MARGIN = 1.1, 1 << 20


class CheckpointError(OSError):
    """No checkpoint restores, or there is no room to write one (an OSError: files that cannot be read or written)."""


def short_reason(error: BaseException, limit: int = 240) -> str:
    """The first line of the innermost cause of an error (TensorStore's status, not its spec dump).

    Args:
      error: the exception raised by orbax.
      limit: the most characters kept.

    Returns:
      One line.
    """
    innermost = error
    while innermost.__cause__ is not None or innermost.__context__ is not None:
        innermost = innermost.__cause__ or innermost.__context__
    text = str(innermost).split("See full TensorStore details")[0].strip() or type(innermost).__name__
    line = text.splitlines()[0].strip()
    return line if len(line) <= limit else line[: limit - 3] + "..."


def is_out_of_space(error: BaseException) -> bool:
    """Whether an error, or anything in its chain, is a full disk (ENOSPC).

    Args:
      error: the exception raised while saving.

    Returns:
      True for a full disk.
    """
    seen = error
    while seen is not None:
        if getattr(seen, "errno", None) == 28 or "No space left on device" in str(seen):
            return True
        seen = seen.__cause__ or seen.__context__
    return False


def state_bytes(state: Any) -> int:
    """Raw bytes of the arrays of a state pytree (PRNG keys excluded).

    Args:
      state: a pytree of arrays or of ``jax.ShapeDtypeStruct``.

    Returns:
      The bytes, before orbax's compression.
    """
    total = 0
    for leaf in jax.tree.leaves(state):
        dtype = getattr(leaf, "dtype", None)
        if dtype is not None and not jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
            total += int(np.prod(leaf.shape)) * np.dtype(dtype).itemsize
    return total


class RunCheckpoints:
    """The latest-and-best checkpoint pair of one workdir.

    Args:
      workdir: the run's directory.
      keep: how many of the latest checkpoints to keep.
      notify: receives one line for each damaged checkpoint skipped or set aside.
    """

    def __init__(self, workdir: str | pathlib.Path, keep: int = 3, *, notify: Callable[[str], None] = logging.warning):
        self.root = pathlib.Path(workdir).absolute() / "checkpoints"
        self.notify = notify
        self.latest = ocp.CheckpointManager(
            self.root / "latest", options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True)
        )
        self.best = ocp.CheckpointManager(
            self.root / "best",
            options=ocp.CheckpointManagerOptions(
                max_to_keep=1, best_fn=lambda metrics: metrics["val_total"], best_mode="min", create=True
            ),
        )

    def latest_step(self) -> int | None:
        """Step of the newest complete checkpoint, or None."""
        return self.latest.latest_step()

    def best_step(self) -> int | None:
        """Step of the best-by-validation checkpoint, or None."""
        return self.best.best_step()

    def check_free_space(self, state: Any, *, with_best: bool = True, step: int | None = None) -> None:
        """Refuses, before anything is written, a save the file system has no room for.

        Args:
          state: the state (or its abstract shapes) to be saved.
          with_best: room for the best checkpoint too.
          step: the step about to be saved, for the message.

        Raises:
          CheckpointError: naming the directory, the bytes needed and the bytes free.
        """
        needed = (2 if with_best else 1) * (_SPACE_FACTOR * state_bytes(state) + _SPACE_MARGIN)
        free = shutil.disk_usage(self.root).free
        if needed > free:
            resume = self.latest_step()
            raise CheckpointError(
                f"no space for the checkpoint{f' of step {step}' if step is not None else 's'} in {self.root}: "
                f"about {needed / 1e6:.1f} MB needed, {free / 1e6:.1f} MB free (No space left on device); "
                "free some space and rerun the same command: "
                + (f"it resumes from step {resume}" if resume is not None else "it starts at step 0")
            )

    def save(self, step: int, state: Any, *, val_total: float | None = None) -> None:
        """Saves ``state`` as the latest, and as the best when ``val_total`` beats it.

        Args:
          step: the step number (``state.step``).
          state: the train state pytree.
          val_total: validation total loss at this step, if measured.

        Raises:
          CheckpointError: too little free space (checked first), or the disk filled up
            while writing.
        """
        self.check_free_space(state, with_best=val_total is not None, step=step)
        try:
            self.latest.save(step, args=ocp.args.StandardSave(state), force=True)
            if val_total is not None:
                metrics = {"val_total": float(val_total)}
                self.best.save(step, args=ocp.args.StandardSave(state), metrics=metrics, force=True)
        except Exception as error:
            if is_out_of_space(error):
                raise CheckpointError(
                    f"no space left on the device of {self.root} while writing step {step}; free some space and "
                    "rerun the same command: it resumes from the last complete checkpoint"
                ) from None
            raise

    def steps(self, *, best: bool = False) -> list[int]:
        """Steps of the complete checkpoints, newest first."""
        return sorted((self.best if best else self.latest).all_steps(), reverse=True)

    def restore(self, target: Any, step: int | None = None, *, best: bool = False) -> Any:
        """Restores a state shaped (and sharded) like ``target``, skipping damaged checkpoints.

        Args:
          target: a state with the right structure, shapes, dtypes and shardings.
          step: which step; when None, the newest (or the best) that restores, trying
            older ones in turn and notifying each one skipped with its reason.
          best: restore from the best-by-validation manager instead.

        Returns:
          The restored state.

        Raises:
          FileNotFoundError: there is no checkpoint.
          CheckpointError: none of the candidates restores; each is named with its reason.
        """
        manager = self.best if best else self.latest
        candidates = [step] if step is not None else self.steps(best=best)
        if not candidates:
            raise FileNotFoundError(f"no {'best' if best else 'latest'} checkpoint in {manager.directory}")
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, target)
        failures = []
        for candidate in candidates:
            try:
                state = manager.restore(candidate, args=ocp.args.StandardRestore(abstract))
            except Exception as error:  # orbax and TensorStore raise bare Exceptions
                failures.append((candidate, short_reason(error)))
                continue
            for skipped, reason in failures:
                self.notify(f"skipped checkpoint {manager.directory / str(skipped)} ({reason}); using step {candidate}")
            return state
        listed = "; ".join(f"step {skipped}: {reason}" for skipped, reason in failures)
        raise CheckpointError(f"no checkpoint in {manager.directory} restores into this model ({listed})")

    def set_aside_after(self, step: int) -> None:
        """Moves every checkpoint newer than ``step`` to ``checkpoints/damaged/`` (a resume from ``step``).

        Args:
          step: the step the run resumes from; later checkpoints (damaged ones the restore
            skipped, or a best one of the abandoned future) would collide with new saves.
        """
        for name, manager in (("latest", self.latest), ("best", self.best)):
            later = [s for s in manager.all_steps() if s > step]
            for later_step in later:
                destination = self.root / DAMAGED_DIR / f"{name}-{later_step}"
                suffix = 0
                while destination.exists():
                    suffix += 1
                    destination = self.root / DAMAGED_DIR / f"{name}-{later_step}.{suffix}"
                destination.parent.mkdir(parents=True, exist_ok=True)
                (manager.directory / str(later_step)).rename(destination)
                self.notify(f"moved checkpoint {manager.directory / str(later_step)} aside to {destination}")
            if later:
                manager.reload()

    def close(self) -> None:
        """Waits for pending asynchronous saves and releases the managers.

        Raises:
          CheckpointError: the disk filled up while a save was finishing.
        """
        try:
            self.latest.wait_until_finished()
            self.best.wait_until_finished()
        except Exception as error:
            if is_out_of_space(error):
                raise CheckpointError(
                    f"no space left on the device of {self.root} while finishing a checkpoint; free some space and "
                    "rerun the same command: it resumes from the last complete checkpoint"
                ) from None
            raise
        finally:
            self.latest.close()
            self.best.close()
