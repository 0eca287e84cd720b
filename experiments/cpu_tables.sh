#!/usr/bin/env bash
# Trains and evaluates the model, the baselines, the ablation and the paper's leaky
# decoder on each of the four datasets at the CPU recipe of experiments/configs/cpu.py
# (issue 5), then prints the tables (README.md, "The four datasets"). 13-15 minutes a
# run at 2000 steps on 2 idle cores, so the 20 runs take about 4.5 hours.
# Re-running resumes: finished runs are only re-evaluated.
#   experiments/cpu_tables.sh [RUNS_DIR]                               (default runs/cpu)
#   DATASETS="uniform_prism" METHODS="model" STEPS=4000 experiments/cpu_tables.sh runs/cpu_4000
# JOBS=N trains N runs at a time, each logging to RUNS_DIR/<dataset>/<method>.log. The
# runs are independent and each is deterministic, so only the wall time changes. On 2
# cores it buys nothing: two 2000-step runs side by side took 23-26 min each (2026-12-16),
# what two in a row take. It is for machines with more cores than one run uses.
set -euo pipefail
RUNS=${1:-runs/cpu}
PY=${PY:-.venv/bin/python}
DATASETS=${DATASETS:-uniform_prism uniform_cube nu_prism nu_cube}
METHODS=${METHODS:-model lstm neural_ode no_dyn leaky_decoder}
JOBS=${JOBS:-1}
STEPS_FLAG=()
[[ -n "${STEPS:-}" ]] && STEPS_FLAG=(--config.training.num_steps="$STEPS")
config_for() {  # method dataset -> config argument
  case $1 in
    model) echo "experiments/configs/cpu.py:$2" ;;
    lstm | neural_ode | no_dyn | leaky_decoder) echo "experiments/configs/$1.py:cpu/$2" ;;
    *) echo "unknown method '$1' (model, lstm, neural_ode, no_dyn, leaky_decoder)" >&2; exit 2 ;;
  esac
}
run_one() {  # method dataset workdir
  local start config
  config=$(config_for "$1" "$2")
  start=$(date +%s)
  "$PY" -m experiments.run --config="$config" --workdir="$3" "${STEPS_FLAG[@]}"
  echo "$2 $1: trained in $(( ($(date +%s) - start) / 60 )) min (JOBS=$JOBS)" | tee -a "$RUNS/train_minutes.txt"
  "$PY" -m experiments.evaluate --workdir="$3"
}
# Check every method name and make every dataset first, so parallel runs never race to
# generate the same one.
for method in $METHODS; do config_for "$method" uniform_prism > /dev/null; done
mkdir -p "$RUNS"
for dataset in $DATASETS; do
  "$PY" -c "import sys; from experiments import datasets; from experiments.configs import cpu
print(datasets.ensure_dataset(cpu.get_config(sys.argv[1])))" "$dataset"
done
workdirs=()
pids=()
# Method-major, so with JOBS > 1 every dataset's model run comes first.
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
