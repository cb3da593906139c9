"""Map-matching speed and accuracy: roadpred's Rust FMM against PyPI ``fastmm`` (an FMM fork).

Both engines get the same network, the same traces and the same parameters (FMM's defaults:
k=8, r=300 m, gps_error=50 m, delta=3000 m, reverse_tolerance=0). The traces are made here:
shortest routes of 1-3 km between random intersections, sampled every 50 m along the geometry
with 10 m Gaussian noise per axis (seeded), ground truth kept. Each engine runs in its own
subprocess so that its peak memory is its own.

Reported per engine and thread count: UBODT build time, matching points/s, route precision and
recall (segments of the matched ``cpath`` vs the true route, micro-averaged over traces), peak
RSS and peak RSS above the baseline (process after loading the arrays, before the engine).

Usage::

    python benchmarks/bench_match.py --network stockholm --traces 2000
    python benchmarks/bench_match.py --network helsinki --traces 2000
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
STOCKHOLM = SHARED / "fmm_example_data" / "stockholm_web_demo_epsg3006" / "edges.shp"
PARAMS = {
    "k": 8,
    "radius_m": 300.0,
    "gps_error_m": 50.0,
    "delta_m": 3000.0,
    "reverse_tolerance_m": 0.0,
}


def rss_mb() -> float:
    """Current resident set size (MB) from /proc."""
    return int(Path("/proc/self/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def peak_rss_mb() -> float:
    """Peak RSS of this process image (VmHWM; ``ru_maxrss`` would carry the parent's across
    fork + exec)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


# ------------------------------------------------------------------------------ data


def load_network(name: str) -> Any:
    from roadpred.network import NetworkConfig, TableConfig, default_network, network_from_table

    if name == "stockholm":
        return network_from_table(
            STOCKHOLM,
            table=TableConfig(planar=True, id="fid", source="u", target="v", all_classes=True),
            config=NetworkConfig(keep_largest_scc=False),
        )
    if name == "helsinki":
        return default_network()
    raise SystemExit(f"unknown network {name!r} (stockholm, helsinki)")


def make_traces(net: Any, n: int, seed: int) -> dict[str, np.ndarray]:
    """Noisy 50 m traces along shortest routes of 1-3 km between random intersections."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import dijkstra

    rng = np.random.default_rng(seed)
    u, v, length = net.u_idx.astype(np.int64), net.v_idx.astype(np.int64), net.length_m
    nn = net.n_nodes
    # The shortest edge of each (u, v) pair carries the node graph's weight.
    order = np.lexsort((length, v, u))
    first = np.ones(len(order), bool)
    first[1:] = (u[order][1:] != u[order][:-1]) | (v[order][1:] != v[order][:-1])
    best = order[first]
    edge_of = {(int(u[e]), int(v[e])): int(e) for e in best}
    g = sp.csr_matrix((np.maximum(length[best], 1e-6), (u[best], v[best])), shape=(nn, nn))
    xs, ys, ts, off, truth, toff = [], [], [], [0], [], [0]
    while len(off) <= n:
        s = int(rng.integers(nn))
        dist, pred = dijkstra(g, indices=s, limit=3000.0, return_predecessors=True)
        ok = np.flatnonzero((dist >= 1000) & np.isfinite(dist))
        if len(ok) == 0:
            continue
        t = int(rng.choice(ok))
        nodes = [t]
        while nodes[-1] != s:
            nodes.append(int(pred[nodes[-1]]))
        nodes.reverse()
        path = [edge_of[(a, b)] for a, b in itertools.pairwise(nodes)]
        pts = []
        for e in path:
            a, b = int(net.geom_offsets[e]), int(net.geom_offsets[e + 1])
            pts.append(net.xy[a:b] if not pts else net.xy[a + 1 : b])
        line = np.concatenate(pts)
        d = np.diff(line, axis=0)
        cum = np.concatenate([[0], np.cumsum(np.hypot(d[:, 0], d[:, 1]))])
        at = np.arange(0, cum[-1], 50.0)
        px = np.interp(at, cum, line[:, 0]) + rng.normal(0, 10, len(at))
        py = np.interp(at, cum, line[:, 1]) + rng.normal(0, 10, len(at))
        xs.append(px)
        ys.append(py)
        ts.append(at / 10.0)
        off.append(off[-1] + len(at))
        truth.extend(path)
        toff.append(len(truth))
    return {
        "x": np.concatenate(xs),
        "y": np.concatenate(ys),
        "t": np.concatenate(ts),
        "offsets": np.array(off, dtype=np.uint64),
        "truth": np.array(truth, dtype=np.int64),
        "truth_offsets": np.array(toff, dtype=np.int64),
        "edge_id": net.edge_id,
        "u": net.u,
        "v": net.v,
        "u_idx": net.u_idx,
        "v_idx": net.v_idx,
        "n_nodes": np.array(net.n_nodes),
        "length_m": net.length_m,
        "geom_offsets": net.geom_offsets,
        "xy": net.xy,
    }


# ------------------------------------------------------------------------------ engines


def run_roadpred(
    d: dict[str, np.ndarray],
    threads: int,
    repeat: int,
    *,
    defaults: bool = False,
    options: str = "",
) -> dict[str, Any]:
    """``defaults``: MatchConfig's default terms beyond FMM and fallback (engine
    ``roadpred-defaults``; the traces carry no road classes, so every segment gets the same
    speed, and no timestamps); otherwise FMM-exact (engine ``roadpred``)."""
    from roadpred import _core
    from roadpred.matching import MatchConfig, core_match_options

    pairs = (kv.split("=") for kv in filter(None, options.split(",")))
    over: dict[str, Any] = {
        k: bool(int(v)) if k == "k_roads" else int(v) if k in ("k", "sparse_k") else float(v)
        for k, v in pairs
    }
    exact = MatchConfig(
        fmm_exact=True, fallback_delta_m=0.0, reverse_tolerance_m=PARAMS["reverse_tolerance_m"]
    )
    cfg = MatchConfig(**over) if defaults else exact
    speeds = np.full(len(d["u_idx"]), 50 / 3.6) if defaults else None

    base = rss_mb()
    net = _core.Network(
        int(d["n_nodes"]), d["u_idx"], d["v_idx"], d["length_m"], d["geom_offsets"], d["xy"]
    )
    t0 = time.perf_counter()
    ub = _core.Ubodt.build(net, delta_m=PARAMS["delta_m"], fingerprint="bench", threads=threads)
    t_ubodt = time.perf_counter() - t0
    fixed = {n: PARAMS[n] for n in ("k", "radius_m", "gps_error_m") if n not in over}
    options = core_match_options(dataclasses.replace(cfg, **fixed, max_speed_kmh=0.0), None)
    options["road_speed_mps"] = speeds
    t_match = cpu_match = float("inf")
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        raw = _core.match_batch(
            net,
            ub,
            d["x"],
            d["y"],
            d["offsets"],
            options=options,
            route_cache_bytes=int(cfg.route_cache_mb * 2**20),
            threads=threads,
            chunk=4096,
        )
        t_match = min(t_match, time.perf_counter() - t0)
        cpu_match = min(cpu_match, time.process_time() - c0)
    n_traj = len(d["offsets"]) - 1
    paths: list[list[int]] = [[] for _ in range(n_traj)]
    co = raw["piece_cpath_offsets"]
    for i, trip in enumerate(raw["piece_trip"]):
        paths[int(trip)].extend(raw["cpath"][co[i] : co[i + 1]].tolist())
    return {
        "ubodt_s": t_ubodt,
        "ubodt_rows": ub.n_rows,
        "ubodt_mb": ub.memory_bytes / 2**20,
        "match_s": t_match,
        "match_cpu_s": cpu_match,
        "paths": paths,
        "base_mb": base,
    }


def run_fastmm(d: dict[str, np.ndarray], threads: int, cache: Path, repeat: int) -> dict[str, Any]:
    import fastmm

    base = rss_mb()
    net = fastmm.Network()
    go, xy = d["geom_offsets"], d["xy"]
    for i, (eid, a, b) in enumerate(zip(d["edge_id"], d["u"], d["v"], strict=True)):
        net.add_edge(
            int(eid),
            source=int(a),
            target=int(b),
            geom=[(float(p[0]), float(p[1])) for p in xy[go[i] : go[i + 1]]],
        )
    net.finalize()
    t0 = time.perf_counter()
    matcher = fastmm.FastMapMatch(
        net,
        fastmm.TransitionMode.SHORTEST,
        max_distance_between_candidates=PARAMS["delta_m"],
        cache_dir=str(cache),
    )
    t_ubodt = time.perf_counter() - t0
    dense = {int(e): i for i, e in enumerate(d["edge_id"])}
    off = d["offsets"]
    trajs = [
        fastmm.Trajectory.from_xy_tuples(
            list(
                zip(
                    d["x"][off[i] : off[i + 1]].tolist(),
                    d["y"][off[i] : off[i + 1]].tolist(),
                    strict=True,
                )
            )
        )
        for i in range(len(off) - 1)
    ]

    def one(tr: Any) -> list[int]:
        res = matcher.match(
            tr,
            max_candidates=PARAMS["k"],
            candidate_search_radius=PARAMS["radius_m"],
            gps_error=PARAMS["gps_error_m"],
            reverse_tolerance=PARAMS["reverse_tolerance_m"],
        )
        out: list[int] = []
        for sub in res.subtrajectories:
            if sub.error_code != fastmm.MatchErrorCode.SUCCESS:
                continue
            for seg in sub.segments:
                for e in seg.edges:
                    idx = dense[int(e.edge_id)]
                    if not out or out[-1] != idx:
                        out.append(idx)
        return out

    from concurrent.futures import ThreadPoolExecutor

    t_match = cpu_match = float("inf")
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        if threads == 1:
            paths = [one(tr) for tr in trajs]
        else:
            with ThreadPoolExecutor(threads) as ex:
                paths = list(ex.map(one, trajs, chunksize=16))
        t_match = min(t_match, time.perf_counter() - t0)
        cpu_match = min(cpu_match, time.process_time() - c0)
    return {
        "ubodt_s": t_ubodt,
        "match_s": t_match,
        "match_cpu_s": cpu_match,
        "paths": paths,
        "base_mb": base,
    }


def worker(args: argparse.Namespace) -> None:
    d = dict(np.load(args.data))
    if args.engine in ("roadpred", "roadpred-defaults"):
        r = run_roadpred(
            d, args.threads, args.repeat, defaults=args.engine != "roadpred", options=args.options
        )
    else:
        with tempfile.TemporaryDirectory() as cache:
            r = run_fastmm(d, args.threads, Path(cache), args.repeat)
    r["peak_mb"] = peak_rss_mb()
    Path(args.out).write_text(json.dumps(r))


# ------------------------------------------------------------------------------ driver


def score(paths: list[list[int]], d: dict[str, np.ndarray]) -> tuple[float, float]:
    """Micro-averaged route precision and recall over traces (segment sets)."""
    tp = n_m = n_t = 0
    to = d["truth_offsets"]
    for i, p in enumerate(paths):
        truth = set(d["truth"][to[i] : to[i + 1]].tolist())
        got = set(p)
        tp += len(truth & got)
        n_m += len(got)
        n_t += len(truth)
    return tp / max(n_m, 1), tp / max(n_t, 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--network", default="stockholm", help="stockholm or helsinki")
    ap.add_argument("--traces", type=int, default=2000)
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--engines", default="roadpred,fastmm")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=3, help="matching runs per engine (best kept)")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    ap.add_argument(
        "--options", default="", help="roadpred-defaults: MatchConfig overrides, opt=v,opt=v"
    )
    ap.add_argument("--_worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--engine", help=argparse.SUPPRESS)
    ap.add_argument("--data", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args._worker:
        args.threads = int(args.threads)
        worker(args)
        return

    net = load_network(args.network)
    t0 = time.perf_counter()
    d = make_traces(net, args.traces, args.seed)
    n_points = len(d["x"])
    print(
        f"{args.network}: {net.n_segments} segments, {net.n_nodes} nodes; {args.traces} traces, "
        f"{n_points} points (made in {time.perf_counter() - t0:.1f} s); params {PARAMS}",
        flush=True,
    )
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "data.npz"
        np.savez(data, **d)
        for threads in [int(x) for x in args.threads.split(",")]:
            for engine in args.engines.split(","):
                out = Path(tmp) / f"{engine}-{threads}.json"
                cmd = [sys.executable, __file__, "--_worker", "--engine", engine]
                cmd += ["--threads", str(threads), "--data", str(data), "--out", str(out)]
                cmd += ["--repeat", str(args.repeat), "--options", args.options]
                subprocess.run(cmd, check=True)
                r = json.loads(out.read_text())
                prec, rec = score(r.pop("paths"), d)
                row = {
                    "engine": engine,
                    "threads": threads,
                    "points_per_s": n_points / r["match_s"],
                    "points_per_cpu_s": n_points / r["match_cpu_s"],
                    "precision": prec,
                    "recall": rec,
                    **r,
                    "peak_above_base_mb": r["peak_mb"] - r["base_mb"],
                }
                rows.append(row)
                print(
                    json.dumps(
                        {k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()}
                    ),
                    flush=True,
                )
    print()
    print(f"load average at the end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(
        "| engine | threads | points/s (wall) | points per CPU-s | precision | recall "
        "| UBODT build s | peak RSS MB | peak above base MB |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['engine']} | {r['threads']} | {r['points_per_s']:,.0f} | "
            f"{r['points_per_cpu_s']:,.0f} | {r['precision']:.4f} | {r['recall']:.4f} | "
            f"{r['ubodt_s']:.2f} | {r['peak_mb']:.0f} | {r['peak_above_base_mb']:.0f} |"
        )
    by = {(r["engine"], r["threads"]): r for r in rows}
    for threads in sorted({r["threads"] for r in rows}):
        a, b = by.get(("roadpred", threads)), by.get(("fastmm", threads))
        n = by.get(("roadpred-defaults", threads))
        if a and n:
            print(
                f"threads={threads}: roadpred-defaults / FMM-exact roadpred = "
                f"{n['points_per_s'] / a['points_per_s']:.2f}x points/s (wall), "
                f"{n['points_per_cpu_s'] / a['points_per_cpu_s']:.2f}x per CPU-s"
            )
        if a and b:
            print(
                f"threads={threads}: speed ratio roadpred/fastmm = "
                f"{a['points_per_s'] / b['points_per_s']:.2f}x (wall), "
                f"{a['points_per_cpu_s'] / b['points_per_cpu_s']:.2f}x (per CPU-s); "
                f"UBODT build ratio fastmm/roadpred = {b['ubodt_s'] / a['ubodt_s']:.2f}x"
            )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
