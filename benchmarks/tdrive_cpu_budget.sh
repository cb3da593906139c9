#!/usr/bin/env bash
# The T-Drive + Beijing runs of docs/results.md ("the neural models on a CPU budget"), one split.
# usage: R=runs/tdrive benchmarks/tdrive_cpu_budget.sh SPLIT MODEL...
#   needs $R/data_SPLIT from `roadpred dataset build ... --split SPLIT -o $R/data_SPLIT`;
#   trains Markov order 2 and 3 and each MODEL on the first 30,000 training windows, then
#   evaluates every run with and without the Filter on the first 10,000 test windows.
set -u
cd "$(dirname "$0")/.."
R=${R:-runs/tdrive}
RP=.venv/bin/roadpred
s=$1; shift
COMMON=(--epochs 3 --max-train-windows 30000 --max-val-windows 2000 --d-model 128 --d-ff 512
        --batch-size 250 --threads 1 --no-progress --seed 0)
for k in 2 3; do
  $RP train "$R/data_$s" --model markov --markov-order $k --filter --max-train-windows 30000 \
      --max-val-windows 2000 -o "$R/run_${s}_markov${k}_30k" --no-progress
done
for m in "$@"; do
  $RP train "$R/data_$s" --model "$m" --filter "${COMMON[@]}" -o "$R/run_${s}_$m"
done
for run in "$R"/run_"${s}"_*/; do
  for f in on off; do
    $RP evaluate "$run" --split test --filter $f --max-windows 10000 --json \
        > "$run/eval_test_${f}_10k.json"
  done
done
