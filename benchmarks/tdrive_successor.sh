#!/usr/bin/env bash
# The issue-11 runs of docs/results.md: the successor model against the order-2 Markov chain on
# T-Drive + Beijing (every training window, the whole test split), one run per line.
# usage: R=runs/tdrive benchmarks/tdrive_successor.sh STEP...
#   STEP = data                                       (builds $R/beijing, $R/matched.parquet, $R/data_*)
#        | data7 | screen7 | prefix7 | random7   (the seventh session: dataset format 5 with
#                                 --prefix, the prefix group's screens and full runs; the
#                                 random split with higher count orders)
#        | data8 | vehicle8      (the eighth session: the vehicle-disjoint split as dataset format 5
#                                 with data5_trip's flags, and the default model on it, seeds 0-2,
#                                 the order-2 chain in seed 0's run)
#        | signal9 | gate9         (the ninth session, no training: the vehicle's own history against
#                                 the fleet's order-2 counts, tdrive_vehicle_signal.py, on
#                                 data5_trip and data5_vehicle; the confidence gate between
#                                 the saved default models and the chain, tdrive_gate.py)
#        | main | orders3 | splits | vehicle | seeds | variant | ablation      (needs $R/data_{trip,vehicle,random}, $R/beijing)
#        | new                   (the second session: +vehicle,smooth,gru and +vehicle on the trip split)
#        | third                 (the third session's reference: trip, vehicle, random, seed 0, greedy + MBR)
#        | screen3 | third_new     (the third session: lookahead, ensemble heads; screen = 120k windows, 1 epoch)
#        | fourth                (the fourth session, after the turn-cost re-match: third, seeds 1-2 on every split)
#        | screen4 | speed4      (the fourth session: the leak-free speed group, dataset format 4)
#        | screen5 | route5      (the fifth session: the route-optimality group; then
#                                 benchmarks/tdrive_route_breakdown.py, before / after the next fix)
#        | data6 | sixth | sixth_same  (the sixth session: issue 14's proposed matcher, not the
#                                 default: $R/matched_p.parquet, $R/data4p_trip, the reference
#                                 runs on it, and on it with data4_trip's trip split; then
#                                 benchmarks/tdrive_rematch_compare.py)
set -u
cd "$(dirname "$0")/.."
R=${R:-runs/tdrive}
run() {  # OUT [options]
  local o=$1; shift
  [ -f "$R/$o/result.json" ] && grep -q load_after "$R/$o/result.json" && return
  nice -n 10 .venv/bin/python benchmarks/tdrive_successor.py "$@" --network "$R/beijing" \
      --threads 1 -o "$R/$o" > "$R/$o.log" 2>&1
}
step() {
  case $1 in
    data)  # the matcher's defaults (issue 14); match writes each fix's time (column t); the
           # datasets (format 4) carry each window's real fixes (the speed group)
      B=../shared/data/beijing_sparsetaxi_mapmatching_groundtruth/derived_lonlat/edges.csv.gz
      T=../shared/data/tdrive_beijing_taxi_1hour_subset/taxi_log_2008_by_id_subset.tar.gz
      mkdir -p "$R"
      [ -d "$R/beijing" ] || nice -n 10 .venv/bin/roadpred network build $B --id edge_id \
          --source src_node_id --target dst_node_id -o "$R/beijing"
      [ -f "$R/trips.parquet" ] || { nice -n 10 .venv/bin/roadpred gps import $T -o "$R/raw.parquet" &&
          nice -n 10 .venv/bin/roadpred gps clean "$R/raw.parquet" -o "$R/trips.parquet" \
              --bbox 116.14,39.74,116.80,40.10; }
      [ -f "$R/matched.parquet" ] || nice -n 10 .venv/bin/roadpred match "$R/beijing" "$R/trips.parquet" \
          -o "$R/matched.parquet" --delta-m 5000 --threads 2
      for s in trip vehicle random; do
        nice -n 10 .venv/bin/roadpred dataset build "$R/matched.parquet" --network "$R/beijing" \
            -o "$R/data_$s" --split $s --fixes
      done ;;
    new)  # the reference is step main (same data); greedy and MBR decoding
      run succ_trip_s0 "$R/data_trip" --seed 0 --decoders greedy,mbr
      run new_vsg_trip_s0 "$R/data_trip" --seed 0 --groups +vehicle,smooth,gru --no-markov \
          --decoders greedy,mbr
      run new_v_trip_s0 "$R/data_trip" --seed 0 --groups +vehicle --no-markov --decoders greedy ;;
    third)  # after the re-match (/work/tdrive); seeds 1, 2: step seeds
      for s in trip vehicle random; do
        run "succ_${s}_s0" "$R/data_$s" --seed 0 --decoders greedy,mbr
      done ;;
    screen3)  # cheap screens against the default at the same budget: first 120k training windows, 1 epoch
      for g in counts,geom,road,fourier,context +ahead; do
        run "screen3_${g//,/+}" "$R/data_trip" --seed 0 --groups "$g" --max-train 120000 --epochs 1 \
            --no-markov --decoders greedy
      done
      run screen3_heads4 "$R/data_trip" --seed 0 --heads 4 --max-train 120000 --epochs 1 --no-markov \
          --decoders greedy ;;
    third_new)  # full runs; the reference (default, seed 0, with the chain) is step third (succ_trip_s0)
      run ahead_trip_s0 "$R/data_trip" --seed 0 --groups +ahead --no-markov --decoders greedy,mbr
      run combo_trip_s0 "$R/data_trip" --seed 0 --groups +ahead --heads 4 --folds 10 --no-markov \
          --decoders greedy,mbr ;;
    fourth)  # the reference on the turn-cost data (matcher defaults of issue 14), three seeds
      step third; step seeds
      for s in vehicle random; do
        for seed in 1 2; do
          run "succ_${s}_s$seed" "$R/data_$s" --seed $seed --no-markov --decoders greedy,mbr
        done
      done ;;
    screen4)  # the speed group (the windows' real fixes) against the default, seeds 0-2
      for seed in 0 1 2; do
        for g in counts,geom,road,fourier,context +speed; do
          run "screen4_${g//,/+}_s$seed" "$R/data_trip" --seed $seed --groups "$g" \
              --max-train 120000 --epochs 1 --no-markov --decoders greedy
        done
      done ;;
    speed4) for seed in 0 1 2; do  # full runs; the reference is step fourth (succ_trip_s*)
              run "speed_trip_s$seed" "$R/data_trip" --seed $seed --groups +speed --no-markov \
                  --decoders greedy,mbr
            done ;;
    screen5)  # the route group against the default, same budget, same run (seed 0 first)
      for seed in 0 1 2; do
        for g in +route counts,geom,road,fourier,context; do
          run "screen5_${g//,/+}_s$seed" "$R/data4_trip" --seed $seed --groups "$g" \
              --max-train 120000 --epochs 1 --no-markov --decoders greedy
        done
      done ;;
    route5) for seed in 0 1 2; do  # full runs; the reference is step fourth (succ_trip_s*)
              run "route_trip_s$seed" "$R/data4_trip" --seed $seed --groups +route --no-markov \
                  --decoders greedy,mbr
            done ;;
    data6)  # issue 14's proposal (docs/benchmarks.md, fifth round): the trips of step data, the
            # same match and dataset-build flags as data / data4_trip, plus the three flags
      P="--transition-beta-per-s 15 --transition-beta-min-dt-s 10 --emission-huber-m 50"
      # shellcheck disable=SC2086
      [ -f "$R/matched_p.parquet" ] || nice -n 10 .venv/bin/roadpred match "$R/beijing" \
          "$R/trips.parquet" -o "$R/matched_p.parquet" --delta-m 5000 --threads 1 $P
      nice -n 10 .venv/bin/roadpred dataset build "$R/matched_p.parquet" --network "$R/beijing" \
          -o "$R/data4p_trip" --split trip --fixes ;;
    sixth) for seed in 0 1 2; do  # the reference on data6 (the chain with seed 0 only)
             m=--no-markov; [ $seed = 0 ] && m=
             # shellcheck disable=SC2086
             run "succp_trip_s$seed" "$R/data4p_trip" --seed $seed $m --decoders greedy,mbr
           done ;;
    sixth_same)  # the same on the reference's trip split (a re-match reshuffles the trip
                 # split); the reference: data4_trip (pred4's) or step data's data_trip
      ref=$R/data4_trip; [ -d "$ref" ] || ref=$R/data_trip
      for seed in 0 1 2; do
        m=--no-markov; [ $seed = 0 ] && m=
        # shellcheck disable=SC2086
        run "succq_trip_s$seed" "$R/data4p_trip" --seed $seed $m --split-like "$ref" \
            --decoders greedy,mbr
      done ;;
    data7)  # dataset format 5: data4_trip's flags plus --prefix (the same windows and split);
            # the random split for random7 (without the per-window columns: not used there)
      for s in trip random; do
        f="--fixes --prefix"; [ $s = random ] && f=
        # shellcheck disable=SC2086
        nice -n 10 .venv/bin/roadpred dataset build "$R/matched.parquet" --network "$R/beijing" \
            -o "$R/data5_$s" --split $s $f
      done ;;
    screen7)  # the prefix group against the default, same budget, same run (seed 0 first)
      for seed in 0 1 2; do
        for g in +prefix counts,geom,road,fourier,context; do
          run "screen7_${g//,/+}_s$seed" "$R/data5_trip" --seed $seed --groups "$g" \
              --max-train 120000 --epochs 1 --no-markov --decoders greedy
        done
      done ;;
    prefix7) for seed in 0 1 2; do  # full runs; the reference is step fourth (succ_trip_s*)
               run "prefix_trip_s$seed" "$R/data5_trip" --seed $seed --groups +prefix \
                   --no-markov --decoders greedy,mbr
             done ;;
    random7)  # recall on the random split: higher count orders (the contexts include the
              # predicted steps, so orders up to 11 can match a training window exactly)
      for o in 8 10 12; do
        run "succ_random_o${o}_s0" "$R/data5_random" --seed 0 --orders $o --no-markov \
            --decoders greedy,mbr
      done
      # the out-of-fold counts over windows instead of trips: a training window then sees its
      # own trip's other windows in the counts, as a random split's test windows do
      for o in 6 12; do
        run "succ_random_o${o}_win_s0" "$R/data5_random" --seed 0 --orders $o --fold-by window \
            --no-markov --decoders greedy,mbr
      done
      for seed in 1 2; do
        run "succ_random_o6_win_s$seed" "$R/data5_random" --seed $seed --orders 6 \
            --fold-by window --no-markov --decoders greedy,mbr
      done
      # the same folds on the trip split (held-out trips): what recall costs there
      run succ_trip_win_s0 "$R/data5_trip" --seed 0 --fold-by window --no-markov \
          --decoders greedy,mbr ;;
    data8)  # the vehicle-disjoint split, dataset format 5, the same flags as data7's data5_trip
      nice -n 10 .venv/bin/roadpred dataset build "$R/matched.parquet" --network "$R/beijing" \
          -o "$R/data5_vehicle" --split vehicle --fixes --prefix ;;
    vehicle8) for seed in 0 1 2; do  # the default model against the order-2 chain (seed 0's run)
                m=--no-markov; [ $seed = 0 ] && m=
                # shellcheck disable=SC2086
                run "succ5_vehicle_s$seed" "$R/data5_vehicle" --seed $seed $m --decoders greedy,mbr
              done ;;
    signal9) for s in trip vehicle; do
               nice -n 10 .venv/bin/python benchmarks/tdrive_vehicle_signal.py "$R/data5_$s" \
                   > "$R/vsignal_$s.json"
             done ;;
    gate9)  # the models of steps fourth (succ_trip_s*) and vehicle8 (succ5_vehicle_s0)
      for m in succ_trip_s0:trip succ_trip_s1:trip succ_trip_s2:trip succ5_vehicle_s0:vehicle; do
        nice -n 10 .venv/bin/python benchmarks/tdrive_gate.py "$R/data5_${m#*:}" \
            "$R/${m%:*}/model.pt" --threads 1 > "$R/gate_${m%:*}.json"
      done ;;
    main) run succ_trip_s0 "$R/data_trip" --seed 0 ;;
    orders3) run succ3_trip_s0 "$R/data_trip" --seed 0 --orders 3 --no-skipgrams ;;
    splits) for s in vehicle random; do run "succ_${s}_s0" "$R/data_$s" --seed 0; done ;;
    vehicle) run succ_vehicle_s0 "$R/data_vehicle" --seed 0 ;;
    variant) for seed in 0 1 2; do  # 10 folds, 128-wide MLP
               run "var_trip_f10_h128_s$seed" "$R/data_trip" --seed $seed --folds 10 --hidden 128 \
                   --no-markov --decoders greedy,mbr
             done ;;
    seeds) for seed in 1 2; do
             run "succ_trip_s$seed" "$R/data_trip" --seed $seed --no-markov --decoders greedy,mbr
           done ;;
    ablation)  # 2 epochs each (the time budget), greedy decoding
      for g in counts,geom,road,fourier,context counts geom road fourier context \
               geom,road,fourier,context counts,geom,road,fourier,context,id; do
        run "abl_trip_${g//,/+}" "$R/data_trip" --seed 0 --groups "$g" --no-markov \
            --decoders greedy --epochs 2
      done ;;
    *) echo "unknown step $1" >&2; exit 2 ;;
  esac
}
for st in "$@"; do step "$st"; done
