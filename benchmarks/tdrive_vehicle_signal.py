"""How much the vehicle's own history says about the next segment (the ninth session, issue 11).

No model: on the test windows of a dataset, at every output position (the true segments before
it as the context, as ``conditional_step_acc`` does) whose previous segment has two or more
successors, compare the fleet's order-2 back-off counts (the chain's scores, every training
window) with the counts of the window's **own vehicle** in the training windows (on the trip
split these are its *other* trips; on the vehicle split there are none). The vehicle's pick
backs off like the chain: the most frequent successor after the same last two segments in its
training windows, else after the last one, else the successor it drove most often anywhere
("visited"); a tie at the top, or nothing counted, is no pick. Reported: how many junctions
have a vehicle pick at each level (coverage), how often it is right, and the same where the
fleet's order-2 pick is wrong or tied at the top — where a vehicle signal would have to help::

    nice -n 10 .venv/bin/python benchmarks/tdrive_vehicle_signal.py $R/data5_trip
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import numpy.typing as npt

LEVELS = ("last two", "last one", "visited")


def top_pick(
    score: npt.NDArray[np.float64], cand: npt.NDArray[np.int64], valid: npt.NDArray[np.bool_]
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
    """Per row the candidate of the highest score (-1 if none is finite) and whether the top
    is tied (two candidates within 1e-9 of the best)."""
    s = np.where(valid, score, -np.inf)
    best = s.argmax(axis=1)
    top = s[np.arange(len(s)), best]
    with np.errstate(invalid="ignore"):  # -inf - -inf in rows without a finite score
        tied = (np.abs(s - top[:, None]) <= 1e-9).sum(axis=1) >= 2
    pick = np.where(np.isfinite(top), cand[np.arange(len(s)), best], -1)
    return pick, tied & np.isfinite(top)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path)
    ap.add_argument(
        "--backoff", type=float, default=None, help="the chain's alpha (default: ModelConfig's)"
    )
    args = ap.parse_args()

    from roadpred.candidates import candidate_table
    from roadpred.dataset import dataset_load
    from roadpred.features import NgramCounts
    from roadpred.models.base import ModelConfig

    alpha = args.backoff if args.backoff is not None else ModelConfig().markov_backoff
    d = dataset_load(args.data)
    tr_src, tr_tgt = d.part("train")
    te_src, te_tgt = d.part("test")
    tr = np.concatenate([tr_src, tr_tgt], axis=1)
    te = np.concatenate([te_src, te_tgt], axis=1)
    tr_v = d.vehicle[d.split == 0]
    te_v = d.vehicle[d.split == 2]
    n_seg = d.n_segments
    fleet = NgramCounts.from_windows(tr, n_seg, 2)
    mine = NgramCounts.from_windows(tr, n_seg, 2, key=tr_v)
    # how often each vehicle's training windows hold each segment (key vehicle * S + segment)
    known_v = tr_v >= 0
    visit_key, visit_count = np.unique(
        np.repeat(tr_v[known_v], tr.shape[1]) * n_seg + tr[known_v].ravel(), return_counts=True
    )
    has_history = np.isin(te_v, np.unique(tr_v[known_v])) & (te_v >= 0)
    cand_table, deg = candidate_table(d.graph)
    width = int(deg.max())
    out: dict[str, object] = {
        "data": str(args.data),
        "test_windows": len(te),
        "test_windows_vehicle_in_train_pct": round(100 * float(has_history.mean()), 2),
        "vehicles_in_train": len(np.unique(tr_v[known_v])),
        "vehicle_distinct_segments_in_train": len(visit_key),
        "chain_backoff": alpha,
    }
    per_step: list[dict[str, object]] = []
    agg: dict[str, list[npt.NDArray[np.bool_] | npt.NDArray[np.int64]]] = {}
    l_in = d.l_in
    for p in range(te.shape[1] - l_in):
        seq = te[:, : l_in + p]
        truth = te[:, l_in + p]
        prev = seq[:, -1]
        cand = cand_table[prev][:, :width]
        valid = cand >= 0
        junction = deg[prev] >= 2
        m, c = cand.shape
        row = np.repeat(np.arange(m), c)
        flat = np.maximum(cand, 0).ravel()
        g, cc = fleet.lookup_flat(seq, row, flat)
        f_score = fleet.backoff_scores(g.reshape(2, m, c), cc, cand, order=2, alpha=alpha)
        f_pick, f_tied = top_pick(f_score, cand, valid)
        vg, _ = mine.lookup_flat(seq, row, flat, key=te_v)
        vg = vg.reshape(2, m, c)
        visits = np.zeros(m * c)
        vk = te_v[row] * n_seg + flat
        if len(visit_key):  # a dataset without vehicles (-1 everywhere) has no history at all
            pos = np.minimum(np.searchsorted(visit_key, vk), len(visit_key) - 1)
            hit = (visit_key[pos] == vk) & (te_v[row] >= 0)
            visits[hit] = visit_count[pos[hit]]
        visits = visits.reshape(m, c)
        # the vehicle's pick, backing off: last two (table 2), last one (table 1), visited
        v_pick = np.full(m, -1)
        v_level = np.full(m, -1)
        for lev, counts in enumerate((vg[1], vg[0], visits)):
            cnt = np.where(valid, counts, 0.0)
            has = cnt.max(axis=1) > 0
            pick, tied = top_pick(np.where(cnt > 0, cnt, -np.inf), cand, valid)
            take = has & ~tied & (v_level < 0) & junction
            # a level whose counts exist but tie at the top gives no pick and stops the back-off
            stop = has & tied & (v_level < 0) & junction
            v_pick[take] = pick[take]
            v_level[take] = lev
            v_level[stop] = 9
        v_pick[v_level == 9] = -1
        fleet_bad = junction & ((f_pick != truth) | f_tied)
        for name, x in (
            ("junction", junction),
            ("fleet_bad", fleet_bad),
            ("fleet_right", junction & (f_pick == truth) & ~f_tied),
            ("history", junction & has_history),
            ("v_level", v_level),
            ("v_right", v_pick == truth),
            ("v_differs", (v_pick >= 0) & (v_pick != f_pick)),
            ("any_visited", ((visits > 0) & valid).any(axis=1)),
            ("truth_visited", ((visits > 0) & (cand == truth[:, None])).any(axis=1)),
        ):
            agg.setdefault(name, []).append(x)
        row_out: dict[str, object] = {
            "step": p + 1,
            "junctions": int(junction.sum()),
            "fleet_order2_right_pct": round(
                100 * float(((f_pick == truth) & ~f_tied)[junction].mean()), 2
            ),
            "fleet_wrong_or_tied": int(fleet_bad.sum()),
            "with_vehicle_history": int((junction & has_history).sum()),
        }
        per_step.append(row_out)
    a = {k: np.concatenate(v) for k, v in agg.items()}  # type: ignore[arg-type]

    def pct(x: npt.NDArray[np.bool_], sel: npt.NDArray[np.bool_]) -> float | None:
        return round(100 * float(x[sel].mean()), 2) if sel.any() else None

    def summary(sel: npt.NDArray[np.bool_]) -> dict[str, object]:
        res: dict[str, object] = {"junctions": int(sel.sum())}
        levels = [(name, a["v_level"] == lev) for lev, name in enumerate(LEVELS)]
        levels.append(("any vehicle pick", (a["v_level"] >= 0) & (a["v_level"] < 9)))
        for name, at in levels:
            s = sel & at
            res[name] = {
                "n": int(s.sum()),
                "coverage_pct": pct(at, sel),
                "vehicle_right_pct": pct(a["v_right"], s),
            }
        res["vehicle counts tied"] = int((sel & (a["v_level"] == 9)).sum())
        return res

    out["per_step"] = per_step
    out["all steps, junctions"] = summary(a["junction"].astype(bool))
    out["all steps, junctions, vehicle with history"] = summary(a["history"].astype(bool))
    out["all steps, fleet order-2 wrong or tied"] = summary(a["fleet_bad"].astype(bool))
    out["all steps, fleet order-2 wrong or tied, vehicle with history"] = summary(
        a["fleet_bad"].astype(bool) & a["history"].astype(bool)
    )
    hist = a["history"].astype(bool)
    out[
        "junctions with vehicle history: the vehicle drove some successor / the true one before"
    ] = {
        "n": int(hist.sum()),
        "some successor_pct": pct(a["any_visited"], hist),
        "the true next segment_pct": pct(a["truth_visited"], hist),
    }
    # where the vehicle's pick differs from the fleet's: who is right
    dif = a["v_differs"].astype(bool) & a["junction"].astype(bool)
    f_right = a["fleet_right"].astype(bool)
    out["vehicle and fleet picks differ"] = {
        "n": int(dif.sum()),
        "vehicle_right_pct": pct(a["v_right"], dif),
        "fleet_right_pct": pct(f_right, dif),
    }
    # at most this many AMR points: the vehicle's pick taken exactly where it is right and the
    # fleet's order-2 pick is wrong or tied (an oracle switch), over every test position
    fix = a["fleet_bad"].astype(bool) & a["v_right"].astype(bool) & (a["v_level"] >= 0)
    fix &= a["v_level"] < 9
    out["oracle switch to the vehicle's pick: AMR points at most"] = round(
        100 * float(fix.sum()) / a["junction"].size, 3
    )
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
