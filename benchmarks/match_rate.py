"""Match a range of trips of a cleaned file and print the CPU seconds of every chunk of trips.

The matcher's cost per trip changes along a job (the shared route rows fill up, issue 13), so
one total hides where the time goes; this prints, per chunk of trips the core runs at once
(4,096), the CPU seconds of the whole process (every thread; load does not inflate them), and
at the end the route counters and the total.

Run: ``.venv/bin/python benchmarks/match_rate.py NETWORK CLEAN.parquet --trips 0:40000
[-o OUT.parquet] [--fmm-exact] [matching options as KEY=VALUE ...]``
"""

from __future__ import annotations

import argparse
import json
import time

import pyarrow.compute as pc
import pyarrow.parquet as pq

from roadpred.matching import MatchConfig, match_trips
from roadpred.network import network_load


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("network")
    ap.add_argument("clean")
    ap.add_argument("--trips", default="0:10000", help="trip_id range A:B (B excluded)")
    ap.add_argument("-o", "--out", default="")
    ap.add_argument("--fmm-exact", action="store_true")
    ap.add_argument("set", nargs="*", help="MatchConfig fields as KEY=VALUE")
    a = ap.parse_args()
    lo, hi = (int(v) for v in a.trips.split(":"))
    t0 = time.process_time()
    tab = pq.read_table(a.clean, filters=[("trip_id", ">=", lo), ("trip_id", "<", hi)])
    tab = tab.filter(pc.and_(pc.greater_equal(tab["trip_id"], lo), pc.less(tab["trip_id"], hi)))
    net = network_load(a.network)
    kw: dict[str, object] = {"delta_m": 3000.0, "max_speed_kmh": 150.0, "fmm_exact": a.fmm_exact}
    for s in a.set:
        k, v = s.split("=", 1)
        kw[k] = type(getattr(MatchConfig(), k))(v)
    cfg = MatchConfig(**kw)  # type: ignore[arg-type]
    print(f"read {tab.num_rows:,} fixes in {time.process_time() - t0:.1f} CPU-s", flush=True)
    last = [0, time.process_time(), time.perf_counter()]

    def progress(done: int, total: int) -> None:
        cpu, wall = time.process_time(), time.perf_counter()
        n = done - last[0]
        print(
            f"trips {last[0]:>7,}-{done:>7,}: {cpu - last[1]:6.2f} CPU-s "
            f"({n / max(cpu - last[1], 1e-9):6.0f} trips/CPU-s), {wall - last[2]:6.1f} s wall",
            flush=True,
        )
        last[:] = [done, cpu, wall]

    c0 = time.process_time()
    res = match_trips(net, tab.to_pandas(), cfg, cache_dir=a.network, progress=progress)
    cpu = time.process_time() - c0
    rec = {"trips": len(res.trip_ids), "match_cpu_s": round(cpu, 2), "routes": res.routes}
    print(json.dumps(rec))
    if a.out:
        res.to_parquet(a.out)


if __name__ == "__main__":
    main()
