"""Map matching scored against the simulator's truth (:mod:`roadpred.simulate`).

:func:`matching_accuracy` compares a :class:`roadpred.matching.MatchResult` of simulated, cleaned
trips with the true segment of every fix and the true path of every trip; :func:`write_matched`
writes the matcher's table keyed by the simulated trip, so that a trip-disjoint split keeps every
cleaned part of one simulated trip on one side.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from roadpred._io import atomic_path
from roadpred.segment_graph import SegmentGraph
from roadpred.simulate import KIND_OUTLIER, attach_truth

if TYPE_CHECKING:
    import pandas as pd

    from roadpred.matching import MatchResult
    from roadpred.network import RoadNetwork

__all__ = ["lost_true_segments", "matched_segments", "matching_accuracy", "write_matched"]


def matching_accuracy(
    net: RoadNetwork,
    result: MatchResult,
    cleaned: pd.DataFrame,
    paths: pd.DataFrame,
    fixes: pd.DataFrame,
) -> dict[str, Any]:
    """Score a :class:`~roadpred.matching.MatchResult` of simulated trips against their truth.

    Per fix: the share of matched fixes whose ``opath`` segment is the true segment (injected
    outliers excluded), and the share of cleaned fixes that were matched at all. Per simulated
    trip: route precision = |cpath ∩ true path| / |cpath| and recall = |cpath ∩ true path| /
    |true path| over the sets of segments (all pieces and cleaned parts of a trip together);
    ``overall`` pools the counts of all trips (micro average), ``mean`` / ``median`` average the
    per-trip values.
    """
    truth = attach_truth(cleaned, fixes)
    true_seg = truth["true_segment"].to_numpy()
    kind = truth["kind"].to_numpy()
    raw = result.raw
    edge_id = np.asarray(net.edge_id, dtype=np.int64)
    po = raw["piece_point_offsets"].astype(np.int64)
    piece_trip = raw["piece_trip"].astype(np.int64)
    n_pts = np.diff(po)
    glob = np.repeat(result.point_offsets[piece_trip].astype(np.int64), n_pts) + raw[
        "point_index"
    ].astype(np.int64)
    rows = result.input_row[glob]
    opath = edge_id[raw["opath"].astype(np.int64)]
    keep = kind[rows] != KIND_OUTLIER
    fix_acc = (
        100.0 * float((opath[keep] == true_seg[rows][keep]).mean()) if keep.any() else math.nan
    )
    # where a fix is off its true segment: on a neighbour of it (successor, predecessor or the
    # same street in the other direction), i.e. near a junction, or farther away
    wrong = keep & (opath != true_seg[rows])
    o, t = net.index_of(opath[wrong]), net.index_of(true_seg[rows][wrong].astype(np.int64))
    g = SegmentGraph.from_network(net)
    u, v = np.asarray(net.u), np.asarray(net.v)
    near = g.is_successor(o, t) | g.is_successor(t, o) | ((u[o] == v[t]) & (v[o] == u[t]))
    near_pct = 100.0 * float(near.mean()) if len(near) else math.nan

    matched = matched_segments(net, result, cleaned)
    true_paths = dict(zip(paths["trip_id"].to_numpy(), paths["path"], strict=True))
    prec, rec, inter, n_m, n_t = [], [], 0, 0, 0
    for sid, segs in matched.items():
        tp = set(np.asarray(true_paths[sid]).tolist())
        hit = len(segs & tp)
        prec.append(100.0 * hit / len(segs))
        rec.append(100.0 * hit / len(tp))
        inter, n_m, n_t = inter + hit, n_m + len(segs), n_t + len(tp)
    summary = result.summary()
    return {
        "trips_simulated": len(paths),
        "trips_cleaned": int(cleaned["trip_id"].nunique()),
        "trips_matched": len(matched),
        "fixes_cleaned": len(cleaned),
        "fixes_matched": summary["matched"],
        "fixes_matched_pct": 100.0 * summary["matched"] / max(summary["points"], 1),
        "fix_segment_accuracy_pct": fix_acc,
        "wrong_fixes_on_neighbour_pct": near_pct,
        "route_precision_pct": {
            "overall": 100.0 * inter / max(n_m, 1),
            "mean": float(np.mean(prec)) if prec else math.nan,
            "median": float(np.median(prec)) if prec else math.nan,
        },
        "route_recall_pct": {
            "overall": 100.0 * inter / max(n_t, 1),
            "mean": float(np.mean(rec)) if rec else math.nan,
            "median": float(np.median(rec)) if rec else math.nan,
        },
        "per_trip": [
            {"trip_id": sid, "precision_pct": p, "recall_pct": r}
            for sid, p, r in zip(matched, prec, rec, strict=True)
        ],
        "pieces": summary["pieces"],
        "splits": summary["splits"],
        "match_seconds": summary["seconds"],
    }


def matched_segments(
    net: RoadNetwork, result: MatchResult, cleaned: pd.DataFrame
) -> dict[int, set[int]]:
    """The segment ids (``net.edge_id``) of the ``cpath``s of each simulated trip: all its
    pieces and cleaned parts together, keyed by the simulated trip (``source_trip_id``)."""
    raw = result.raw
    edge_id = np.asarray(net.edge_id, dtype=np.int64)
    src_of = dict(
        zip(cleaned["trip_id"].to_numpy(), cleaned["source_trip_id"].to_numpy(), strict=False)
    )
    piece_trip = raw["piece_trip"].astype(np.int64)
    co = raw["piece_cpath_offsets"].astype(np.int64)
    cp = edge_id[raw["cpath"].astype(np.int64)]
    matched: dict[int, set[int]] = {}
    for i in range(len(piece_trip)):
        sid = int(src_of[result.trip_ids[piece_trip[i]]])
        matched.setdefault(sid, set()).update(cp[co[i] : co[i + 1]].tolist())
    return matched


def lost_true_segments(
    true_path: Sequence[int], base: set[int], new: set[int]
) -> dict[str, list[int]]:
    """The segments of ``true_path`` that the ``base`` match has and the ``new`` one lacks, by
    where they lie on the true path: ``start`` before the first true segment ``new`` matched,
    ``end`` after its last (there the new path stops short), ``inside`` between (all ``end``
    when ``new`` matched none). Each segment counts once, at its first place on the path."""
    path = list(dict.fromkeys(int(s) for s in true_path))
    hit = [j for j, s in enumerate(path) if s in new]
    lo, hi = (min(hit), max(hit)) if hit else (len(path), -1)
    out: dict[str, list[int]] = {"start": [], "inside": [], "end": []}
    for j, s in enumerate(path):
        if s in base and s not in new:
            out["end" if j > hi else "start" if j < lo else "inside"].append(s)
    return out


def write_matched(result: MatchResult, cleaned: pd.DataFrame, path: Path) -> None:
    """The matcher's table with ``trip_id`` = the simulated trip (so a trip-disjoint split keeps
    every cleaned part of one simulated trip on one side) and its ``vehicle_id``."""
    tab = result.to_arrow()
    first = cleaned.drop_duplicates("trip_id").set_index("trip_id")
    tid = tab.column("trip_id").to_numpy()
    tab = tab.set_column(
        tab.schema.get_field_index("trip_id"),
        "trip_id",
        pa.array(first.loc[tid, "source_trip_id"].to_numpy(dtype=np.int64)),
    )
    vehicles = pa.array(first.loc[tid, "vehicle_id"].astype(str).tolist())
    if "vehicle_id" in tab.column_names:  # the matcher carries it when the input has one
        tab = tab.set_column(tab.schema.get_field_index("vehicle_id"), "vehicle_id", vehicles)
    else:
        tab = tab.append_column("vehicle_id", vehicles)
    tab = tab.append_column("clean_trip_id", pa.array(tid.astype(np.int64)))
    with atomic_path(path) as tmp:
        pq.write_table(tab, tmp)
