"""One run per workdir: a lock file that names the run holding it.

``WORKDIR/.lock`` is locked with ``fcntl.flock`` by the run that holds the workdir and
holds ``{"pid", "host", "started_utc"}`` of that run. The kernel releases a flock when its
process dies, however it dies (``kill -9`` included), so a lock file left behind by a dead
run never blocks the next one: the next run takes it over and says whose it was. A second
run on a held workdir stops at once, naming the holder's PID and host.

The lock is re-entrant within a process (`experiments.run` takes it before it writes
``config.json``; `so3jax.train.train_and_evaluate` takes it again around training).
"""

import contextlib
import datetime
import errno
import fcntl
import json
import logging
import os
import pathlib
import socket
from collections.abc import Callable, Iterator

LOCK_FILE = ".lock"

# Locks this process holds: lock path -> [file descriptor, hold count].
_HELD: dict[str, list[int]] = {}


class WorkdirLockError(RuntimeError):
    """The workdir is held by another live run, or cannot be locked at all."""


def _read_holder(descriptor: int) -> dict:
    try:
        text = os.pread(descriptor, 4096, 0).decode("utf-8", errors="replace")
        holder = json.loads(text) if text.strip() else {}
    except (OSError, json.JSONDecodeError):
        return {}
    return holder if isinstance(holder, dict) else {}


def describe_holder(holder: dict) -> str:
    """``PID 123 on host h (started 2026-01-01T00:00:00+00:00)``, or what is known of it.

    Args:
      holder: the JSON content of a lock file.

    Returns:
      A phrase for a message.
    """
    if not holder:
        return "a run that has not yet written its PID"
    return f"PID {holder.get('pid', '?')} on host {holder.get('host', '?')} (started {holder.get('started_utc', '?')})"


@contextlib.contextmanager
def hold_workdir(workdir: str | pathlib.Path, *, notify: Callable[[str], None] = logging.warning) -> Iterator[None]:
    """Holds ``WORKDIR/.lock`` for the duration of the block.

    Args:
      workdir: the run directory (created when missing).
      notify: receives the line saying that a dead run's lock was taken over.

    Yields:
      Nothing; the workdir is this process's until the block ends.

    Raises:
      WorkdirLockError: another live process holds the workdir (its PID and host are
        named), or the workdir cannot be written (a read-only file system, say).
    """
    workdir = pathlib.Path(workdir)
    path = workdir.absolute() / LOCK_FILE
    key = str(path)
    if key in _HELD:
        _HELD[key][1] += 1
        try:
            yield
        finally:
            _HELD[key][1] -= 1
        return
    try:
        workdir.mkdir(parents=True, exist_ok=True)
        descriptor = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as error:
        raise WorkdirLockError(
            f"cannot lock {workdir}: {error.strerror} ({path}); the workdir must be a writable directory"
        ) from None
    try:
        fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as error:
        holder = _read_holder(descriptor)
        os.close(descriptor)
        if error.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
            raise WorkdirLockError(f"cannot lock {path}: {error.strerror}") from None
        raise WorkdirLockError(
            f"{workdir} is in use by another run: {describe_holder(holder)}; wait for it to finish, "
            "stop it, or use another --workdir"
        ) from None
    previous = _read_holder(descriptor)
    if previous:  # a clean exit empties the file: this is the lock of a run that died
        notify(f"took over the lock of {workdir} from {describe_holder(previous)}, which is no longer running")
    holder = {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "started_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }
    try:
        os.ftruncate(descriptor, 0)
        os.pwrite(descriptor, (json.dumps(holder) + "\n").encode(), 0)
    except OSError as error:
        os.close(descriptor)
        raise WorkdirLockError(f"cannot write {path}: {error.strerror}") from None
    _HELD[key] = [descriptor, 1]
    try:
        yield
    finally:
        _HELD[key][1] -= 1
        if _HELD[key][1] == 0:
            del _HELD[key]
            with contextlib.suppress(OSError):
                os.ftruncate(descriptor, 0)  # empty: the next run knows this one ended cleanly
            os.close(descriptor)  # releases the flock
