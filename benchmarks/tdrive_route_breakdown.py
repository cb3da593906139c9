"""Issue 11, fifth session: AMR before / after the next real fix (the route group's honesty check).

A matched path between two sparse fixes is the matcher's least-cost route between them, so a
feature that rewards least-cost routes (the successor model's ``route`` group) can find, on the
target positions *before* the next fix, the matcher's own interpolation rather than the driver's
choice. This script decodes the test split of a format-4 dataset greedily (and with ``--mbr``
also by MBR) with saved successor models (``tdrive_successor.py`` writes ``OUT/model.pt``) and
the order-2 chain (counted here, with the Filter), and splits each one's per-position accuracy
by whether the target segment lies before the next timed fix of its piece (the first fix after
the window's last input segment, from the matched file's ``cpath_index``, the way
:func:`roadpred.dataset.fix_track` finds the last one) or on / after it::

    R=runs/tdrive
    nice -n 10 .venv/bin/python benchmarks/tdrive_route_breakdown.py $R/data4_trip \\
        $R/matched.parquet $R/succ_trip_s0/model.pt $R/route_trip_s0/model.pt

The windows are cut again from the matched file with the dataset's own cutter and checked to be
the dataset's test windows, array for array, before anything is counted.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def target_before_next_fix(data: Any, matched: Path) -> Any:
    """``bool [N_test, L_out]``: target position ``t`` of test window ``i`` lies before the
    next timed fix of its piece (its segment holds no fix, nor does any segment between it and
    the last input one). A piece with no later fix counts as before. Checked: the positions
    found hold the test windows' targets."""
    import numpy as np

    from roadpred.dataset import FIX_FIELDS, _dense_ids, _read_cpaths, cut_runs

    cfg = data.config
    pieces = _read_cpaths(matched)
    if pieces.fixes is None:
        raise SystemExit(f"{matched}: no t / cpath_index columns (write it with `roadpred match`)")
    dense = _dense_ids(data.graph, pieces.values)
    n = len(dense)
    pos = np.arange(n, dtype=np.float64)
    # the cutter hands each window the row of its last input segment's last duplicate: put the
    # original position there, then read it back
    track = np.repeat(pos[:, None], len(FIX_FIELDS), axis=1)
    runs = cut_runs(dense, pieces.offsets, data.graph, l_in=cfg.l_in, l_out=cfg.l_out,
                    stride=cfg.stride, fix=track)  # fmt: skip
    if not (
        np.array_equal(runs.segments, data.segments)
        and np.array_equal(runs.start, data.start)
        and np.array_equal(runs.piece, data.piece)
    ):
        raise SystemExit("the windows cut again differ from the dataset's: another matched file?")
    assert runs.fix is not None  # cut with fix=track
    q_last = runs.fix[:, 0].astype(np.int64)
    # the last position of each run of consecutive duplicates (the cutter collapses them)
    piece_of = np.repeat(np.arange(len(pieces.offsets) - 1), np.diff(pieces.offsets))
    same = np.zeros(n, bool)
    same[:-1] = (dense[1:] == dense[:-1]) & (piece_of[1:] == piece_of[:-1])
    run_end = np.arange(n)
    for i in range(n - 2, -1, -1):  # a backward pass; n is ~0.5 M on the subset
        if same[i]:
            run_end[i] = run_end[i + 1]
    # global position of the next timed fix after q_last in the same piece (n: none)
    fx = pieces.fixes
    ok = np.isfinite(fx.t)
    n_fix = np.diff(fx.offsets)
    pf = np.repeat(np.arange(len(n_fix)), n_fix)[ok]
    gpos = np.sort(pieces.offsets[:-1][pf] + fx.pos[ok])
    j = np.searchsorted(gpos, q_last, side="right")
    nxt = np.where(j < len(gpos), gpos[np.minimum(j, len(gpos) - 1)], n)
    piece_end = pieces.offsets[1:][piece_of[q_last]]
    nxt = np.where(nxt < piece_end, nxt, n)
    before = np.zeros((len(q_last), cfg.l_out), bool)
    seg = np.zeros((len(q_last), cfg.l_out), np.int64)
    cur = q_last
    for t in range(cfg.l_out):
        start = cur + 1
        seg[:, t] = dense[start]
        end = run_end[start]
        before[:, t] = end < nxt
        cur = end
    # the targets read back from the positions must be the windows' targets
    test = data.split == 2
    if not np.array_equal(seg[test], data.part("test")[1]):
        raise SystemExit("the target positions found do not hold the test windows' targets")
    return before[test]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("matched", type=Path)
    ap.add_argument("models", type=Path, nargs="+", help="model.pt files of tdrive_successor.py")
    ap.add_argument("--mbr", action="store_true", help="also decode the models by MBR")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("-o", "--out", type=Path, help="write the table as JSON here")
    args = ap.parse_args()

    import numpy as np
    import torch

    torch.set_num_threads(args.threads)
    from roadpred.dataset import dataset_load, rows_in
    from roadpred.metrics import adjacent_in
    from roadpred.models.base import ModelConfig, build_model
    from roadpred.models.markov import MarkovChain

    d = dataset_load(args.data)
    before = target_before_next_fix(d, args.matched)
    src, tgt = d.part("train")
    te = d.split == 2
    ts, tt = d.part("test")
    novel = ~rows_in(ts, src) & ~adjacent_in(ts, tt, src, tgt)
    fix, veh, tim = d.fix[te], d.vehicle[te], d.time[te]
    preds: dict[str, Any] = {}
    mc = MarkovChain(
        ModelConfig(markov_order=2).resolved(n_segments=d.n_segments, l_in=d.l_in, l_out=d.l_out)
    )
    mc.fit(src, tgt)
    preds["markov2 greedy"] = mc.predict_fast(ts, l_out=d.l_out, beam=1, graph=d.graph)[0]
    for path in args.models:
        saved = torch.load(path, weights_only=True)
        model = build_model(ModelConfig(**saved["model_config"]), d.graph)
        model.load_state_dict(saved["state"])
        for dec in ("greedy", "mbr") if args.mbr else ("greedy",):
            preds[f"{path.parent.name} {dec}"] = model.predict_fast(  # type: ignore[operator]
                ts, l_out=d.l_out, decoder=dec, vehicle=veh, time=tim, fix=fix
            )[0]
    out: dict[str, Any] = {
        "test_windows": len(ts),
        "target_positions_before_next_fix_pct": round(100.0 * float(before.mean()), 2),
        "before_next_fix_pct_by_step": np.round(100.0 * before.mean(axis=0), 2).tolist(),
        "rows": {},
    }
    for name, pred in preds.items():
        hit = pred == tt
        row: dict[str, Any] = {}
        for part, sel in (("all", np.ones(len(ts), bool)), ("novel", novel)):
            h, b = hit[sel], before[sel]
            row[part] = {
                "amr": round(100.0 * float(h.mean()), 2),
                "before_next_fix": round(100.0 * float(h[b].mean()), 2),
                "at_or_after_next_fix": round(100.0 * float(h[~b].mean()), 2),
                "n_before": int(b.sum()),
                "n_after": int((~b).sum()),
            }
        out["rows"][name] = row
        print(f"{name:32s} {json.dumps(row)}", flush=True)
    text = json.dumps(out, indent=1)
    if args.out:
        args.out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
