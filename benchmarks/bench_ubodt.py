"""UBODT size, build time and load time per delta on one network directory.

Runs against whichever ``roadpred`` is importable, so the old layout can be measured by the same
script (``PYTHONPATH=<copy of an older python/ with its _core.abi3.so>``)::

    roadpred network build ../shared/data/beijing_sparsetaxi_mapmatching_groundtruth/derived_lonlat/edges.csv.gz \
        --id edge_id --source src_node_id --target dst_node_id -o /tmp/bench/beijing
    python benchmarks/bench_ubodt.py /tmp/bench/beijing --deltas 3000,5000,8000 --threads 2

Load time is measured twice: right after the build (file in the page cache) and, where allowed,
after dropping the file from the page cache with ``posix_fadvise(DONTNEED)`` (cold).
"""

from __future__ import annotations

import argparse
import json
import os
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


def run(net_dir: Path, deltas: list[float], threads: int) -> list[dict[str, object]]:
    net = network_load(net_dir)
    rows = []
    with tempfile.TemporaryDirectory(dir=net_dir) as tmp:
        for delta in deltas:
            f = Path(tmp) / f"u-{delta:g}.bin"
            t0 = time.perf_counter()
            if hasattr(_core.Ubodt, "build_file"):  # mapped layout: built straight into the file
                ub = _core.Ubodt.build_file(
                    net.core, f, delta=delta, fingerprint=net.fingerprint, threads=threads
                )
            else:
                ub = _core.Ubodt.build(
                    net.core, delta=delta, fingerprint=net.fingerprint, threads=threads
                )
                ub.save(f)
            build_s = time.perf_counter() - t0
            n_rows = ub.n_rows
            del ub
            t0 = time.perf_counter()
            back = _core.Ubodt.load(net.core, f, fingerprint=net.fingerprint, delta=delta)
            warm_s = time.perf_counter() - t0
            del back
            _drop_cache(f)
            t0 = time.perf_counter()
            back = _core.Ubodt.load(net.core, f, fingerprint=net.fingerprint, delta=delta)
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
    a = ap.parse_args()
    run(a.network, [float(d) for d in a.deltas.split(",")], a.threads)


if __name__ == "__main__":
    main()
