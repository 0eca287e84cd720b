"""The run, evaluation and datagen command lines under faults, with real processes.

A run killed with SIGKILL at its step-8 checkpoint resumes to the same parameters as an
uninterrupted run (through a window curriculum whose second stage starts after the resume
point), marks the first metrics row after the resume, and holds its workdir
against a second run meanwhile; a damaged checkpoint is skipped for the one before it; a
full and a read-only disk, an unknown config field and a killed datagen each end in one
line. The slow runs are made once, by the module fixture.
"""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import uuid

import chex
import jax
import numpy as np
import pytest

from experiments.configs import test as test_config
from so3jax import data, metrics_log, report, train

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# The same XLA flags in every process, so the parameters can be compared bit for bit.
ENVIRONMENT = dict(os.environ, SO3JAX_NO_YNN="1")
# A window curriculum whose second stage (from step index 6) starts after the resume point
# (step 4): a resumed run must draw the same windows of the same lengths as a straight one.
CURRICULUM = "0:3,6:4"
OVERRIDES = ["--config.training.log_every=3", f"--config.recipe.seq_len_curriculum={CURRICULUM}"]

# Trains like experiments.run, but SIGKILLs itself as the step-8 checkpoint is saved.
KILLED_RUN = """
import os, signal, sys
from experiments.configs import test as test_config
from so3jax import checkpoints, train
save = checkpoints.RunCheckpoints.save
def save_or_die(self, step, state, **kwargs):
    if step == 8:
        # Step 4's save is asynchronous: let it finish, so the kill lands on step 8's save
        # alone whatever the machine's load (else the resume may find no checkpoint at all).
        self.latest.wait_until_finished()
        self.best.wait_until_finished()
        os.kill(os.getpid(), signal.SIGKILL)
    save(self, step, state, **kwargs)
checkpoints.RunCheckpoints.save = save_or_die
config = test_config.get_config()
config.dataset.path = sys.argv[1]
config.training.log_every = 3
config.recipe.seq_len_curriculum = sys.argv[3]
train.train_and_evaluate(config, sys.argv[2])
"""


def _config(dataset_dir):
    config = test_config.get_config()
    config.dataset.path = str(dataset_dir)
    config.training.log_every = 3
    config.recipe.seq_len_curriculum = CURRICULUM
    return config


def _run_command(workdir, dataset_dir, *extra):
    return [
        sys.executable, "-m", "experiments.run", "--config=experiments/configs/test.py", f"--workdir={workdir}",
        f"--config.dataset.path={dataset_dir}", *OVERRIDES, *extra,
    ]  # fmt: skip


@pytest.fixture(scope="module")
def runs(tiny_dataset, tmp_path_factory):
    """A straight run, and a run killed at step 8 resumed by experiments.run while a second run tries its workdir."""
    root = tmp_path_factory.mktemp("faults")
    straight = train.train_and_evaluate(_config(tiny_dataset), root / "straight")
    killed = subprocess.run(
        [sys.executable, "-c", KILLED_RUN, str(tiny_dataset), str(root / "resumed"), CURRICULUM],
        cwd=REPO, env=ENVIRONMENT, capture_output=True, text=True,
    )  # fmt: skip
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    lock = root / "resumed" / ".lock"
    assert json.loads(lock.read_text())["pid"] > 0  # the dead run's lock is still there
    rows_before = metrics_log.read_metrics(root / "resumed" / "metrics.jsonl")
    first = subprocess.Popen(
        _run_command(root / "resumed", tiny_dataset), cwd=REPO, env=ENVIRONMENT,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and first.poll() is None:
        holder = lock.read_text().strip()
        if holder and json.loads(holder)["pid"] == first.pid:
            break
        time.sleep(0.2)
    second = subprocess.run(
        _run_command(root / "resumed", tiny_dataset), cwd=REPO, env=ENVIRONMENT, capture_output=True, text=True
    )
    out, err = first.communicate(timeout=600)
    assert first.returncode == 0, err[-3000:]
    return dict(
        root=root, straight=straight, rows_before=rows_before, first_out=out + err, first_pid=first.pid,
        second=second, dataset=tiny_dataset,
    )  # fmt: skip


def _restore(workdir, dataset_dir, checkpoint="latest", notify=None):
    config = _config(dataset_dir)
    spec = train.model_spec_from_config(config, data.load_dataset(dataset_dir))
    return report.restore_variables(spec, config, workdir, checkpoint, notify=notify or (lambda message: None))


def test_a_killed_run_resumes_to_the_same_parameters_and_marks_the_first_row(runs):
    # The killed run logged steps 3 and 6 (and val at 4), then died saving step 8.
    assert [(r["step"], r["split"]) for r in runs["rows_before"]] == [
        (3, "train"),
        (4, "val"),
        (6, "train"),
        (8, "train"),
        (8, "val"),
    ]
    output = runs["first_out"]
    assert "took over the lock of" in output and "which is no longer running" in output
    assert "resumed from step 4 of 8" in output
    assert "dropped 3 records logged after step 4" in output
    variables, step, _ = _restore(runs["root"] / "resumed", runs["dataset"])
    assert step == 8
    chex.assert_trees_all_equal(jax.device_get(variables["params"]), jax.device_get(runs["straight"].params))
    rows = metrics_log.read_metrics(runs["root"] / "resumed" / "metrics.jsonl")
    assert len({(r["step"], r["split"]) for r in rows}) == len(rows)  # nothing logged twice
    train_rows = {r["step"]: r for r in rows if r["split"] == "train"}
    assert sorted(train_rows) == [3, 6, 8]
    # Step 6's row averages steps 5 and 6 only (the run restarted at 4): marked as such.
    assert train_rows[6]["steps_averaged"] == 2 and train_rows[6]["resumed_from_step"] == 4
    assert train_rows[3]["steps_averaged"] == 3 and "resumed_from_step" not in train_rows[3]
    straight_rows = metrics_log.read_metrics(runs["root"] / "straight" / "metrics.jsonl")
    np.testing.assert_allclose(
        train_rows[8]["total"], [r for r in straight_rows if r["step"] == 8][0]["total"], rtol=1e-6
    )
    # The curriculum's second stage starts at step index 6, so step 7 is the first of length 4.
    lengths = lambda rows: [(r["step"], r["seq_len"]) for r in rows if r["split"] == "train"]  # noqa: E731
    assert lengths(straight_rows) == lengths(rows) == [(3, 3), (6, 3), (8, 4)]
    assert any((runs["root"] / "straight" / "checkpoints" / "best").iterdir())


def test_a_second_run_on_a_held_workdir_names_the_holder_and_exits(runs):
    second = runs["second"]
    assert second.returncode != 0 and "Traceback" not in second.stderr
    assert f"is in use by another run: PID {runs['first_pid']} on host" in second.stderr


def test_a_damaged_newest_checkpoint_is_skipped_by_evaluation_and_resume(runs):
    workdir = runs["root"] / "damaged"
    shutil.copytree(runs["root"] / "straight", workdir)
    for path in (workdir / "checkpoints" / "latest" / "8").rglob("*"):
        if path.is_file() and path.parent.name == "d":
            path.write_bytes(b"garbage")
    heard = []
    _, step, _ = _restore(workdir, runs["dataset"], notify=heard.append)
    assert step == 4 and len(heard) == 1
    assert (
        heard[0].startswith(f"skipped checkpoint {workdir / 'checkpoints' / 'latest' / '8'} (")
        and "using step 4" in heard[0]
    )
    assert len(heard[0]) < 400  # the TensorStore status, not its spec dump
    # Resume: from step 4, the damaged step 8 set aside, and the same parameters at the end.
    heard.clear()
    state = train.train_and_evaluate(_config(runs["dataset"]), workdir, notify=heard.append)
    assert any("resumed from step 4 of 8" in line for line in heard)
    assert (workdir / "checkpoints" / "damaged" / "latest-8").is_dir()
    chex.assert_trees_all_equal(jax.device_get(state.params), jax.device_get(runs["straight"].params))
    chex.assert_trees_all_equal(jax.device_get(state.opt_state), jax.device_get(runs["straight"].opt_state))
    # With every latest checkpoint damaged, evaluation names each and points at the best one.
    for path in (workdir / "checkpoints" / "latest").rglob("*"):
        if path.is_file() and path.parent.name == "d":
            path.write_bytes(b"garbage")
    best = sorted(int(p.name) for p in (workdir / "checkpoints" / "best").iterdir() if p.name.isdigit())[-1]
    with pytest.raises(ValueError, match=rf"step 8: .*step 4: .*--checkpoint=best \(step {best}\) may still restore"):
        _restore(workdir, runs["dataset"])


def test_evaluation_refuses_a_dataset_that_contradicts_the_run_s_config(runs, tmp_path):
    other = tmp_path / "regenerated"
    command = [
        sys.executable, "-m", "datagen.generate", "--config=datagen/configs/tiny.py", f"--out_dir={other}",
        "--config.num_trajectories=10", "--config.num_frames=12", "--config.seed=1",
    ]  # fmt: skip
    subprocess.run(command, cwd=REPO, check=True, capture_output=True)
    workdir = tmp_path / "run"
    workdir.mkdir()
    config = _config(other)
    (workdir / "config.json").write_text(config.to_json_best_effort())
    with pytest.raises(data.DatasetError, match=f"dataset {other} has seed=1 but config.dataset.generation.seed=0 in "):
        report.evaluate_workdir(workdir, show_progress=False)
    # A bad metrics line is named before any compute (this workdir has no checkpoint at all).
    config.dataset.path = str(runs["dataset"])
    (workdir / "config.json").write_text(config.to_json_best_effort())
    (workdir / "metrics.jsonl").write_text('{"step": 1, "split": "train"}\n{oops\n')
    with pytest.raises(metrics_log.MetricsFileError, match=r"metrics.jsonl:2: not a JSON metrics record"):
        report.evaluate_workdir(workdir, show_progress=False)


@pytest.fixture
def tmpfs(tmp_path):
    """Mounts a tmpfs of the given size (and options) under tmp_path; skipped where mount is not permitted."""
    mounted = []

    def mount(size, *options):
        point = tmp_path / f"tmpfs-{uuid.uuid4().hex[:6]}"
        point.mkdir()
        result = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", ",".join([f"size={size}", *options]), "tmpfs", str(point)],
            capture_output=True, text=True,
        )  # fmt: skip
        if result.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here: {result.stderr.strip()}")
        mounted.append(point)
        return point

    yield mount
    for point in mounted:
        subprocess.run(["umount", "-l", str(point)], check=False)


def test_a_full_disk_and_a_read_only_one_stop_the_run_in_one_line_before_training(tiny_dataset, tmp_path, tmpfs):
    full = tmpfs("3m")  # one checkpoint of the test model (latest and best) needs about 5 MB
    result = subprocess.run(
        _run_command(full / "run", tiny_dataset), cwd=REPO, env=ENVIRONMENT, capture_output=True, text=True
    )
    assert result.returncode != 0 and "Traceback" not in result.stderr
    line = result.stderr.strip().splitlines()[-1]
    assert line.startswith(f"error: no space for the checkpoints in {full / 'run' / 'checkpoints'}: about ")
    assert "MB free (No space left on device); free some space and rerun the same command: it starts at step 0" in line
    assert not (full / "run" / "metrics.jsonl").exists()  # stopped before the first step
    read_only = tmpfs("1m", "ro")
    result = subprocess.run(
        _run_command(read_only / "run", tiny_dataset), cwd=REPO, env=ENVIRONMENT, capture_output=True, text=True
    )
    assert result.returncode != 0 and "Traceback" not in result.stderr
    assert (
        result.stderr.strip()
        .splitlines()[-1]
        .startswith(f"error: cannot lock {read_only / 'run'}: Read-only file system")
    )


def test_an_unknown_config_field_is_one_line_naming_it(tmp_path):
    result = subprocess.run(
        _run_command(tmp_path / "run", tmp_path / "data", "--config.training.num_stepz=3"),
        cwd=REPO, env=ENVIRONMENT, capture_output=True, text=True,
    )  # fmt: skip
    assert result.returncode != 0 and "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines() == [
        'error: bad flag in --config.training.num_stepz: \'num_stepz\' Did you mean "num_steps" instead of "num_stepz"?'
    ]
    assert not (tmp_path / "run").exists()


def test_a_killed_multi_worker_datagen_s_partial_directory_is_removed_by_the_next_run(tmp_path):
    from datagen import generate
    from datagen.configs import tiny

    out_dir = tmp_path / "dataset"
    command = [
        sys.executable, "-m", "datagen.generate", "--config=datagen/configs/tiny.py", f"--out_dir={out_dir}",
        "--config.num_trajectories=400", "--config.num_frames=100", "--config.num_workers=2",
    ]  # fmt: skip
    # Its own process group, so that the kill takes its render workers too (as a shell's kill of a job does).
    generator = subprocess.Popen(
        command, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    deadline = time.monotonic() + 120
    partial = []
    while time.monotonic() < deadline and not partial:
        partial = [p for p in tmp_path.glob(".dataset.partial-*") if (p / data.IMAGES_FILE).exists()]
        time.sleep(0.1)
    assert partial, "the generator never started rendering"
    time.sleep(1.0)  # the workers are rendering
    os.killpg(generator.pid, signal.SIGKILL)
    generator.wait()
    assert partial[0].is_dir() and not out_dir.exists()
    # A live process's partial directory, and another host's, are left alone.
    live = tmp_path / f".dataset.partial-{socket.gethostname()}-{os.getppid()}"  # a live process
    elsewhere = tmp_path / ".dataset.partial-otherhost-1"
    live.mkdir()
    elsewhere.mkdir()
    config = tiny.get_config()
    config.update(num_trajectories=2, num_frames=4)
    heard = []
    request = generate.request_from_config(config, out_dir=out_dir)
    generate.write_planned_dataset(generate.plan_generation(request), show_progress=False, notify=heard.append)
    assert not partial[0].exists() and live.is_dir() and elsewhere.is_dir()
    assert len(heard) == 1 and heard[0].startswith(f"removed {partial[0]} (") and f"(PID {generator.pid})" in heard[0]
    assert data.load_dataset(out_dir).images.shape == (2, 4, 28, 28, 3)
