#!/usr/bin/env bash
# Trains and evaluates the model, both baselines, the ablation and the leaky decoder on
# the uniform prism at the CPU budget of experiments/configs/uniform_prism_cpu.py, then
# prints the tables. About 5 x 12-15 minutes on 2 cores. Re-running resumes: finished
# runs are only re-evaluated.
#   experiments/prism_cpu_table.sh [RUNS_DIR]      (default runs/prism_cpu)
set -euo pipefail
RUNS=${1:-runs/prism_cpu}
PY=${PY:-.venv/bin/python}
declare -A CONFIGS=(
  [model]=experiments/configs/uniform_prism_cpu.py
  [lstm]=experiments/configs/lstm.py:uniform_prism_cpu
  [neural_ode]=experiments/configs/neural_ode.py:uniform_prism_cpu
  [no_dyn]=experiments/configs/no_dyn.py:uniform_prism_cpu
  [leaky]=experiments/configs/leaky_decoder.py:uniform_prism_cpu
)
for method in model lstm neural_ode no_dyn leaky; do
  start=$(date +%s)
  "$PY" -m experiments.run --config="${CONFIGS[$method]}" --workdir="$RUNS/$method"
  echo "$method: trained in $(( ($(date +%s) - start) / 60 )) min" | tee -a "$RUNS/train_minutes.txt"
done
for method in model lstm neural_ode no_dyn leaky; do
  "$PY" -m experiments.evaluate --workdir="$RUNS/$method"
done
"$PY" -m experiments.table --workdirs "$RUNS"/model "$RUNS"/lstm "$RUNS"/neural_ode "$RUNS"/no_dyn "$RUNS"/leaky
