#!/usr/bin/env bash
# The T-Drive-sized pipeline, single process and on a 2-worker Dask LocalCluster, each stage
# timed by benchmarks/peak.py (wall, CPU, peak RSS of the whole process tree), then the
# outputs of the two runs compared.
#
#   benchmarks/tdrive_size.sh NETWORK_DIR TDRIVE_FOLDER WORK_DIR [STAGES]
#
# NETWORK_DIR: `roadpred network build` of Beijing (README); TDRIVE_FOLDER: from
# benchmarks/tdrive_size.py; STAGES: a subset of "single dask dataset compare" (default: all).
# Results: WORK_DIR/stages.jsonl (one line per stage) and WORK_DIR/compare.txt.
#
# dataset build runs on all matched trips (~73 M windows; dataset format 2 keeps it within
# 8 GB), or on those with trip_id < DATASET_TRIPS (env) when set, e.g. 46370 for a tenth.
#
# The single-process clean runs with --memory-rows 20000000 (one part, the reference the Dask
# output equals); `single-clean-parts` times the default 4 M-row parts, whose trip numbering
# differs (parts are hashed), once more.
set -euo pipefail
NET=${1:?network dir}
IN=${2:?T-Drive folder}
W=${3:?work dir}
STAGES=${4:-single dask dataset compare}
DATASET_TRIPS=${DATASET_TRIPS:-}
R=.venv/bin/roadpred
P=(.venv/bin/python benchmarks/peak.py --log "$W/stages.jsonl")
MATCH=(--delta-m 3000 --max-speed-kmh 150)
mkdir -p "$W/single" "$W/dask"
# the UBODT is cached in NETWORK_DIR; build it first so neither run pays for it
.venv/bin/python -c "
from roadpred.matching import ubodt_cached; from roadpred.network import network_load
ubodt_cached(network_load('$NET'), delta_m=3000, cache_dir='$NET')"

if [[ $STAGES == *single* ]]; then
  S=$W/single
  "${P[@]}" single-import -- $R gps import "$IN" -o "$S/trips.parquet"
  "${P[@]}" single-clean -- $R gps clean "$S/trips.parquet" -o "$S/clean.parquet" \
    --bbox tdrive --memory-rows 20000000
  "${P[@]}" single-clean-parts -- $R gps clean "$S/trips.parquet" -o "$S/clean_parts.parquet" \
    --bbox tdrive
  "${P[@]}" single-match -- $R match "$NET" "$S/clean.parquet" -o "$S/matched.parquet" "${MATCH[@]}"
fi
if [[ $STAGES == *dask* ]]; then
  D=$W/dask
  "${P[@]}" dask-import -- $R gps import "$IN" -o "$D/trips.parquet" --dask local:2
  "${P[@]}" dask-clean -- $R gps clean "$D/trips.parquet" -o "$D/clean.parquet" \
    --bbox tdrive --dask local:2
  "${P[@]}" dask-match -- $R match "$NET" "$D/clean.parquet" -o "$D/matched.parquet" \
    "${MATCH[@]}" --dask local:2
fi
if [[ $STAGES == *dataset* ]]; then
  M=$W/single/matched.parquet
  if [[ -n $DATASET_TRIPS ]]; then
    M=$W/matched_part.parquet
    .venv/bin/python -c "
import pyarrow.compute as pc, pyarrow.parquet as pq
t = pq.read_table('$W/single/matched.parquet')
pq.write_table(t.filter(pc.less(t['trip_id'], $DATASET_TRIPS)), '$M')"
  fi
  "${P[@]}" single-dataset -- $R dataset build "$M" --network "$NET" \
    -o "$W/single/data" --split trip
  "${P[@]}" dask-dataset -- $R dataset build "$M" --network "$NET" \
    -o "$W/dask/data" --split trip --dask local:2
fi
if [[ $STAGES == *compare* ]]; then
  {
    for f in trips clean matched; do
      echo -n "$f: "
      .venv/bin/python benchmarks/same_parquet.py "$W/single/$f.parquet" "$W/dask/$f.parquet" || true
    done
    .venv/bin/python -c "
import numpy as np
from roadpred.dataset import dataset_load
a, b = dataset_load('$W/single/data'), dataset_load('$W/dask/data')
keys = ('segments', 'start', 'split', 'trip', 'piece')
same = all(np.array_equal(getattr(a, k), getattr(b, k)) for k in keys)
print('dataset:', 'same' if same else 'different', len(a), 'windows', a.manifest['sizes'])"
  } | tee "$W/compare.txt"
fi
