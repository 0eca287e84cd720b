"""so3jax.atomic: the target holds the old content or the new, and nothing is left behind."""

import stat

import pytest

from so3jax import atomic


def test_a_write_replaces_the_file_whole_and_reads_for_everyone(tmp_path):
    path = tmp_path / "sub" / "eval.json"
    atomic.write_text(path, "old\n")
    atomic.write_bytes(path, b"new\n")
    assert path.read_bytes() == b"new\n"
    assert stat.S_IMODE(path.stat().st_mode) == 0o644
    assert sorted(p.name for p in path.parent.iterdir()) == ["eval.json"]


def test_a_failed_write_keeps_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "figure.png"
    path.write_bytes(b"old")

    def fails_midway(stream):
        stream.write(b"half a figure")
        raise OSError("No space left on device")

    with pytest.raises(OSError, match="No space left"):
        atomic.write_with(path, fails_midway)
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["figure.png"]


def test_the_temporary_file_keeps_the_suffix_a_writer_may_read(tmp_path):
    seen = []
    atomic.write_with(tmp_path / "strip.gif", lambda stream: seen.extend(p.name for p in tmp_path.iterdir()))
    assert len(seen) == 1 and seen[0].startswith(".strip.gif.") and seen[0].endswith(".gif")
    assert [p.name for p in tmp_path.iterdir()] == ["strip.gif"]
