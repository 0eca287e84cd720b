#!/usr/bin/env bash
# Trains and evaluates the model, the baselines and the ablation on each of the four
# datasets at the CPU recipe of experiments/configs/cpu.py (issue 5), then prints the
# tables (README.md, "Results"). About 13 minutes a run at 2000 steps on 2 idle cores.
# Re-running resumes: finished runs are only re-evaluated.
#   experiments/cpu_tables.sh [RUNS_DIR]                               (default runs/cpu)
#   DATASETS="uniform_prism" METHODS="model" STEPS=4000 experiments/cpu_tables.sh runs/cpu_4000
set -euo pipefail
RUNS=${1:-runs/cpu}
PY=${PY:-.venv/bin/python}
DATASETS=${DATASETS:-uniform_prism uniform_cube nu_prism nu_cube}
METHODS=${METHODS:-model lstm neural_ode no_dyn}
STEPS_FLAG=()
[[ -n "${STEPS:-}" ]] && STEPS_FLAG=(--config.training.num_steps="$STEPS")
config_for() {  # method dataset -> config argument
  case $1 in
    model) echo "experiments/configs/cpu.py:$2" ;;
    lstm | neural_ode | no_dyn | leaky_decoder) echo "experiments/configs/$1.py:cpu/$2" ;;
    *) echo "unknown method '$1' (model, lstm, neural_ode, no_dyn, leaky_decoder)" >&2; exit 2 ;;
  esac
}
workdirs=()
for dataset in $DATASETS; do
  for method in $METHODS; do
    workdir="$RUNS/$dataset/$method"
    config=$(config_for "$method" "$dataset")
    start=$(date +%s)
    "$PY" -m experiments.run --config="$config" --workdir="$workdir" "${STEPS_FLAG[@]}"
    echo "$dataset $method: trained in $(( ($(date +%s) - start) / 60 )) min" | tee -a "$RUNS/train_minutes.txt"
    "$PY" -m experiments.evaluate --workdir="$workdir"
    workdirs+=("$workdir")
  done
done
"$PY" -m experiments.table --workdirs "$(IFS=,; echo "${workdirs[*]}")"
