"""Metrics of a run: ``metrics.jsonl`` (one JSON object a log step) and TensorBoard events.

Each line of ``WORKDIR/metrics.jsonl`` is ``{"step": int, "split": "train"|"val", ...}``
with plain floats (and lists for tensors such as the learned ``J^-1``). A line is
appended with one ``write`` to an ``O_APPEND`` descriptor; a write that fails part-way
(a full disk) is cut off again, so the file holds whole lines only. A file torn anyway (a
machine that lost power mid-write) is repaired when a run resumes: the torn last line is
reported and dropped, and so are the lines logged after the checkpoint the run resumes
from (the steps it is about to redo). Readers name the file and line of a bad record.
"""

import errno
import json
import logging
import os
import pathlib
from collections.abc import Callable, Mapping

import numpy as np
from tensorboardX import SummaryWriter

from so3jax import atomic

METRICS_FILE = "metrics.jsonl"


class MetricsFileError(ValueError):
    """A metrics.jsonl line that is not a JSON record; names the file and line."""


def _plain(value):
    array = np.asarray(value)
    return array.item() if array.ndim == 0 else array.tolist()


def _parse(path: pathlib.Path, text: str, notify: Callable[[str], None]) -> list[tuple[str, dict]]:
    # (line text, record) of every good line; a bad last line without its newline is torn.
    lines = text.split("\n")
    complete = text.endswith("\n") or not text
    parsed = []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
            if not isinstance(record, dict) or "step" not in record:
                raise ValueError("not a record with a step")
        except ValueError as error:
            if number == len(lines) and not complete:
                notify(f"{path}:{number}: torn last line (an interrupted write), dropped: {line[:80]!r}")
                continue
            raise MetricsFileError(
                f"{path}:{number}: not a JSON metrics record ({error}); remove or repair that line"
            ) from None
        parsed.append((line, record))
    return parsed


def read_metrics(path: str | pathlib.Path, *, notify: Callable[[str], None] = logging.warning) -> list[dict]:
    """Reads every record of a ``metrics.jsonl`` file.

    Args:
      path: the file.
      notify: receives the line about a torn last line, which is dropped.

    Returns:
      The records in file order.

    Raises:
      MetricsFileError: a line other than a torn last one is not a record (file and line named).
    """
    path = pathlib.Path(path)
    return [record for _, record in _parse(path, path.read_text(encoding="utf-8"), notify)]


def repair_metrics(path: pathlib.Path, keep_through_step: int, *, notify: Callable[[str], None]) -> None:
    """Drops a torn last line and every record after ``keep_through_step``, rewriting atomically.

    Args:
      path: the ``metrics.jsonl`` of a run about to resume.
      keep_through_step: the step the run resumes from (0 for a fresh start).
      notify: receives one line for each kind of line dropped.

    Raises:
      MetricsFileError: a line in the middle of the file is not a record.
    """
    if not path.exists():
        return
    text = path.read_text(encoding="utf-8")
    parsed = _parse(path, text, notify)
    kept = [line for line, record in parsed if record["step"] <= keep_through_step]
    if len(kept) < len(parsed):
        notify(
            f"{path}: dropped {len(parsed) - len(kept)} records logged after step {keep_through_step}, "
            "the step this run starts from (they are logged again as the steps are redone)"
        )
    new_text = "".join(line + "\n" for line in kept)
    if new_text == text:
        return
    atomic.write_text(path, new_text)


class MetricsLog:
    """Appends metrics to ``metrics.jsonl`` and TensorBoard event files in a workdir.

    Args:
      workdir: the run directory.
      enabled: False on every process but the first of a multi-host run.
      start_step: the step the run starts from; the file is repaired up to it first
        (`repair_metrics`).
      notify: receives the repair's lines.
    """

    def __init__(
        self,
        workdir: str | pathlib.Path,
        enabled: bool = True,
        *,
        start_step: int | None = None,
        notify: Callable[[str], None] = logging.warning,
    ):
        self.enabled = enabled
        if not enabled:
            return
        workdir = pathlib.Path(workdir)
        workdir.mkdir(parents=True, exist_ok=True)
        self.path = workdir / METRICS_FILE
        if start_step is not None:
            repair_metrics(self.path, start_step, notify=notify)
        self._descriptor = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        self._tensorboard = SummaryWriter(str(workdir / "tensorboard"))

    def write(self, step: int, split: str, metrics: Mapping[str, object]) -> None:
        """Logs one step's metrics; non-scalar values go to the JSON file only.

        Args:
          step: the step the metrics describe.
          split: ``"train"`` or ``"val"`` (the TensorBoard tag prefix).
          metrics: name -> scalar or array.

        Raises:
          OSError: the line could not be appended whole (a full disk, say); the file is
            cut back to its previous length and the message names it.
        """
        if not self.enabled:
            return
        record = {"step": int(step), "split": split, **{name: _plain(value) for name, value in metrics.items()}}
        line = (json.dumps(record) + "\n").encode("utf-8")
        size = os.fstat(self._descriptor).st_size
        try:
            written = os.write(self._descriptor, line)
            if written != len(line):
                # A regular file writes short only when the disk is full.
                raise OSError(errno.ENOSPC, f"{os.strerror(errno.ENOSPC)} ({written} of {len(line)} bytes written)")
        except OSError as error:
            try:
                os.ftruncate(self._descriptor, size)
            except OSError:
                pass
            raise OSError(
                error.errno, f"cannot append the step {step} record to {self.path}: {error.strerror or error}"
            ) from None
        for name, value in record.items():
            if name not in ("step", "split") and isinstance(value, float | int):
                self._tensorboard.add_scalar(f"{split}/{name}", value, step)
        self._tensorboard.flush()

    def close(self) -> None:
        """Flushes and closes both files."""
        if self.enabled:
            os.close(self._descriptor)
            self._tensorboard.close()
