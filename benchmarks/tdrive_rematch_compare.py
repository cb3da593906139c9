"""Issue 14: what a re-match changes in the T-Drive windows of issue 11, and whether an AMR change
is in the data or in the metric.

Compares two matches of the same trips (``matched.parquet``) and the datasets built from them
with the same flags (``roadpred dataset build ... --split trip --fixes``), and decodes each
dataset's test split with the models trained on it::

    R=/work/scratch-pred6/tdrive
    nice -n 10 .venv/bin/python benchmarks/tdrive_rematch_compare.py \\
        --ref-matched $R/matched.parquet --ref-data $R/data4_trip \\
        --ref-model $R/succ_trip_s0/model.pt --new-matched $R/matched_p.parquet \\
        --new-data $R/data4p_trip --new-model $R/succp_trip_s0/model.pt -o $R/compare.json

(``--ref-model`` / ``--new-model`` may be repeated, paired in order: one seed each;
``--new-split-like-ref`` scores the new data on the reference's trip split, for models trained
with ``tdrive_successor.py --split-like``, see :func:`split_like`.) It reports
the pieces and trips whose ``cpath`` changed, windows per split, the seen / adjacent / novel
shares of the test inputs, how many trips changed split, and how many **test windows are
identical in both datasets** (same trip, same 8 input and 4 target segments). Each model (the
order-2 chain fitted here on each dataset's training windows, greedy; each successor model,
greedy and MBR) is scored on all test windows, on the shared ones and on the rest: on the shared
windows input and target are the same, so a change there comes from the training data (the
model), and a change on the rest from the test windows themselves (what is measured).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt


def _trip_ids(matched: Path) -> npt.NDArray[np.int64]:
    """The external trip id of each dataset trip code (the dataset's own factorisation)."""
    import pandas as pd
    import pyarrow.parquet as pq

    raw = pq.read_table(matched, columns=["trip_id"]).column("trip_id").to_numpy()
    _, ids = pd.factorize(raw, use_na_sentinel=False)
    return np.asarray(ids, np.int64)


def split_like(d: Any, ref_data: Path) -> int:
    """Give each window of dataset ``d`` the split of its trip in the dataset at ``ref_data``
    (another build from a match of the same trips); a trip without windows there keeps its own.
    Returns how many of ``d``'s trips changed split.

    ``--split trip`` shuffles the trips *that have windows* and cuts by window counts, so a
    re-match that gives a few trips windows (or takes them away) reshuffles every trip: this
    puts both builds on the same test trips. Both datasets' trip codes index the same
    ``trip_id`` column (checked on their input files)."""
    from roadpred.dataset import dataset_load

    ref = dataset_load(ref_data)
    if not np.array_equal(
        _trip_ids(Path(d.manifest["input"])), _trip_ids(Path(ref.manifest["input"]))
    ):
        raise SystemExit(f"{ref_data} was built from other trips than {d.manifest['input']}")
    code = np.full(int(max(d.trip.max(), ref.trip.max())) + 1, -1, np.int64)
    code[ref.trip] = ref.split
    own = np.full(len(code), -1, np.int64)
    own[d.trip] = d.split
    new = code[d.trip]
    split = np.where(new >= 0, new, d.split).astype(np.uint8)
    moved = int(((code >= 0) & (own >= 0) & (code != own)).sum())
    d.split = split
    return moved


def _cpath_change(ref: Path, new: Path) -> dict[str, Any]:
    import pyarrow.parquet as pq

    cols = ["trip_id", "piece", "cpath"]
    a = pq.read_table(ref, columns=cols).to_pandas()
    b = pq.read_table(new, columns=cols).to_pandas()
    key_a = list(zip(a.trip_id, a.piece, strict=True))
    key_b = list(zip(b.trip_id, b.piece, strict=True))
    if key_a != key_b:
        raise SystemExit(f"{ref} and {new} hold different (trip_id, piece) rows; not comparable")
    changed = [not np.array_equal(x, y) for x, y in zip(a.cpath, b.cpath, strict=True)]
    trips_changed = len({t for t, c in zip(a.trip_id, changed, strict=True) if c})
    by_trip_a: dict[int, set[int]] = {}
    by_trip_b: dict[int, set[int]] = {}
    for t, p in zip(a.trip_id, a.cpath, strict=True):
        by_trip_a.setdefault(int(t), set()).update(p.tolist())
    for t, p in zip(b.trip_id, b.cpath, strict=True):
        by_trip_b.setdefault(int(t), set()).update(p.tolist())
    n_seg_a = int(sum(len(p) for p in a.cpath))
    n_seg_b = int(sum(len(p) for p in b.cpath))
    lost = sum(
        int(sum(s not in by_trip_b[int(t)] for s in p.tolist()))
        for t, p in zip(a.trip_id, a.cpath, strict=True)
    )
    return {
        "pieces": len(a),
        "pieces_changed": int(sum(changed)),
        "trips": len(by_trip_a),
        "trips_changed": trips_changed,
        "cpath_segments_ref": n_seg_a,
        "cpath_segments_new": n_seg_b,
        "ref_segments_not_in_new_path_of_trip": lost,
    }


def _keys(trip_ext: npt.NDArray[np.int64], rows: npt.NDArray[np.int64]) -> list[bytes]:
    both = np.ascontiguousarray(np.concatenate([trip_ext[:, None], rows], axis=1), np.int64)
    return [r.tobytes() for r in both]


def _amr(ok: npt.NDArray[np.bool_], sel: npt.NDArray[np.bool_]) -> float | None:
    return round(100.0 * float(ok[sel].mean()), 2) if sel.any() else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for side in ("ref", "new"):
        ap.add_argument(f"--{side}-matched", type=Path, required=True)
        ap.add_argument(f"--{side}-data", type=Path, required=True)
        ap.add_argument(f"--{side}-model", type=Path, action="append", default=[])
    ap.add_argument(
        "--new-split-like-ref", action="store_true",
        help="score the new data on the reference's trip split (split_like; the models must have "
        "been trained so: tdrive_successor.py --split-like)",
    )  # fmt: skip
    ap.add_argument("--decoders", default="greedy,mbr")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("-o", "--out", type=Path, required=True)
    args = ap.parse_args()
    if len(args.ref_model) != len(args.new_model):
        ap.error("give as many --ref-model as --new-model (paired in order, one seed each)")

    import torch

    torch.set_num_threads(args.threads)
    from roadpred.dataset import SPLITS, dataset_load, rows_in
    from roadpred.metrics import adjacent_in
    from roadpred.models.base import ModelConfig, build_model
    from roadpred.models.markov import MarkovChain

    out: dict[str, Any] = {"args": {k: str(v) for k, v in vars(args).items()}}
    out["load_before"] = os.getloadavg()
    out["cpath"] = _cpath_change(args.ref_matched, args.new_matched)
    print(json.dumps(out["cpath"]), flush=True)
    sides: dict[str, dict[str, Any]] = {}
    for side in ("ref", "new"):
        d = dataset_load(getattr(args, f"{side}_data"))
        if side == "new" and args.new_split_like_ref:
            out["trips_moved_to_ref_split"] = split_like(d, args.ref_data)
        ext = _trip_ids(getattr(args, f"{side}_matched"))
        src, tgt = d.part("train")
        ts, tt = d.part("test")
        te = d.split == SPLITS.index("test")
        seen = rows_in(ts, src)
        adjacent = adjacent_in(ts, tt, src, tgt)
        trip_split = {int(t): int(s) for t, s in zip(ext[d.trip], d.split, strict=True)}
        sides[side] = dict(
            d=d, src=src, tgt=tgt, ts=ts, tt=tt, te=te, seen=seen, novel=~seen & ~adjacent,
            keys=_keys(ext[d.trip[te]], np.concatenate([ts, tt], axis=1)), trip_split=trip_split,
        )  # fmt: skip
        n = len(ts)
        out[side] = {
            "pieces": d.manifest.get("stats", {}).get("n_pieces"),
            "windows": d.manifest.get("stats", {}).get("n_windows"),
            "sizes": d.sizes(),
            "test_seen_pct": round(100.0 * float(seen.mean()), 2),
            "test_adjacent_pct": round(100.0 * float((~seen & adjacent).mean()), 2),
            "test_novel_pct": round(100.0 * float((~seen & ~adjacent).mean()), 2),
            "test_windows": n,
        }
        print(side, json.dumps(out[side]), flush=True)
    ref, new = sides["ref"], sides["new"]
    common = set(ref["trip_split"]) & set(new["trip_split"])
    out["trips_in_both"] = len(common)
    out["trips_changed_split"] = sum(ref["trip_split"][t] != new["trip_split"][t] for t in common)
    for side, other in (("ref", new), ("new", ref)):
        other_keys = set(other["keys"])
        sides[side]["shared"] = np.fromiter(
            (k in other_keys for k in sides[side]["keys"]), bool, len(sides[side]["keys"])
        )
        sh = sides[side]["shared"]
        out[side]["test_shared"] = int(sh.sum())
        out[side]["test_shared_pct"] = round(100.0 * float(sh.mean()), 2)
        out[side]["shared_seen_pct"] = round(100.0 * float(sides[side]["seen"][sh].mean()), 2)
        out[side]["rest_seen_pct"] = round(100.0 * float(sides[side]["seen"][~sh].mean()), 2)
        out[side]["shared_novel_pct"] = round(100.0 * float(sides[side]["novel"][sh].mean()), 2)
        out[side]["rest_novel_pct"] = round(100.0 * float(sides[side]["novel"][~sh].mean()), 2)
    print("shared", out["ref"]["test_shared"], out["new"]["test_shared"], flush=True)

    rows: list[dict[str, Any]] = []

    def score(side: str, name: str, pred: npt.NDArray[np.int64]) -> None:
        s = sides[side]
        ok = pred == s["tt"]  # [N, L_out]
        sh, nov = s["shared"], s["novel"]
        row = {
            "data": side, "model": name, "amr": _amr(ok, np.ones(len(ok), bool)),
            "shared": _amr(ok, sh), "rest": _amr(ok, ~sh),
            "novel": _amr(ok, nov), "shared_novel": _amr(ok, sh & nov),
            "rest_novel": _amr(ok, ~sh & nov),
        }  # fmt: skip
        rows.append(row)
        print(json.dumps(row), flush=True)

    for side in ("ref", "new"):
        s = sides[side]
        d = s["d"]
        mc = MarkovChain(
            ModelConfig(markov_order=2).resolved(
                n_segments=d.n_segments, l_in=d.l_in, l_out=d.l_out
            )
        )
        mc.fit(s["src"], s["tgt"])
        pred, _ = mc.predict_fast(s["ts"], l_out=d.l_out, beam=1, graph=d.graph)
        score(side, "markov2 greedy", pred)
        te = s["te"]
        for i, path in enumerate(getattr(args, f"{side}_model")):
            saved = torch.load(path, weights_only=True)
            cfg = ModelConfig(**saved["model_config"])
            model = build_model(cfg, d.graph)
            model.load_state_dict(saved["state"])
            for dec in args.decoders.split(","):
                t0 = time.perf_counter()
                pred, _ = model.predict_fast(  # type: ignore[operator]
                    s["ts"], l_out=d.l_out, decoder=dec,
                    vehicle=d.vehicle[te], time=d.time[te], fix=d.fix[te],
                )  # fmt: skip
                score(side, f"successor {dec} #{i} ({path.parent.name})", pred)
                print(f"  {time.perf_counter() - t0:.0f} s", flush=True)
    out["rows"] = rows
    out["load_after"] = os.getloadavg()
    args.out.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
