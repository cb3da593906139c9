"""Run a command; print its wall time, CPU time and the peak memory of its whole process tree.

``/usr/bin/time -v`` reports the largest single process, which misses Dask's worker processes;
this samples the summed RSS of the command and all its descendants every 0.2 s.

Run: ``.venv/bin/python benchmarks/peak.py LABEL [--log FILE.jsonl] -- COMMAND ...``
"""

from __future__ import annotations

import argparse
import contextlib
import json
import resource
import subprocess
import time
from pathlib import Path

import psutil


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("label")
    ap.add_argument("--log", default="")
    ap.add_argument("command", nargs=argparse.REMAINDER)
    a = ap.parse_args()
    cmd = a.command[1:] if a.command[:1] == ["--"] else a.command
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd)
    root = psutil.Process(proc.pid)
    peak = peak_one = 0
    while proc.poll() is None:
        try:
            procs = [root, *root.children(recursive=True)]
            rss = []
            for p in procs:
                with contextlib.suppress(psutil.Error):
                    rss.append(p.memory_info().rss)
            peak = max(peak, sum(rss))
            peak_one = max(peak_one, max(rss, default=0))
        except psutil.Error:
            pass
        time.sleep(0.2)
    wall = time.perf_counter() - t0
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    rec = {
        "label": a.label,
        "rc": proc.returncode,
        "wall_s": round(wall, 1),
        "cpu_s": round(ru.ru_utime + ru.ru_stime, 1),
        "peak_tree_rss_mib": round(peak / 2**20),
        "peak_process_rss_mib": round(peak_one / 2**20),
        "load_avg_1m_end": round(psutil.getloadavg()[0], 1),
        "command": " ".join(cmd),
    }
    print(json.dumps(rec), flush=True)
    if a.log:
        with Path(a.log).open("a") as f:
            f.write(json.dumps(rec) + "\n")
    raise SystemExit(proc.returncode)


if __name__ == "__main__":
    main()
