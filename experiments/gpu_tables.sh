#!/usr/bin/env bash
# Runs configs on a machine with a GPU for a fixed time budget, evaluates them, and writes
# the tables and archives of the results.
#
#   experiments/gpu_tables.sh [--runs DIR] [--out DIR] [--train-seconds S] [--max-steps N]
#                             [--min-steps N] [--bench-batch B] [CONFIG ...] [-- EXTRA_CONFIG_FLAGS...]
#
#   CONFIG           experiments.run --config arguments (default: the paper's three methods on
#                    the uniform prism: experiments/configs/uniform_prism.py,
#                    experiments/configs/lstm.py:uniform_prism, experiments/configs/neural_ode.py:uniform_prism);
#                    each trains in DIR/<config name, '/' and ':' as '-'>
#   --runs DIR       the workdirs (default runs/gpu)
#   --out DIR        benchmark.txt, tables.md (test split), tables_val.md (validation: choose
#                    on this one), runs.tar.gz (every workdir without checkpoints) and
#                    checkpoints_<name>.tar.gz (default DIR/out)
#   --train-seconds  the training budget of all configs together (default 330). First the
#                    paper's train step is timed at --bench-batch x 10 frames (default 256, the
#                    paper's batch); each config then gets 0.7 x S / (number of configs) of
#                    steps (0.3 is left for data feeding and evaluation), rounded down to 500,
#                    within [--min-steps (default 500), --max-steps (default the paper's 249000)],
#                    and is stopped at twice its share of S; a run stopped early keeps its
#                    last checkpoint, which is evaluated (eval.json says at which step)
#   -- FLAGS         more --config.* overrides for every run
#
# Needs an environment in which `python -c "import so3jax, jax; print(jax.devices())"` lists
# the GPU and MuJoCo renders headless (MUJOCO_GL=egl); PY names the interpreter (default
# python3). Without nvidia-smi it still runs, on the CPU: a check of everything but the GPU,
#   experiments/gpu_tables.sh --runs /tmp/gpu_check --min-steps 8 --max-steps 8 --bench-batch 4 \
#       experiments/configs/test.py
set -euo pipefail
usage() { sed -n '5,6p' "$0" | sed 's/^# \{0,2\}//' >&2; exit 2; }
RUNS=runs/gpu
OUT=
TRAIN_SECONDS=330
MAX_STEPS=249000
MIN_STEPS=500
BENCH_BATCH=256
CONFIGS=()
EXTRA_FLAGS=()
positive() {  # name value
  [[ "$2" =~ ^[1-9][0-9]*$ ]] || { echo "$1 must be a positive integer, got '$2'" >&2; exit 2; }
}
while (( $# )); do
  case $1 in
    --runs) RUNS=${2:?--runs needs a value}; shift 2 ;;
    --out) OUT=${2:?--out needs a value}; shift 2 ;;
    --train-seconds) positive "$1" "${2:-}"; TRAIN_SECONDS=$2; shift 2 ;;
    --max-steps) positive "$1" "${2:-}"; MAX_STEPS=$2; shift 2 ;;
    --min-steps) positive "$1" "${2:-}"; MIN_STEPS=$2; shift 2 ;;
    --bench-batch) positive "$1" "${2:-}"; BENCH_BATCH=$2; shift 2 ;;
    --) shift; EXTRA_FLAGS=("$@"); break ;;
    -h | --help) usage ;;
    -*) echo "unknown option '$1'" >&2; usage ;;
    *) CONFIGS+=("$1"); shift ;;
  esac
done
(( ${#CONFIGS[@]} )) || CONFIGS=(experiments/configs/uniform_prism.py experiments/configs/lstm.py:uniform_prism
  experiments/configs/neural_ode.py:uniform_prism)
for config in "${CONFIGS[@]}"; do
  [[ -f "${config%%:*}" ]] || { echo "config file '${config%%:*}' not found (from '$config')" >&2; exit 2; }
done
OUT=${OUT:-$RUNS/out}
PY=${PY:-python3}
export PYTHONUNBUFFERED=1
mkdir -p "$OUT" "$RUNS"

name_of() {  # config -> workdir name: experiments/configs/lstm.py:cpu/nu_cube -> lstm-cpu-nu_cube
  local base=${1##*/configs/}
  base=${base/.py/}
  echo "${base//[:\/]/-}"
}

if command -v nvidia-smi > /dev/null; then
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/benchmark.txt"
else
  echo "no nvidia-smi: running on $("$PY" -c 'import jax; print(jax.devices()[0].device_kind)')" | tee "$OUT/benchmark.txt"
fi
"$PY" -m experiments.benchmark_train_step --batch_sizes="$BENCH_BATCH" --seq_len=10 --repeats=5 | tee -a "$OUT/benchmark.txt"
num_configs=${#CONFIGS[@]}
step_s=$(tail -1 "$OUT/benchmark.txt" | awk '{print $3}')
steps=$(awk -v t="$TRAIN_SECONDS" -v s="$step_s" -v n="$num_configs" -v lo="$MIN_STEPS" -v hi="$MAX_STEPS" \
  'BEGIN { k = int(t * 0.7 / (s * n) / 500) * 500; print (k < lo ? lo : (k > hi ? hi : k)) }')
echo "median step ${step_s} s at batch $BENCH_BATCH: $steps steps a config" | tee -a "$OUT/benchmark.txt"

evaluated=()
for config in "${CONFIGS[@]}"; do
  workdir="$RUNS/$(name_of "$config")"
  timeout "$(( TRAIN_SECONDS * 2 / num_configs ))" "$PY" -m experiments.run --config="$config" --workdir="$workdir" \
    --config.training.num_steps="$steps" "${EXTRA_FLAGS[@]}" \
    || echo "$config: training stopped early (exit $?)" | tee -a "$OUT/benchmark.txt"
  if "$PY" -m experiments.evaluate --workdir="$workdir"; then
    evaluated+=("$workdir")
  else
    echo "$config: no checkpoint to evaluate" | tee -a "$OUT/benchmark.txt"
  fi
done
if (( ${#evaluated[@]} )); then
  "$PY" -m experiments.table --workdirs "$(IFS=,; echo "${evaluated[*]}")" > "$OUT/tables.md"
  "$PY" -m experiments.table --split=val --workdirs "$(IFS=,; echo "${evaluated[*]}")" > "$OUT/tables_val.md"
fi
# Checkpoints (~2.2 MiB each, up to 3 latest + 1 best a run) travel one archive a run.
tar czf "$OUT/runs.tar.gz" --exclude=checkpoints --exclude="$(basename "$OUT")" -C "$RUNS" .
for config in "${CONFIGS[@]}"; do
  name=$(name_of "$config")
  [[ -d "$RUNS/$name/checkpoints" ]] && tar czf "$OUT/checkpoints_$name.tar.gz" -C "$RUNS" "$name/checkpoints"
done
ls -la "$OUT"
