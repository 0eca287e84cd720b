"""Shared test set-up: hypothesis profiles and float64 switching.

Tests run in float32 (the precision the model trains in) unless they compare against a
float64 reference: those take the `x64` fixture or enter `jax.enable_x64(True)`.
"""

import atexit
import os
import shutil
import subprocess
import sys
import tempfile

import jax
import pytest
from hypothesis import HealthCheck, settings

import datagen  # noqa: F401  (sets MUJOCO_GL / LP_NUM_THREADS before anything imports mujoco)

# CI draws fewer examples; a developer can ask for more with HYPOTHESIS_PROFILE=thorough.
settings.register_profile(
    "default", max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True
)
settings.register_profile("thorough", max_examples=1000, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))


# The suite compiles far more than it runs (a pose-first test run compiles some 300
# programs and runs most of them a few times), so the tests compile with LLVM's O0
# backend: the same HLO and the same float semantics, 28 % less time on
# tests/test_decoder_refit.py (BUILD_NOTES.md, "Reliability"). Set before jax starts its
# backend; inherited by the tests' subprocesses. Training and the benchmarks keep O3.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_backend_optimization_level=0".strip()
# XLA CPU's older loop emitter for fused elementwise code instead of its MLIR fusion
# emitters: the same HLO again, and the test config's train step compiles in 7 s against
# 16 s (BUILD_NOTES.md, "Reliability"). A flag of jaxlib 0.10 (constraints.txt pins it).
if "xla_cpu_use_fusion_emitters" not in os.environ["XLA_FLAGS"]:
    os.environ["XLA_FLAGS"] += " --xla_cpu_use_fusion_emitters=false"

# Runs of the same config in one test run (resume tests, subprocesses) compile identical
# programs; one persistent compilation cache for the whole run compiles each of them once.
# The first process to load this file (pytest itself, or its xdist controller) makes the
# cache and removes it at exit; xdist workers and the tests' subprocesses inherit it.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="so3jax-xla-cache-")
    atexit.register(shutil.rmtree, os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)
_COMPILATION_CACHE = os.environ["JAX_COMPILATION_CACHE_DIR"]
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
jax.config.update("jax_compilation_cache_dir", _COMPILATION_CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


@pytest.fixture
def x64():
    """Computes in float64 for the duration of a test (comparisons with float64 oracles)."""
    with jax.enable_x64(True):
        yield


REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """A 10 x 12-frame uniform-prism dataset at 28x28 that the test config trains on."""
    out_dir = tmp_path_factory.mktemp("data") / "tiny_prism"
    command = [
        sys.executable, "-m", "datagen.generate", "--config=datagen/configs/tiny.py", f"--out_dir={out_dir}",
        "--config.num_trajectories=10", "--config.num_frames=12",
    ]  # fmt: skip
    subprocess.run(command, cwd=REPO, check=True, capture_output=True)
    return out_dir


# The files that train runs (module fixtures, subprocesses) take a minute or more each; run
# first, they let the workers share the short files out at the end instead of one worker
# finishing a long file alone (pytest-xdist hands out whole files, `--dist=loadfile`, in
# collection order when the Makefile passes `--no-loadscope-reorder`).
_LONG_FILES = ("test_train.py", "test_pose_init.py", "test_evaluate.py", "test_model.py", "test_faults.py")


def pytest_collection_modifyitems(items):
    def rank(item):
        name = item.path.name
        return _LONG_FILES.index(name) if name in _LONG_FILES else len(_LONG_FILES)

    items.sort(key=rank)  # stable: the order within a file and among the rest is kept
