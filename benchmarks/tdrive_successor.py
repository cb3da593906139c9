"""Issue 11: the successor-scoring model against the order-2 Markov chain on one T-Drive split.

Fits ``successor`` (out-of-fold counts by trip) and the order-2 chain on *all* training windows of
a dataset directory, decodes the whole test split (or ``--max-test``) with greedy, beam and MBR
decoding (the chain: candidate-restricted, i.e. with the Filter, greedy and beam), and writes
AMR / DE with the seen / adjacent / novel breakdown of ``roadpred evaluate`` to ``OUT/result.json``
(and the model to ``OUT/model.pt``)::

    R=runs/tdrive
    nice -n 10 .venv/bin/python benchmarks/tdrive_successor.py $R/data_trip --network $R/beijing \\
        -o $R/succ_trip_s0 --seed 0 --threads 1

``--groups counts,geom`` etc. gives the ablation rows; ``--groups +vehicle,smooth`` adds groups
to the default. The windows' vehicle and time (dataset format 2), their real fixes (format 4)
and their piece so far (format 5, ``dataset build --prefix``) are passed to the model (the
``vehicle`` / ``time`` / ``speed`` / ``prefix`` groups); ``result.json`` also records how many
test windows have a vehicle with training windows (``test_vehicle_in_train_pct``), how many
training windows have a speed from their fixes (``train_fix_speed_known_pct``) and how many
know the segment 32 back in their piece (``train_prefix_back32_known_pct``).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

DEFAULT_GROUPS = "counts,geom,road,fourier,context"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("--network", default="")
    ap.add_argument("-o", "--out", type=Path, required=True)
    ap.add_argument("--groups", default=DEFAULT_GROUPS, help="groups, or +groups to add")
    ap.add_argument("--vehicle-orders", type=int, default=2)
    ap.add_argument("--ahead-orders", type=int, default=3)
    ap.add_argument("--heads", type=int, default=1)
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--orders", type=int, default=6)
    ap.add_argument("--no-skipgrams", action="store_true")
    ap.add_argument("--hidden", type=int, default=64)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument(
        "--fold-by", choices=("trip", "window"), default="trip",
        help="the out-of-fold counts' folds: over trips (a training window never sees its own "
        "trip's counts: held-out trips) or over windows (it sees its trip's other windows, as a "
        "random split's test windows do: recall)",
    )  # fmt: skip
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--max-train", type=int, default=0)
    ap.add_argument("--max-test", type=int, default=0)
    ap.add_argument("--decoders", default="greedy,beam,mbr")
    ap.add_argument("--beam", type=int, default=8)
    ap.add_argument("--no-markov", action="store_true")
    ap.add_argument("--load", type=Path, help="decode a saved OUT/model.pt instead of fitting")
    ap.add_argument(
        "--split-like", type=Path,
        help="another build of the same trips: use its trip split "
        "(tdrive_rematch_compare.split_like)",
    )  # fmt: skip
    args = ap.parse_args()
    if args.groups.startswith("+"):
        args.groups = DEFAULT_GROUPS + "," + args.groups[1:]

    import numpy as np
    import torch

    torch.set_num_threads(args.threads)
    from roadpred.dataset import dataset_load, rows_in
    from roadpred.metrics import adjacent_in, context_breakdown, sequence_metrics
    from roadpred.models.base import ModelConfig, build_model
    from roadpred.models.markov import MarkovChain

    args.out.mkdir(parents=True, exist_ok=True)
    d = dataset_load(args.data)
    moved = None
    if args.split_like:
        from tdrive_rematch_compare import split_like

        moved = split_like(d, args.split_like)
        print(f"split of {args.split_like}: {moved} trips moved", flush=True)
    src, tgt = d.part("train")
    tr, te = d.split == 0, d.split == 2
    trips, veh, tim, fix, pre = d.trip[tr], d.vehicle[tr], d.time[tr], d.fix[tr], d.prefix[tr]
    if args.max_train:
        src, tgt, trips = src[: args.max_train], tgt[: args.max_train], trips[: args.max_train]
        veh, tim, fix = veh[: args.max_train], tim[: args.max_train], fix[: args.max_train]
        pre = pre[: args.max_train]
    ts, tt = d.part("test")
    tveh, ttim, tfix, tpre = d.vehicle[te], d.time[te], d.fix[te], d.prefix[te]
    if args.max_test:
        ts, tt = ts[: args.max_test], tt[: args.max_test]
        tveh, ttim, tfix = tveh[: args.max_test], ttim[: args.max_test], tfix[: args.max_test]
        tpre = tpre[: args.max_test]
    seen = rows_in(ts, src)
    adjacent = adjacent_in(ts, tt, src, tgt)
    # where the errors are (step 1, whose previous segment is the last input one for every
    # model): the junction's number of successors and whether the true next segment was ever
    # counted after the last two input segments (order 2) / the last one (order 1)
    from roadpred.features import NgramCounts

    c2 = NgramCounts.from_windows(np.concatenate([src, tgt], axis=1), d.n_segments, 2)
    g2, x2 = c2.lookup_flat(ts, np.arange(len(ts)), tt[:, 0])
    deg = d.graph.out_degree()[ts[:, -1]]
    cells = {
        "deg1": deg == 1,
        "deg2": deg == 2,
        "deg3+": deg >= 3,
        "true_o2_count0_ctx_seen": (g2[1] == 0) & (x2[1] > 0),
        "o2_ctx_unseen": x2[1] == 0,
        "true_o1_count0": g2[0] == 0,
    }
    novel = ~seen & ~adjacent

    def step1(pred: Any) -> dict[str, Any]:
        ok = pred[:, 0] == tt[:, 0]
        out: dict[str, Any] = {}
        for part, sel in (("all", np.ones(len(ts), bool)), ("novel", novel)):
            out[part] = {
                name: {
                    "n": int((sel & m).sum()),
                    "step1_acc": round(100.0 * float(ok[sel & m].mean()), 2)
                    if (sel & m).any()
                    else None,
                }
                for name, m in cells.items()
            }
        return out

    result: dict[str, Any] = {
        "data": str(args.data),
        "split_kind": d.config.split,
        "n_train": len(src),
        "n_test": len(ts),
        "trips_moved_by_split_like": moved,
        "test_vehicle_in_train_pct": round(
            100.0 * float(np.isin(tveh[tveh >= 0], veh).sum()) / max(len(tveh), 1), 2
        ),
        "train_time_known_pct": round(100.0 * float(np.isfinite(tim).mean()), 2),
        # a recent speed from the real fixes (dataset format 4; the `speed` group)
        "train_fix_speed_known_pct": round(
            100.0 * float((np.isfinite(fix[:, 2]) & (np.nan_to_num(fix[:, 1]) > 0)).mean()), 2
        ),
        # the piece so far (dataset format 5 with --prefix; the `prefix` group)
        "train_prefix_back32_known_pct": round(100.0 * float(np.isfinite(pre[:, 2]).mean()), 2),
        "args": {k: str(v) for k, v in vars(args).items()},
        "load_before": os.getloadavg(),
        "rows": [],
    }

    def report(name: str, pred: Any, top: Any, seconds: float, extra: dict[str, Any]) -> None:
        m = sequence_metrics(pred, tt, src=ts, graph=d.graph, topk_first=top)
        row = {
            "model": name,
            "amr": m["amr"],
            "de": m["de"],
            "per_position_accuracy": m["per_position_accuracy"],
            "connected_pct": m["connected_pct"],
            "by_context": context_breakdown(pred, tt, seen, adjacent),
            "step1_by_cell": step1(pred),
            # P(step t right | steps 1..t-1 right): flat if the errors do not compound beyond
            # the divergence itself (no exposure bias to remove)
            "conditional_step_acc": [
                round(100.0 * float((pred[:, t] == tt[:, t])[pre].mean()), 2)
                for t in range(tt.shape[1])
                for pre in [(pred[:, :t] == tt[:, :t]).all(axis=1)]
            ],
            "decode_seconds": round(seconds, 2),
            "windows_per_s": round(len(ts) / max(seconds, 1e-9), 1),
            **extra,
        }
        result["rows"].append(row)
        bc = row["by_context"]
        print(
            f"{name:28s} AMR {row['amr']:.2f}  DE {row['de']:.2f}  seen {bc['seen']['amr']:.2f}  "
            f"unseen {bc['unseen']['amr']:.2f}  adj {bc['unseen_adjacent']['amr']}  "
            f"novel {bc['unseen_novel']['amr']:.2f}  {row['windows_per_s']:.0f} win/s",
            flush=True,
        )
        (args.out / "result.json").write_text(json.dumps(result, indent=1))

    torch.manual_seed(args.seed)
    cfg = ModelConfig(
        kind="successor",
        succ_network=args.network,
        succ_groups=args.groups,
        succ_epochs=args.epochs,
        succ_orders=args.orders,
        succ_skipgrams=not args.no_skipgrams,
        succ_hidden=args.hidden,
        succ_lr=args.lr,
        succ_batch=args.batch,
        succ_folds=args.folds,
        succ_beam=args.beam,
        succ_vehicle_orders=args.vehicle_orders,
        succ_ahead_orders=args.ahead_orders,
        succ_heads=args.heads,
    ).resolved(n_segments=d.n_segments, l_in=d.l_in, l_out=d.l_out)
    model = build_model(cfg, d.graph)
    t0 = time.perf_counter()
    if args.load:
        saved = torch.load(args.load, weights_only=True)
        model.load_state_dict(saved["state"])
        fit_s = float(saved.get("fit_seconds", float("nan")))
    else:
        groups = trips if args.fold_by == "trip" else np.arange(len(src))
        model.fit(  # type: ignore[operator]
            src, tgt, groups, vehicle=veh, time=tim, fix=fix, prefix=pre,
            log=lambda s: print(s, flush=True),
        )  # fmt: skip
        fit_s = time.perf_counter() - t0
        torch.save(
            {"model_config": cfg.__dict__, "state": model.state_dict(), "fit_seconds": fit_s},
            args.out / "model.pt",
        )
    result["successor_fit_seconds"] = round(fit_s, 1)
    print(f"fit {fit_s:.0f} s", flush=True)
    for dec in args.decoders.split(","):
        t0 = time.perf_counter()
        pred, top = model.predict_fast(  # type: ignore[operator]
            ts, l_out=d.l_out, decoder=dec, vehicle=tveh, time=ttim, fix=tfix, prefix=tpre
        )
        report(f"successor {dec}", pred, top, time.perf_counter() - t0, {"fit_s": fit_s})

    if not args.no_markov:
        mc = MarkovChain(
            ModelConfig(markov_order=2).resolved(
                n_segments=d.n_segments, l_in=d.l_in, l_out=d.l_out
            )
        )
        t0 = time.perf_counter()
        mc.fit(src, tgt)
        mfit = time.perf_counter() - t0
        for w in (1, args.beam):
            t0 = time.perf_counter()
            pred, top = mc.predict_fast(ts, l_out=d.l_out, beam=w, graph=d.graph)
            report(
                f"markov2 {'greedy' if w == 1 else f'beam{w}'}",
                pred,
                top,
                time.perf_counter() - t0,
                {"fit_s": mfit},
            )
    result["load_after"] = os.getloadavg()
    (args.out / "result.json").write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
