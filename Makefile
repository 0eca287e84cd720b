# Two commands do everything on a fresh Debian machine with Python 3.11:
#   make run    set up, then the main job on the embedded default
#   make test   set up, then the test suite
# Set-up is idempotent: the venv is rebuilt only when pyproject.toml or constraints.txt change.

PYTHON ?= python3.11
VENV := .venv
STAMP := $(VENV)/.installed
PY := $(VENV)/bin/python
WORKDIR ?= runs/quickstart

# glibc's malloc on transparent huge pages for everything make runs: XLA's train step
# 1.11-1.18x faster, its page faults gone (experiments/xla_cpu.py). A GLIBC_TUNABLES of your
# own is kept; the entry points add the tunable to it.
export GLIBC_TUNABLES ?= glibc.malloc.hugetlb=1

.PHONY: setup run demo test lint bench bench-reference clean

setup: $(STAMP)

$(STAMP): pyproject.toml constraints.txt .ci/system-packages
	./.ci/system-packages
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints.txt -e '.[dev]'
	touch $(STAMP)

# The quickstart: generate a small uniform-prism dataset, train ~10 minutes, evaluate.
run: $(STAMP)
	$(PY) -m experiments.run --config=experiments/configs/quickstart.py --workdir=$(WORKDIR)
	$(PY) -m experiments.evaluate --workdir=$(WORKDIR)
	@echo "figures: $(WORKDIR)/figures/  (eval.json: $(WORKDIR)/eval.json)"

demo: $(STAMP)
	$(PY) -m experiments.demo

# The train step as training runs it: fast CPU layers, chunking, experiments/xla_cpu.py's flags.
bench: $(STAMP)
	$(PY) -m datagen.benchmark
	$(PY) -m experiments.benchmark_train_step

# Side by side with the paper's PyTorch step: REFERENCE=its checkout TORCH_PYTHON=a CPU-torch python.
bench-reference: $(STAMP)
	$(PY) -m experiments.benchmark_reference --reference="$(REFERENCE)" --torch_python="$(TORCH_PYTHON)"

# One worker a core (at most 4), one test file a worker: module fixtures (the trained
# workdir of test_evaluate.py) are built once, and the workers share the test run's XLA
# compilation cache (tests/conftest.py), so a program compiled by one is loaded by the other.
# Files go out in collection order, which tests/conftest.py starts with the long ones.
# The 25 slowest set-ups and tests are listed at the end: where the suite's time goes.
test: $(STAMP)
	$(PY) -m pytest -q --numprocesses=auto --maxprocesses=4 --dist=loadfile --no-loadscope-reorder --durations=25

lint: $(STAMP)
	$(VENV)/bin/ruff check so3jax experiments datagen tests
	$(VENV)/bin/ruff format --check so3jax experiments datagen tests

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis
