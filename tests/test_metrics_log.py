"""so3jax.metrics_log: whole lines on a full disk, a torn last line repaired, bad lines named."""

import json
import os
import subprocess
import uuid

import pytest

from so3jax import metrics_log


def _lines(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_a_torn_last_line_and_the_records_after_the_resume_step_are_dropped(tmp_path):
    path = tmp_path / metrics_log.METRICS_FILE
    records = [{"step": s, "split": "train", "total": float(s)} for s in (2, 4, 6)]
    path.write_text("".join(json.dumps(r) + "\n" for r in records) + '{"step": 8, "split": "tr')
    heard = []
    log = metrics_log.MetricsLog(tmp_path, start_step=4, notify=heard.append)
    log.write(6, "train", {"total": 60.0})
    log.close()
    assert [r["step"] for r in _lines(path)] == [2, 4, 6] and _lines(path)[-1]["total"] == 60.0
    assert heard[0].startswith(f"{path}:4: torn last line") and "dropped 1 records logged after step 4" in heard[1]


def test_readers_name_the_file_and_line_of_a_bad_record(tmp_path):
    path = tmp_path / metrics_log.METRICS_FILE
    path.write_text('{"step": 1, "split": "train"}\nnot json\n{"step": 2, "split": "train"}\n')
    with pytest.raises(metrics_log.MetricsFileError, match=f"^{path}:2: not a JSON metrics record"):
        metrics_log.read_metrics(path)
    path.write_text('{"step": 1, "split": "train"}\n{"step": 2, "spl')
    heard = []
    assert metrics_log.read_metrics(path, notify=heard.append) == [{"step": 1, "split": "train"}]
    assert heard == [f'{path}:2: torn last line (an interrupted write), dropped: \'{{"step": 2, "spl\'']


@pytest.fixture
def small_tmpfs(tmp_path):
    """A 1 MiB tmpfs mounted under tmp_path (root only; skipped where mount is not permitted)."""
    mount_point = tmp_path / f"tmpfs-{uuid.uuid4().hex[:6]}"
    mount_point.mkdir()
    result = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mount_point)], capture_output=True)
    if result.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {result.stderr.decode().strip()}")
    yield mount_point
    subprocess.run(["umount", "-l", str(mount_point)], check=False)


def test_a_full_disk_leaves_whole_lines_and_a_message_naming_the_file(small_tmpfs):
    log = metrics_log.MetricsLog(small_tmpfs / "run", start_step=0)
    log.write(1, "train", {"total": 1.0})
    before = (small_tmpfs / "run" / metrics_log.METRICS_FILE).read_bytes()
    # Fill the file system to within a few KB, then log a record larger than what is left.
    filler = small_tmpfs / "filler"
    descriptor = os.open(filler, os.O_WRONLY | os.O_CREAT)
    try:
        while os.write(descriptor, b"\0" * 4096) == 4096:
            pass
    except OSError:
        pass
    finally:
        os.close(descriptor)
    os.truncate(filler, os.path.getsize(filler) - 8192)
    with pytest.raises(OSError, match=r"cannot append the step 2 record to .*metrics.jsonl: No space left on device"):
        log.write(2, "train", {"big": list(range(20000))})
    log.close()
    assert (small_tmpfs / "run" / metrics_log.METRICS_FILE).read_bytes() == before
