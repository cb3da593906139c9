"""Cost of one new fix for the online matcher (``OnlineTrace.push`` of one fix, the Python
front included): p50/p99 over simulated vehicles on the built-in network, under the matcher
defaults (issue 14's transition terms) and ``--fmm-exact``.

Runs against whatever ``roadpred`` the interpreter imports, so a before/after is the same
script under two checkouts' interpreters, in the same session:

    .venv/bin/python benchmarks/bench_online.py
    (cd ../main && .venv/bin/python ../wt-X/benchmarks/bench_online.py)
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--vehicles", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=3, help="passes over the fleet's fixes")
    args = ap.parse_args()

    from roadpred.matching import MatchConfig, ubodt_cached
    from roadpred.network import default_network
    from roadpred.online import OnlineConfig, OnlineMatcher
    from roadpred.simulate import SimConfig, simulate_fleet

    net = default_network()
    sim = simulate_fleet(net, SimConfig(vehicles=args.vehicles, hours=0.5, interval_s=10.0, seed=1))
    trips = sim.trips.dropna(subset=["lon", "lat"])
    groups = [g for _, g in trips.groupby("trip_id", sort=True)]
    out: dict[str, object] = {"loadavg_1m": os.getloadavg()[0], "fixes": len(trips)}
    for name, cfg in (("defaults", MatchConfig()), ("fmm_exact", MatchConfig(fmm_exact=True))):
        ub = ubodt_cached(net, delta_m=cfg.delta_m, cache_dir=None)
        om = OnlineMatcher(net, ub, config=cfg, online=OnlineConfig())
        lat: list[float] = []
        for _ in range(args.rounds):
            for g in groups:
                tr = om.trace()
                lon, la = g["lon"].to_numpy(), g["lat"].to_numpy()
                t = (g["t"] - g["t"].iloc[0]).dt.total_seconds().to_numpy()
                for i in range(len(g)):
                    t0 = time.perf_counter()
                    tr.push(lon[i : i + 1], la[i : i + 1], t[i : i + 1])
                    lat.append(time.perf_counter() - t0)
        a = np.array(lat) * 1e3
        out[name] = {
            "p50_ms": round(float(np.percentile(a, 50)), 4),
            "p99_ms": round(float(np.percentile(a, 99)), 4),
            "n": len(a),
        }
    out["loadavg_1m_end"] = os.getloadavg()[0]
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
