#!/usr/bin/env bash
# Trains and evaluates the model, both baselines, the ablation and the leaky decoder on
# the uniform prism at the CPU budget of experiments/configs/uniform_prism_cpu.py, then
# prints the tables (README.md, "Results"). About 16 minutes a method on 2 cores.
# Re-running resumes: finished runs are only re-evaluated.
#   experiments/prism_cpu_table.sh [RUNS_DIR]            (default runs/prism_cpu)
#   STEPS=4000 METHODS="model lstm neural_ode" experiments/prism_cpu_table.sh runs/prism_cpu_4000
set -euo pipefail
RUNS=${1:-runs/prism_cpu}
PY=${PY:-.venv/bin/python}
METHODS=${METHODS:-model lstm neural_ode no_dyn leaky}
STEPS_FLAG=()
[[ -n "${STEPS:-}" ]] && STEPS_FLAG=(--config.training.num_steps="$STEPS")
declare -A CONFIGS=(
  [model]=experiments/configs/uniform_prism_cpu.py
  [lstm]=experiments/configs/lstm.py:uniform_prism_cpu
  [neural_ode]=experiments/configs/neural_ode.py:uniform_prism_cpu
  [no_dyn]=experiments/configs/no_dyn.py:uniform_prism_cpu
  [leaky]=experiments/configs/leaky_decoder.py:uniform_prism_cpu
)
mkdir -p "$RUNS"
for method in $METHODS; do
  start=$(date +%s)
  "$PY" -m experiments.run --config="${CONFIGS[$method]}" --workdir="$RUNS/$method" "${STEPS_FLAG[@]}"
  echo "$method: trained in $(( ($(date +%s) - start) / 60 )) min" | tee -a "$RUNS/train_minutes.txt"
done
workdirs=()
for method in $METHODS; do
  "$PY" -m experiments.evaluate --workdir="$RUNS/$method"
  workdirs+=("$RUNS/$method")
done
"$PY" -m experiments.table --workdirs "$(IFS=,; echo "${workdirs[*]}")"
