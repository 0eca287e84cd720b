"""so3jax.workdir_lock against real processes: a held workdir is refused, a dead holder's lock taken over."""

import json
import os
import signal
import socket
import subprocess
import sys

import pytest

from so3jax import workdir_lock

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
HOLDER = (
    "import sys, time\n"
    "from so3jax.workdir_lock import hold_workdir\n"
    "with hold_workdir(sys.argv[1]):\n"
    "    print('held', flush=True)\n"
    "    time.sleep(120)\n"
)


def _start_holder(workdir):
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(workdir)], cwd=REPO, stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    return holder


def test_a_held_workdir_names_its_holder_and_a_dead_holder_is_taken_over(tmp_path):
    holder = _start_holder(tmp_path)
    try:
        with pytest.raises(workdir_lock.WorkdirLockError, match=f"in use by another run: PID {holder.pid} on host "):
            with workdir_lock.hold_workdir(tmp_path):
                pass
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    heard = []
    with workdir_lock.hold_workdir(tmp_path, notify=heard.append):
        assert json.loads((tmp_path / workdir_lock.LOCK_FILE).read_text())["pid"] == os.getpid()
        with workdir_lock.hold_workdir(tmp_path, notify=heard.append):  # re-entrant in one process
            pass
    assert len(heard) == 1 and f"from PID {holder.pid} on host {socket.gethostname()}" in heard[0]
    assert "no longer running" in heard[0]
    # A clean release leaves an empty file: the next run takes it over silently.
    assert (tmp_path / workdir_lock.LOCK_FILE).read_text() == ""
    with workdir_lock.hold_workdir(tmp_path, notify=heard.append):
        pass
    assert len(heard) == 1


def test_a_read_only_workdir_is_one_message(tmp_path):
    mount_point = tmp_path / "ro"
    mount_point.mkdir()
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=1m,ro", "tmpfs", str(mount_point)], capture_output=True
    )
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.decode().strip()}")
    try:
        with pytest.raises(
            workdir_lock.WorkdirLockError, match="cannot lock .*: Read-only file system .*must be a writable"
        ):
            with workdir_lock.hold_workdir(mount_point / "run"):
                pass
    finally:
        subprocess.run(["umount", "-l", str(mount_point)], check=False)
