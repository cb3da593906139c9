"""The 50-track workload of issue 13: each Kubicka track on its full city cut-out, one by one,
network build + save + load + matching (default MatchConfig, UBODT cache in the network
directory, as ``roadpred network build`` then ``roadpred match`` would do), total time and disk.

    python -m benchmarks.bench_kubicka_workload --tracks 0-49 --mode auto --out /tmp/bench/kub
    python -m benchmarks.bench_kubicka_workload --tracks 0-49 --mode table --out /tmp/bench/kub-t

One JSON line per track, then a total line. ``--mode table`` forces the precomputed table for
every track (the behaviour before on-demand rows) for a same-run comparison.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import shutil
import time
from pathlib import Path

import numpy as np
import pandas as pd

from benchmarks.bench_match_accuracy import KUBICKA, kubicka_network
from roadpred.matching import MatchConfig, match_trips
from roadpred.network import network_load


def _read(path: Path, dtype: type) -> np.ndarray:
    """A tab-separated Kubicka file as an array (pandas' C parser: 10x the line-split loop)."""
    return pd.read_csv(path, sep="\t", header=None, dtype=dtype).to_numpy()


def _disk(p: Path) -> int:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())


def one(tid: str, out: Path, cfg: MatchConfig) -> dict[str, object]:
    t0 = time.perf_counter()
    d = KUBICKA / tid
    nodes = _read(d / f"{tid}.nodes.gz", np.float64)
    arcs = _read(d / f"{tid}.arcs.gz", np.int64)
    track = _read(d / f"{tid}.track.gz", np.float64)
    _, net = kubicka_network(nodes, arcs[:, 0], arcs[:, 1], tid)
    net_dir = out / tid
    net.save(net_dir)
    t_build = time.perf_counter() - t0
    t1 = time.perf_counter()
    net = network_load(net_dir)
    trips = pd.DataFrame({"trip_id": 0, "lon": track[:, 0], "lat": track[:, 1], "t": track[:, 2]})
    res = match_trips(net, trips, cfg, cache_dir=net_dir)
    t_match = time.perf_counter() - t1
    s = res.summary()
    u = s["ubodt"]
    return {
        "track": tid,
        "segments": net.n_segments,
        "nodes": net.n_nodes,
        "points": s["points"],
        "matched": s["matched"],
        "mode": u["mode"],
        "reason": u["reason"],
        "ubodt_sources": u["sources"],
        "ubodt_rows": u["rows"],
        "network_s": round(t_build, 2),
        "match_s": round(t_match, 2),
        "ubodt_s": round(u["seconds"], 2),
        "disk_mb": round(_disk(net_dir) / 2**20, 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tracks", default="0-49")
    ap.add_argument("--mode", default="auto", choices=["auto", "table", "on_demand"])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    lo, hi = (int(x) for x in a.tracks.split("-"))
    shutil.rmtree(a.out, ignore_errors=True)
    a.out.mkdir(parents=True)
    cfg = dataclasses.replace(MatchConfig(), ubodt_mode=a.mode, threads=a.threads)
    t0 = time.perf_counter()
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    rows = []
    for i in range(lo, hi + 1):
        rows.append(one(f"{i:08d}", a.out, cfg))
        print(json.dumps(rows[-1]), flush=True)
    total = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime
    modes = pd.Series([r["mode"] for r in rows]).value_counts().to_dict()
    print(
        json.dumps(
            {
                "total_s": round(total, 1),
                "total_cpu_s": round(cpu, 1),
                "disk_gb": round(_disk(a.out) / 1e9, 3),
                "network_s": round(sum(float(r["network_s"]) for r in rows), 1),  # type: ignore[arg-type]
                "match_s": round(sum(float(r["match_s"]) for r in rows), 1),  # type: ignore[arg-type]
                "modes": modes,
                "points": sum(int(r["points"]) for r in rows),  # type: ignore[call-overload]
                "matched": sum(int(r["matched"]) for r in rows),  # type: ignore[call-overload]
            }
        )
    )


if __name__ == "__main__":
    main()
