#!/usr/bin/env bash
# The "what limits STATVTPred against the Markov chain" runs of docs/results.md (T-Drive + Beijing).
# usage: R=runs/tdrive benchmarks/tdrive_beyond_budget.sh STEP...
#   STEP = context | lin16 | seeds | full | capacity
#   needs $R/data_trip and $R/data_random (`roadpred dataset build ... --split trip|random`) and,
#   for `context`, the runs of benchmarks/tdrive_cpu_budget.sh. Every evaluation: Filter on, the
#   first 10,000 test windows, written to RUN/eval_ctx_on_10k.json (with the seen/unseen-input
#   breakdown) and RUN/pred_test_on_10k.parquet.
set -u
cd "$(dirname "$0")/.."
R=${R:-runs/tdrive}
RP=.venv/bin/roadpred
BUDGET=(--filter --loss restricted --epochs 3 --max-val-windows 2000 --d-model 128 --d-ff 512
        --batch-size 250 --threads 1 --no-progress)
ev() {
  $RP evaluate "$1" --split test --filter on --max-windows 10000 --json \
      --predictions "$1/pred_test_on_10k.parquet" > "$1/eval_ctx_on_10k.json"
}
markov() {  # DATA OUT ORDER [extra train options]
  local d=$1 o=$2 k=$3; shift 3
  $RP train "$d" --model markov --markov-order "$k" --filter --max-val-windows 2000 \
      --no-progress -o "$o" "$@" > /dev/null
  ev "$o"
}
for step in "$@"; do
  case $step in
    context)  # re-evaluate the CPU-budget runs, plus full-data Markov chains
      for s in trip random; do
        for k in 2 3; do [ -d "$R/run_${s}_markov$k" ] || markov "$R/data_$s" "$R/run_${s}_markov$k" $k; done
        for run in "$R"/run_"${s}"_*/ "$R"/rst_"${s}"_*/; do [ -d "$run" ] && ev "${run%/}"; done
      done ;;
    lin16)  # longer input context: windows of 16 -> 4, same 30k-window budget
      D=$R/data_trip_in16
      $RP dataset build "$R/matched.parquet" --network "$R/beijing" -o "$D" --l-in 16 --l-out 4 --split trip
      for k in 2 3; do markov "$D" "$R/in16_trip_markov${k}_30k" $k --max-train-windows 30000; done
      for m in statvtpred transformer; do
        $RP train "$D" --model $m "${BUDGET[@]}" --max-train-windows 30000 --seed 0 -o "$R/in16_trip_rst_$m"
        ev "$R/in16_trip_rst_$m"
      done ;;
    seeds)  # the restricted-loss 30k runs again with seeds 1 and 2
      for seed in 1 2; do
        for m in statvtpred transformer; do
          $RP train "$R/data_trip" --model $m "${BUDGET[@]}" --max-train-windows 30000 --seed $seed \
              -o "$R/seed${seed}_trip_rst_$m"
          ev "$R/seed${seed}_trip_rst_$m"
        done
      done ;;
    full)  # every training window (~363.7k), 3 epochs: STATVTPred on both splits, Transformer on trip
      for s in trip random; do
        $RP train "$R/data_$s" --model statvtpred "${BUDGET[@]}" --seed 0 -o "$R/full_${s}_statvtpred"
        ev "$R/full_${s}_statvtpred"
      done
      $RP train "$R/data_trip" --model transformer "${BUDGET[@]}" --seed 0 -o "$R/full_trip_transformer"
      ev "$R/full_trip_transformer" ;;
    capacity)  # the paper's M = 256 (d_ff 1024), every training window, 2 epochs, trip split
      $RP train "$R/data_trip" --model statvtpred "${BUDGET[@]}" --epochs 2 --d-model 256 --d-ff 1024 \
          --seed 0 -o "$R/full_trip_statvtpred_d256"
      ev "$R/full_trip_statvtpred_d256" ;;
    *) echo "unknown step $step (context | lin16 | seeds | full | capacity)" >&2; exit 2 ;;
  esac
done
