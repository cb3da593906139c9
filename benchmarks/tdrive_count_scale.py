"""Issue 11 check: does the train / test mismatch of the successor model's count tables matter?

Training windows see out-of-fold tables built from (K-1)/K of the training trips, test windows the
table of all of them, so test-time counts are ~K/(K-1) times larger. This decodes a saved model
(``tdrive_successor.py``'s ``OUT/model.pt``) greedily with every test-time count multiplied by each
scale (1.0 = as shipped; 0.8 matches 5 folds) and prints AMR, seen and novel::

    .venv/bin/python benchmarks/tdrive_count_scale.py runs/tdrive/data_trip \\
        runs/tdrive/succ_trip_s0/model.pt --scales 1.0,0.8,0.65

The scale is applied by wrapping ``NgramCounts.lookup_flat`` for this process only (a check of
an idea, not a model option: it moved AMR by less than the seed spread, docs/results.md).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("model", type=Path)
    ap.add_argument("--scales", default="1.0,0.8")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    from roadpred.dataset import dataset_load, rows_in
    from roadpred.features import NgramCounts
    from roadpred.metrics import adjacent_in, context_breakdown, sequence_metrics
    from roadpred.models.base import ModelConfig, build_model

    d = dataset_load(args.data)
    src, tgt = d.part("train")
    ts, tt = d.part("test")
    seen, adj = rows_in(ts, src), adjacent_in(ts, tt, src, tgt)
    saved = torch.load(args.model, weights_only=True)
    model = build_model(ModelConfig(**saved["model_config"]), d.graph)
    model.load_state_dict(saved["state"])
    orig = NgramCounts.lookup_flat
    for s in (float(x) for x in args.scales.split(",")):

        def scaled(self: NgramCounts, *a: Any, _s: float = s, **k: Any) -> Any:
            return tuple(o * _s for o in orig(self, *a, **k))

        NgramCounts.lookup_flat = scaled  # type: ignore[method-assign]
        t0 = time.perf_counter()
        pred, top = model.predict_fast(ts, l_out=d.l_out, decoder="greedy")  # type: ignore[operator]
        m = sequence_metrics(pred, tt, src=ts, graph=d.graph, topk_first=top)
        bc = context_breakdown(pred, tt, seen, adj)
        print(
            f"scale {s}: AMR {m['amr']:.2f}  seen {bc['seen']['amr']:.2f}  "
            f"novel {bc['unseen_novel']['amr']:.2f}  ({time.perf_counter() - t0:.0f} s)",
            flush=True,
        )
    NgramCounts.lookup_flat = orig  # type: ignore[method-assign]


if __name__ == "__main__":
    main()
