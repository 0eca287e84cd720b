"""Atomic file writes: a reader (or a crash) sees the old file or the new one, never a torn one.

Every file a run writes that a later run reads (eval.json, figures, the pose-first stage
caches, a rewritten metrics.jsonl) goes through `write_with`: the content is written to a
temporary file in the same directory and renamed over the target (``os.replace`` is atomic
on POSIX within one file system). A failure while writing removes the temporary file and
leaves the target as it was.
"""

import os
import pathlib
import tempfile
from collections.abc import Callable
from typing import IO


def write_with(path: str | os.PathLike, write: Callable[[IO[bytes]], None]) -> pathlib.Path:
    """Writes ``path`` atomically with ``write(stream)`` on a binary stream.

    The temporary file keeps the target's suffix (matplotlib picks a format from a name),
    and the result is readable by all (``0644``; ``mkstemp`` makes files owner-only).

    Args:
      path: the target; its directory is created if missing.
      write: called once with the open temporary file.

    Returns:
      ``path`` as a `pathlib.Path`.
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    descriptor, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix or ".tmp")
    try:
        with os.fdopen(descriptor, "wb") as stream:
            write(stream)
        os.chmod(temporary, 0o644)
        os.replace(temporary, path)
    except BaseException:
        pathlib.Path(temporary).unlink(missing_ok=True)
        raise
    return path


def write_bytes(path: str | os.PathLike, payload: bytes) -> pathlib.Path:
    """Writes ``payload`` to ``path`` atomically (`write_with`)."""
    return write_with(path, lambda stream: stream.write(payload))


def write_text(path: str | os.PathLike, text: str) -> pathlib.Path:
    """Writes ``text`` as UTF-8 to ``path`` atomically (`write_with`)."""
    return write_bytes(path, text.encode("utf-8"))
