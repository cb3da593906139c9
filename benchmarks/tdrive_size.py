"""Write a T-Drive-sized input on a road network: ~10k taxis x a week of fixes, T-Drive format.

The full T-Drive release has 10,357 per-taxi text files (``id,YYYY-mm-dd HH:MM:SS,lon,lat``,
Beijing time), about 15 M fixes over 2008-02-02 .. 02-08 (an average interval of ~177 s).
Simulating 72,499 taxi-days with ``roadpred simulate`` would take hours here (~0.8 s per
vehicle-day on Beijing), so this script simulates a *pool* of vehicle-days once
(:func:`roadpred.simulate.simulate_fleet`: routed trips, GPS noise, outliers, dropouts,
duplicates) and lays every taxi-day out as one pool vehicle-day, drawn at random, shifted to that
day with a random start and given fresh GPS noise. Routes repeat across taxis (the pool size
says how often); the number of fixes per taxi and their spacing are T-Drive's: its fixes are
177 s but only ~623 m apart on average (Yuan et al.; Beijing taxis are slow), while the simulated
vehicles drive at free-flow speed, so the default is a fix every 60 s (~650 m) over 5.2-hour
shifts (~207 fixes per taxi-day, 1,450 per taxi-week).

Run::

    .venv/bin/python benchmarks/tdrive_size.py NETWORK_DIR -o FOLDER [--taxis 10357]
        [--days 7] [--pool 300] [--hours 15] [--seed 0]

and then time the pipeline with ``benchmarks/tdrive_size.sh`` (see docs/benchmarks.md).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

from roadpred.network import network_load
from roadpred.simulate import SimConfig, simulate_fleet


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("network", type=Path)
    ap.add_argument("-o", "--out", type=Path, required=True)
    ap.add_argument("--taxis", type=int, default=10_357)
    ap.add_argument("--days", type=int, default=7)
    ap.add_argument("--pool", type=int, default=300, help="simulated vehicle-days to draw from")
    ap.add_argument("--hours", type=float, default=5.2, help="shift length of a taxi-day")
    ap.add_argument("--interval-s", type=float, default=60.0)
    ap.add_argument("--noise-m", type=float, default=10.0, help="fresh GPS noise per copy (m)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()

    t0 = time.perf_counter()
    net = network_load(a.network)
    sim = simulate_fleet(
        net,
        SimConfig(
            vehicles=a.pool,
            hours=a.hours,
            interval_s=a.interval_s,
            seed=a.seed,
            start="2008-02-02T06:00:00+08:00",
            start_spread_min=0.0,
            n_zones=40,
            zone_radius_m=500.0,
            zone_share=0.6,
        ),
    ).trips
    t_sim = time.perf_counter() - t0
    day0 = pd.Timestamp("2008-02-02T06:00:00+08:00").value // 1_000_000
    sim = sim.sort_values(["vehicle_id", "t"], kind="stable")
    codes, _ = pd.factorize(sim["vehicle_id"])
    t_ms0 = pd.to_datetime(sim["t"], utc=True).to_numpy("datetime64[ms]").astype(np.int64)
    t_rel = t_ms0 - day0  # ms into the shift
    lon0, lat0 = sim["lon"].to_numpy(), sim["lat"].to_numpy()
    sizes = np.bincount(codes)
    starts = np.r_[0, np.cumsum(sizes)[:-1]]

    rng = np.random.default_rng(a.seed + 1)
    n_days = a.taxis * a.days
    pick = rng.integers(0, len(sizes), n_days)  # taxi-day k = (taxi k // days, day k % days)
    shift_ms = (np.arange(n_days) % a.days) * 86_400_000 + rng.integers(0, 3 * 3_600_000, n_days)
    reps = sizes[pick]
    row = np.repeat(starts[pick] - np.r_[0, np.cumsum(reps)[:-1]], reps) + np.arange(reps.sum())
    day_of_row = np.repeat(np.arange(n_days), reps)
    t_ms = day0 + shift_ms[day_of_row] + t_rel[row]
    deg = a.noise_m / 111_320.0
    lat = lat0[row] + rng.normal(0.0, deg, len(row))
    lon = lon0[row] + rng.normal(0.0, deg / np.cos(np.radians(39.9)), len(row))
    taxi = day_of_row // a.days + 1

    local = pa.array((t_ms + 8 * 3_600_000) // 1000, pa.timestamp("s"))  # Beijing time, naive
    lat_nl = pc.binary_join_element_wise(  # the last field ends the line
        pc.cast(pa.array(np.round(lat, 5)), pa.string()), pa.scalar(""), "\n"
    )
    line = pc.binary_join_element_wise(
        pc.cast(pa.array(taxi), pa.string()),
        pc.strftime(local, format="%Y-%m-%d %H:%M:%S"),
        pc.cast(pa.array(np.round(lon, 5)), pa.string()),
        lat_nl,
        ",",
    )
    line = line.cast(pa.large_string())
    offsets = np.frombuffer(line.buffers()[1], dtype=np.int64)[: len(line) + 1]
    data = memoryview(line.buffers()[2])
    per_taxi = np.bincount(taxi, minlength=a.taxis + 1)[1:]
    bounds = np.r_[0, np.cumsum(per_taxi)]
    a.out.mkdir(parents=True, exist_ok=True)
    for i in range(a.taxis):
        b0, b1 = offsets[bounds[i]], offsets[bounds[i + 1]]
        (a.out / f"{i + 1}.txt").write_bytes(data[b0:b1])
    info = {
        "taxis": a.taxis,
        "days": a.days,
        "fixes": len(row),
        "pool_vehicle_days": len(sizes),
        "pool_fixes": len(sim),
        "simulate_s": round(t_sim, 1),
        "total_s": round(time.perf_counter() - t0, 1),
        "network": str(a.network),
    }
    (a.out.parent / f"{a.out.name}.info.json").write_text(json.dumps(info, indent=2) + "\n")
    print(json.dumps(info))


if __name__ == "__main__":
    main()
