"""Issue 11, fourth session: AMR by the vehicle's recent speed (the windows' real fixes).

Decodes the test split of a format-4 dataset greedily with saved successor models
(``tdrive_successor.py`` writes ``OUT/model.pt``) and the order-2 chain (counted here, with the
Filter), and breaks each one's AMR down by the speed between the window's last two fixes
(``fix_dist / fix_dt``, :data:`roadpred.dataset.FIX_FIELDS`); first it prints the quantiles of
the fix columns over all windows::

    R=runs/tdrive
    nice -n 10 .venv/bin/python benchmarks/tdrive_speed_breakdown.py $R/data_trip \\
        $R/succ_trip_s0/model.pt $R/speed_trip_s0/model.pt
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

BUCKETS = ((0.0, 2.0), (2.0, 5.0), (5.0, 10.0), (10.0, float("inf")))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("models", type=Path, nargs="+", help="model.pt files of tdrive_successor.py")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()

    import numpy as np
    import torch

    torch.set_num_threads(args.threads)
    from roadpred.dataset import dataset_load
    from roadpred.models.base import ModelConfig, build_model
    from roadpred.models.markov import MarkovChain

    d = dataset_load(args.data)
    dt_all, dist_all, ahead_all = d.fix[:, 1], d.fix[:, 2], d.fix[:, 3]
    ok = np.isfinite(dist_all) & (np.nan_to_num(dt_all) > 0)
    v_all = dist_all[ok] / dt_all[ok]
    q = (5, 25, 50, 75, 95)
    quant: dict[str, object] = {"windows": len(d), "speed_known_pct": 100.0 * float(ok.mean())}
    for name, x in (
        ("fix_dt_s", dt_all[ok]),
        ("fix_dist_m", dist_all[ok]),
        ("speed_m_s", v_all),
        ("fix_ahead_m", ahead_all[np.isfinite(ahead_all)]),
    ):
        quant[name] = dict(zip(q, np.round(np.percentile(x, q), 1).tolist(), strict=True))
    quant["speed_above_40_pct"] = 100.0 * float((v_all > 40).mean())
    quant["speed_below_0_pct"] = 100.0 * float((v_all < 0).mean())
    print(json.dumps({"fix_quantiles": quant}, indent=1), flush=True)
    src, tgt = d.part("train")
    te = d.split == 2
    ts, tt = d.part("test")
    fix, veh, tim = d.fix[te], d.vehicle[te], d.time[te]
    known = np.isfinite(fix[:, 2]) & (np.nan_to_num(fix[:, 1]) > 0)
    speed = np.where(known, np.nan_to_num(fix[:, 2]) / np.where(known, fix[:, 1], 1.0), np.nan)
    cells = {"unknown": ~known}
    for lo, hi in BUCKETS:
        cells[f"{lo:g}-{hi:g} m/s"] = known & (speed >= lo) & (speed < hi)

    preds = {}
    mc = MarkovChain(
        ModelConfig(markov_order=2).resolved(n_segments=d.n_segments, l_in=d.l_in, l_out=d.l_out)
    )
    mc.fit(src, tgt)
    preds["markov2 greedy"] = mc.predict_fast(ts, l_out=d.l_out, beam=1, graph=d.graph)[0]
    for path in args.models:
        saved = torch.load(path, weights_only=True)
        cfg = ModelConfig(**saved["model_config"])
        model = build_model(cfg, d.graph)
        model.load_state_dict(saved["state"])
        preds[f"{path.parent.name} greedy"] = model.predict_fast(  # type: ignore[operator]
            ts, l_out=d.l_out, decoder="greedy", vehicle=veh, time=tim, fix=fix
        )[0]
    out: dict[str, dict[str, float | int]] = {}
    for name, pred in preds.items():
        hit = (pred == tt).mean(axis=1) * 100.0
        out[name] = {"all": round(float(hit.mean()), 2)}
        out[name].update({c: round(float(hit[m].mean()), 2) for c, m in cells.items() if m.any()})
    out["n_windows"] = {"all": len(ts), **{c: int(m.sum()) for c, m in cells.items()}}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
