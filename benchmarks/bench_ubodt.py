"""UBODT size, build time and load time per delta on one network directory.

Runs against whichever ``roadpred`` is importable, so the old layout can be measured by the same
script (``PYTHONPATH=<copy of an older python/ with its _core.abi3.so>``)::

    roadpred network build \
        ../shared/data/beijing_sparsetaxi_mapmatching_groundtruth/derived_lonlat/edges.csv.gz \
        --id edge_id --source src_node_id --target dst_node_id -o /tmp/bench/beijing
    python benchmarks/bench_ubodt.py /tmp/bench/beijing --deltas 3000,5000,8000 --threads 2

``--grid N`` measures a synthetic network instead: a jittered square grid of two-way 100 m
streets with about ``N`` directed segments (issue 13's 200k-segment target at delta 3 km;
``--grid-step-m 50`` for a street density like central Moscow's)::

    python benchmarks/bench_ubodt.py /tmp/bench/grid200k --grid 200000 --deltas 3000 --threads 2

Load time is measured twice: right after the build (file in the page cache) and, where allowed,
after dropping the file from the page cache with ``posix_fadvise(DONTNEED)`` (cold).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import tempfile
import time
from pathlib import Path

from roadpred import _core
from roadpred.network import network_load


def _drop_cache(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)


def grid_network(n_segments: int, out: Path, step_m: float = 100.0) -> None:
    """Save a jittered grid of two-way ``step_m`` streets with about ``n_segments`` segments."""
    import numpy as np

    from roadpred.network import NetworkConfig, network_from_arrays

    side = round((n_segments / 4) ** 0.5) + 1
    rng = np.random.default_rng(0)
    pos = np.stack([np.tile(np.arange(side), side), np.repeat(np.arange(side), side)], 1) * step_m
    pos = pos + rng.uniform(-0.2 * step_m, 0.2 * step_m, pos.shape)
    src, dst = [], []
    for a in range(side * side):
        for b in ([a + 1] if a % side + 1 < side else []) + (
            [a + side] if a // side + 1 < side else []
        ):
            src += [a, b]
            dst += [b, a]
    u, v = np.array(src), np.array(dst)
    coords = np.stack([pos[u], pos[v]], 1).reshape(-1, 2)
    net = network_from_arrays(
        edge_id=np.arange(len(u)),
        u=u,
        v=v,
        geom_offsets=np.arange(0, 2 * len(u) + 1, 2),
        coords=coords,
        planar=True,
        config=NetworkConfig(keep_largest_scc=False),
        source=f"grid {side}x{side}, {step_m:g} m",
    )
    net.save(out)


def _cpu_s() -> float:
    """CPU seconds of this process, all threads (user + system): a figure a loaded machine
    does not inflate the way it inflates wall time."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def run(net_dir: Path, deltas: list[float], threads: int) -> list[dict[str, object]]:
    net = network_load(net_dir)
    print(f"network: {net.n_segments} segments, {net.n_nodes} nodes", flush=True)
    rows: list[dict[str, object]] = []
    new = hasattr(_core.Ubodt, "build_file")
    dkw = "delta_m" if new else "delta"
    with tempfile.TemporaryDirectory(dir=net_dir) as tmp:
        for delta in deltas:
            f = Path(tmp) / f"u-{delta:g}.bin"
            t0, c0 = time.perf_counter(), _cpu_s()
            if hasattr(_core.Ubodt, "build_file"):  # mapped layout: built straight into the file
                ub = _core.Ubodt.build_file(
                    net.core, f, delta_m=delta, fingerprint=net.fingerprint, threads=threads
                )
            else:  # version 1 (read, not mapped), whose binding spelled the bound `delta`
                kw = {dkw: delta}
                ub = _core.Ubodt.build(net.core, fingerprint=net.fingerprint, threads=threads, **kw)
                ub.save(f)
            build_s, build_cpu_s = time.perf_counter() - t0, _cpu_s() - c0
            n_rows = ub.n_rows
            del ub
            t0 = time.perf_counter()
            back = _core.Ubodt.load(net.core, f, fingerprint=net.fingerprint, **{dkw: delta})
            warm_s = time.perf_counter() - t0
            del back
            _drop_cache(f)
            t0 = time.perf_counter()
            back = _core.Ubodt.load(net.core, f, fingerprint=net.fingerprint, **{dkw: delta})
            cold_s = time.perf_counter() - t0
            del back
            size = f.stat().st_size
            rows.append(
                {
                    "delta_m": delta,
                    "rows": n_rows,
                    "file_mb": round(size / 2**20, 1),
                    "bytes_per_row": round(size / max(n_rows, 1), 2),
                    "build_s": round(build_s, 2),
                    "build_cpu_s": round(build_cpu_s, 2),
                    "load_warm_s": round(warm_s, 4),
                    "load_cold_s": round(cold_s, 4),
                }
            )
            print(json.dumps(rows[-1]), flush=True)
            f.unlink()
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("network", type=Path)
    ap.add_argument("--deltas", default="3000,5000,8000")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--grid", type=int, default=0, help="Build a synthetic grid of N segments.")
    ap.add_argument("--grid-step-m", type=float, default=100.0, help="Block size of --grid.")
    a = ap.parse_args()
    if a.grid:
        grid_network(a.grid, a.network, a.grid_step_m)
    run(a.network, [float(d) for d in a.deltas.split(",")], a.threads)


if __name__ == "__main__":
    main()
