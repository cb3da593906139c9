"""GPS benchmark: import throughput (points/s) and peak memory of the T-Drive reader on the real
subset and on a generated T-Drive-like folder, against a naive baseline in the same run
(``pandas.read_csv`` per file, concatenated), plus the cleaning throughput.

Run: ``.venv/bin/python benchmarks/bench_gps.py [--files 3000] [--points-per-file 1500]``
(writes a Markdown table to stdout). Each measurement runs in a fresh subprocess so that its
peak RSS is its own; an ``idle`` child (imports only) gives the floor.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
TDRIVE = SHARED / "tdrive_beijing_taxi_1hour_subset" / "taxi_log_2008_by_id_subset.tar.gz"

CHILD = r"""
import json, resource, sys, time
from pathlib import Path
import pandas as pd, pyarrow
from roadpred.cleaning import CleanConfig, gps_clean
from roadpred.readers import ImportConfig, gps_import
what, arg, out = sys.argv[1:4]
t = time.perf_counter()
points = 0
if what == "import":
    points = gps_import(arg, out, config=ImportConfig(format="tdrive")).points
elif what == "baseline":
    # naive: one pandas.read_csv per file, everything concatenated in memory
    frames = [pd.read_csv(p, header=None, names=["id", "time", "lon", "lat"],
                          parse_dates=["time"]) for p in sorted(Path(arg).glob("*.txt"))]
    df = pd.concat(frames, ignore_index=True)
    df.to_parquet(out)
    points = len(df)
elif what == "clean":
    rep = gps_clean(arg, out, config=CleanConfig(bbox="tdrive"))
    points = rep.counts["input_points"]
dt = time.perf_counter() - t
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps({"seconds": dt, "points": points, "peak_rss_mib": rss}))
"""


def child(what: str, arg: str = "", out: str = "") -> dict[str, float]:
    r = subprocess.run(
        [sys.executable, "-c", CHILD, what, arg, out], capture_output=True, text=True, check=True
    )
    return json.loads(r.stdout.strip().splitlines()[-1])  # type: ignore[no-any-return]


def make_tdrive_folder(folder: Path, files: int, per_file: int, seed: int = 0) -> int:
    """Write ``files`` per-taxi text files of ``per_file`` fixes in the T-Drive format."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    t0 = np.datetime64("2008-02-02T13:30:00", "s")
    total = 0
    for taxi in range(1, files + 1):
        n = int(rng.integers(per_file // 2, per_file * 3 // 2 + 1))
        t = t0 + np.cumsum(rng.integers(60, 300, size=n)).astype("timedelta64[s]")
        lon = 116.4 + np.cumsum(rng.normal(0, 0.002, size=n))
        lat = 39.9 + np.cumsum(rng.normal(0, 0.002, size=n))
        ts = np.datetime_as_string(t, unit="s")
        lines = [
            f"{taxi},{s[:10]} {s[11:]},{x:.5f},{y:.5f}"
            for s, x, y in zip(ts, lon, lat, strict=True)
        ]
        (folder / f"{taxi}.txt").write_text("\n".join(lines) + "\n")
        total += n
    return total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--files", type=int, default=3000)
    ap.add_argument("--points-per-file", type=int, default=1500)
    args = ap.parse_args()
    rows: list[tuple[str, str, dict[str, float]]] = []
    idle = child("idle")
    with tempfile.TemporaryDirectory(prefix="bench_gps_") as tmp:
        d = Path(tmp)
        if TDRIVE.exists():
            rows.append(
                (
                    "T-Drive subset (.tar.gz, 8,643 files)",
                    "roadpred import",
                    child("import", str(TDRIVE), str(d / "sub.parquet")),
                )
            )
            rows.append(
                (
                    "T-Drive subset",
                    "roadpred clean (bbox tdrive)",
                    child("clean", str(d / "sub.parquet"), str(d / "sub_clean.parquet")),
                )
            )
        t = time.perf_counter()
        n = make_tdrive_folder(d / "big", args.files, args.points_per_file)
        print(
            f"generated {n:,} points in {args.files:,} files in {time.perf_counter() - t:.1f} s",
            file=sys.stderr,
        )
        big = f"generated ({args.files:,} files, {n / 1e6:.1f} M points)"
        rows.append(
            (
                big,
                "baseline: pandas.read_csv per file",
                child("baseline", str(d / "big"), str(d / "base.parquet")),
            )
        )
        rows.append(
            (big, "roadpred import", child("import", str(d / "big"), str(d / "big.parquet")))
        )
        rows.append(
            (
                big,
                "roadpred clean (bbox tdrive)",
                child("clean", str(d / "big.parquet"), str(d / "big_clean.parquet")),
            )
        )
        half = f"generated ({args.files // 4:,} files)"
        make_tdrive_folder(d / "quarter", args.files // 4, args.points_per_file)
        rows.append(
            (half, "roadpred import", child("import", str(d / "quarter"), str(d / "q.parquet")))
        )
    print(f"idle child (imports only): peak RSS {idle['peak_rss_mib']:.0f} MiB\n")
    print("| input | step | points | seconds | points/s | peak RSS (MiB) |")
    print("|---|---|---:|---:|---:|---:|")
    base = {r[0]: r[2] for r in rows if r[1].startswith("baseline")}
    for inp, step, m in rows:
        ratio = ""
        if step == "roadpred import" and inp in base:
            ratio = f" ({base[inp]['seconds'] / m['seconds']:.1f}x baseline)"
        print(
            f"| {inp} | {step} | {int(m['points']):,} | {m['seconds']:.2f} | "
            f"{m['points'] / m['seconds']:,.0f}{ratio} | {m['peak_rss_mib']:.0f} |"
        )


if __name__ == "__main__":
    main()
