"""Metrics of a run: ``metrics.jsonl`` (one JSON object a log step) and TensorBoard events.

Each line of ``WORKDIR/metrics.jsonl`` is ``{"step": int, "split": "train"|"val", ...}``
with plain floats (and lists for tensors such as the learned ``J^-1``), flushed as it is
written, so a killed run keeps every line it logged. A resumed run appends.
"""

import json
import pathlib
from collections.abc import Mapping

import numpy as np
from tensorboardX import SummaryWriter


def _plain(value):
    array = np.asarray(value)
    return array.item() if array.ndim == 0 else array.tolist()


class MetricsLog:
    """Appends metrics to ``metrics.jsonl`` and TensorBoard event files in a workdir.

    Args:
      workdir: the run directory.
      enabled: False on every process but the first of a multi-host run.
    """

    def __init__(self, workdir: str | pathlib.Path, enabled: bool = True):
        self.enabled = enabled
        if not enabled:
            return
        workdir = pathlib.Path(workdir)
        workdir.mkdir(parents=True, exist_ok=True)
        self._jsonl = open(workdir / "metrics.jsonl", "a", encoding="utf-8")  # noqa: SIM115 - closed in close()
        self._tensorboard = SummaryWriter(str(workdir / "tensorboard"))

    def write(self, step: int, split: str, metrics: Mapping[str, object]) -> None:
        """Logs one step's metrics; non-scalar values go to the JSON file only.

        Args:
          step: the step the metrics describe.
          split: ``"train"`` or ``"val"`` (the TensorBoard tag prefix).
          metrics: name -> scalar or array.
        """
        if not self.enabled:
            return
        record = {"step": int(step), "split": split, **{name: _plain(value) for name, value in metrics.items()}}
        self._jsonl.write(json.dumps(record) + "\n")
        self._jsonl.flush()
        for name, value in record.items():
            if name not in ("step", "split") and isinstance(value, float | int):
                self._tensorboard.add_scalar(f"{split}/{name}", value, step)
        self._tensorboard.flush()

    def close(self) -> None:
        """Flushes and closes both files."""
        if self.enabled:
            self._jsonl.close()
            self._tensorboard.close()


def read_metrics(path: str | pathlib.Path) -> list[dict]:
    """Reads every record of a ``metrics.jsonl`` file."""
    with open(path, encoding="utf-8") as stream:
        return [json.loads(line) for line in stream if line.strip()]
