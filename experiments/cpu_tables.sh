#!/usr/bin/env bash
# Trains and evaluates every method on every dataset at the CPU recipe of
# experiments/configs/cpu.py, then prints the tables (README.md, "Results"). 13-15 minutes
# a run at 2000 steps on 2 idle cores, so the default 4 datasets x 5 methods take ~4.5 h.
# Re-running resumes: finished runs are only re-evaluated.
#
#   experiments/cpu_tables.sh [RUNS_DIR] [--datasets "D ..."] [--methods "M ..."] [--steps N]
#                             [--jobs N] [-- EXTRA_CONFIG_FLAGS...]
#
#   RUNS_DIR     default runs/cpu; the run of dataset D and method M is RUNS_DIR/D/M
#   --datasets   of uniform_prism uniform_cube nu_prism nu_cube (default: all four)
#   --methods    of model lstm neural_ode no_dyn leaky_decoder pose (default: the first five;
#                pose is the pose-first method of experiments/configs/pose.py, ~30-60 min a run)
#   --steps      training steps of every run (default: cpu.py's 2000)
#   --jobs       runs trained at a time, each logging to RUNS_DIR/D/M.log (default 1). The
#                runs are independent and deterministic, so only the wall time changes; on
#                2 cores it buys nothing (two runs side by side take as long as two in a row)
#   -- FLAGS     more --config.* overrides for every run, e.g. the paper's latent weights:
#                -- --config.loss_weights.latent_rotation=1 --config.loss_weights.latent_momentum=1
#                   --config.loss_weights.energy=0.1
#
# DATASETS, METHODS, STEPS and JOBS in the environment set the same defaults. PY names the
# interpreter (default .venv/bin/python).
set -euo pipefail
usage() { sed -n '7,8p' "$0" | sed 's/^# \{0,2\}//' >&2; exit 2; }
RUNS=runs/cpu
DATASETS=${DATASETS:-uniform_prism uniform_cube nu_prism nu_cube}
METHODS=${METHODS:-model lstm neural_ode no_dyn leaky_decoder}
STEPS=${STEPS:-}
JOBS=${JOBS:-1}
EXTRA_FLAGS=()
while (( $# )); do
  case $1 in
    --datasets) DATASETS=${2:?--datasets needs a value}; shift 2 ;;
    --methods) METHODS=${2:?--methods needs a value}; shift 2 ;;
    --steps) STEPS=${2:?--steps needs a value}; shift 2 ;;
    --jobs) JOBS=${2:?--jobs needs a value}; shift 2 ;;
    --) shift; EXTRA_FLAGS=("$@"); break ;;
    -h | --help) usage ;;
    -*) echo "unknown option '$1'" >&2; usage ;;
    *) RUNS=$1; shift ;;
  esac
done
PY=${PY:-.venv/bin/python}
[[ -z "$STEPS" ]] || EXTRA_FLAGS=(--config.training.num_steps="$STEPS" "${EXTRA_FLAGS[@]}")
[[ "$JOBS" =~ ^[1-9][0-9]*$ ]] || { echo "--jobs must be a positive integer, got '$JOBS'" >&2; exit 2; }
config_for() {  # method dataset -> config argument
  case $1 in
    model) echo "experiments/configs/cpu.py:$2" ;;
    pose) echo "experiments/configs/pose.py:$2" ;;
    lstm | neural_ode | no_dyn | leaky_decoder) echo "experiments/configs/$1.py:cpu/$2" ;;
    *) echo "unknown method '$1' (model, lstm, neural_ode, no_dyn, leaky_decoder, pose)" >&2; exit 2 ;;
  esac
}
run_one() {  # method dataset workdir
  local start config
  config=$(config_for "$1" "$2")
  start=$(date +%s)
  "$PY" -m experiments.run --config="$config" --workdir="$3" "${EXTRA_FLAGS[@]}"
  echo "$2 $1: trained in $(( ($(date +%s) - start) / 60 )) min (JOBS=$JOBS)" | tee -a "$RUNS/train_minutes.txt"
  "$PY" -m experiments.evaluate --workdir="$3"
}
# Check every name and make every dataset first, so parallel runs never race to generate
# the same one (cpu.py refuses an unknown dataset by name).
for method in $METHODS; do config_for "$method" uniform_prism > /dev/null; done
for dataset in $DATASETS; do
  case $dataset in
    uniform_prism | uniform_cube | nu_prism | nu_cube) ;;
    *) echo "unknown dataset '$dataset' (uniform_prism, uniform_cube, nu_prism, nu_cube)" >&2; exit 2 ;;
  esac
done
mkdir -p "$RUNS"
for dataset in $DATASETS; do
  "$PY" -c "import sys; from experiments import datasets; from experiments.configs import cpu
print(datasets.ensure_dataset(cpu.get_config(sys.argv[1])))" "$dataset"
done
workdirs=()
pids=()
# Method-major, so with --jobs > 1 every dataset's model run comes first.
for method in $METHODS; do
  for dataset in $DATASETS; do
    workdir="$RUNS/$dataset/$method"
    workdirs+=("$workdir")
    if (( JOBS > 1 )); then
      mkdir -p "$RUNS/$dataset"
      run_one "$method" "$dataset" "$workdir" > "$workdir.log" 2>&1 &
      pids+=($!)
      while (( $(jobs -rp | wc -l) >= JOBS )); do wait -n || true; done
    else
      run_one "$method" "$dataset" "$workdir"
    fi
  done
done
status=0
for pid in "${pids[@]}"; do wait "$pid" || status=1; done
(( status == 0 )) || { echo "a run failed; see $RUNS/*/*.log" >&2; exit 1; }
"$PY" -m experiments.table --workdirs "$(IFS=,; echo "${workdirs[*]}")"
