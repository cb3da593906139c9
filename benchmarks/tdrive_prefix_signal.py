"""How much the trip so far says about the next segment (the seventh session, ``prefix`` group).

On the test windows of a dataset built with ``dataset build --prefix``, at step 1 of every
window whose last input segment has two or more successors, pick the successor whose heading is
closest to a bearing and count how often that is the true next segment: the bearing of the
input (its first segment's start to its last segment's end, the ``geom`` group's overall
bearing), of the piece so far (its first segment's start, the ``prefix`` group's long bearing),
of the segments 16 / 32 back, and the straightest turn. Where the input's and the piece's
bearings pick different successors, which of the two is right::

    nice -n 10 .venv/bin/python benchmarks/tdrive_prefix_signal.py $R/data5_trip \\
        --network $R/beijing
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("--network", type=Path, required=True)
    args = ap.parse_args()

    from roadpred.candidates import candidate_table
    from roadpred.dataset import dataset_load
    from roadpred.features import segment_attributes
    from roadpred.metrics import adjacent_in
    from roadpred.network import network_load

    d = dataset_load(args.data)
    if not np.isfinite(d.prefix[:, 0]).any():
        raise SystemExit(f"{args.data}: no prefix columns; build it with `dataset build --prefix`")
    a = segment_attributes(network_load(args.network), d.graph)
    cand_table, deg = candidate_table(d.graph)
    src, tgt = d.part("test")
    pre = d.prefix[d.split == 2]
    tr_src, tr_tgt = d.part("train")
    from roadpred.dataset import rows_in

    seen = rows_in(src, tr_src)
    novel = ~seen & ~adjacent_in(src, tgt, tr_src, tr_tgt)
    prev = src[:, -1]
    junction = deg[prev] >= 2
    cand = cand_table[prev][:, : int(deg.max())]
    ok = cand >= 0
    pe = a.end[prev]

    def best_by(anchor_xy: np.ndarray, known: np.ndarray) -> np.ndarray:
        """The successor closest in heading to the bearing anchor -> pe (-1: anchor unknown)."""
        dv = pe - anchor_xy
        bearing = np.arctan2(dv[:, 1], dv[:, 0])
        diff = np.abs(np.angle(np.exp(1j * (a.head[np.maximum(cand, 0)] - bearing[:, None]))))
        diff[~ok] = np.inf
        pick = cand[np.arange(len(cand)), diff.argmin(axis=1)]
        return np.where(known & (np.hypot(dv[:, 0], dv[:, 1]) >= 1.0), pick, -1)

    everywhere = np.ones(len(src), bool)
    picks = {"input bearing (geom)": best_by(a.start[src[:, 0]], everywhere)}
    for i, name in ((0, "piece bearing (prefix)"), (1, "16 back"), (2, "32 back")):
        known = np.isfinite(pre[:, i])
        seg = np.where(known, pre[:, i], 0).astype(np.int64)
        picks[name] = best_by(a.start[seg], known)
    turn = np.abs(
        np.angle(np.exp(1j * (a.head_in[np.maximum(cand, 0)] - a.head_out[prev][:, None])))
    )
    turn[~ok] = np.inf
    picks["straightest turn"] = cand[np.arange(len(cand)), turn.argmin(axis=1)]
    truth = tgt[:, 0]
    out: dict[str, object] = {
        "junction_windows": int(junction.sum()),
        "novel": int((junction & novel).sum()),
    }
    for name, p in picks.items():
        for part, sel in (("all", junction), ("novel", junction & novel)):
            s = sel & (p >= 0)
            out[f"{name} / {part}"] = {
                "n": int(s.sum()),
                "acc_pct": round(100 * float((p[s] == truth[s]).mean()), 2),
            }
    g, q = picks["input bearing (geom)"], picks["piece bearing (prefix)"]
    differ = junction & (g >= 0) & (q >= 0) & (g != q)
    out["input and piece bearings differ"] = {
        "n": int(differ.sum()),
        "input right_pct": round(100 * float((g[differ] == truth[differ]).mean()), 2),
        "piece right_pct": round(100 * float((q[differ] == truth[differ]).mean()), 2),
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
