"""Map matching scored against the simulator's truth (roadpred.simulate_eval)."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq
import pytest

from roadpred.cleaning import clean_trips
from roadpred.matching import POINT_STATUS, MatchConfig, match_trips
from roadpred.simulate import SimConfig, read_truth, simulate
from roadpred.simulate_eval import (
    lost_true_segments,
    matched_segments,
    matching_accuracy,
    write_matched,
)


@pytest.mark.timeout(300)
def test_matching_accuracy_on_a_small_fleet(helsinki, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    import pandas as pd

    sim_dir = tmp_path / "sim"
    simulate(helsinki, sim_dir, config=SimConfig(vehicles=3, hours=0.5, interval_s=10.0, seed=2))
    cleaned, _ = clean_trips(pd.read_parquet(sim_dir / "trips.parquet"))
    result = match_trips(
        helsinki, cleaned, MatchConfig(radius_m=150.0, gps_error_m=20.0, threads=1)
    )
    paths, fixes = read_truth(sim_dir)
    acc = matching_accuracy(helsinki, result, cleaned, paths, fixes)
    assert acc["trips_simulated"] == len(paths) and acc["trips_matched"] >= 1
    # 5 m GPS noise on a real street network: most fixes on their true segment, routes found
    assert acc["fix_segment_accuracy_pct"] > 70.0
    for key in ("route_precision_pct", "route_recall_pct"):
        assert 50.0 < acc[key]["overall"] <= 100.0
    assert len(acc["per_trip"]) == acc["trips_matched"]
    # matched_segments is the route sets the recall is counted over
    matched = matched_segments(helsinki, result, cleaned)
    true_paths = {
        int(k): set(map(int, v)) for k, v in zip(paths["trip_id"], paths["path"], strict=True)
    }
    hit = sum(len(matched[s] & true_paths[s]) for s in matched)
    n_true = sum(len(true_paths[s]) for s in matched)
    assert acc["route_recall_pct"]["overall"] == pytest.approx(100.0 * hit / n_true)
    # Thinning (min_step_m) loses true segments inside the trips (a slow car's short segment,
    # docs/benchmarks.md, tenth round): on this fleet none at a trip's start or end, so the
    # matched path does not stop short (a larger fleet loses 2 of 32 at the end, where the
    # trip's last fix is thinned).
    thin = match_trips(
        helsinki,
        cleaned,
        MatchConfig(radius_m=150.0, gps_error_m=20.0, threads=1, min_step_m=15.0),
    )
    assert (thin.status == POINT_STATUS.index("thinned")).any()
    thinned = matched_segments(helsinki, thin, cleaned)
    lost = {"start": 0, "inside": 0, "end": 0}
    for sid, tp in zip(paths["trip_id"], paths["path"], strict=True):
        for where, segs in lost_true_segments(
            tp, matched.get(int(sid), set()), thinned.get(int(sid), set())
        ).items():
            lost[where] += len(segs)
    assert lost["start"] == lost["end"] == 0

    write_matched(result, cleaned, tmp_path / "matched.parquet")
    table = pq.read_table(tmp_path / "matched.parquet")
    # trip_id is the simulated trip, so every cleaned part of one trip keeps its id
    assert set(table.column("trip_id").to_pylist()) <= set(paths["trip_id"].tolist())
    assert "clean_trip_id" in table.column_names and "vehicle_id" in table.column_names


def test_lost_true_segments_by_where_they_lie_on_the_true_path() -> None:
    path = [1, 2, 3, 4, 5, 6, 3]  # 3 twice: counted once, at its first place
    base = {1, 2, 3, 4, 5, 6}
    assert lost_true_segments(path, base, {2, 3, 5}) == {
        "start": [1],
        "inside": [4],
        "end": [6],
    }
    # only what base had counts as lost; nothing matched: all at the end (stops short)
    assert lost_true_segments(path, {2, 6}, set()) == {"start": [], "inside": [], "end": [2, 6]}
    assert lost_true_segments(path, base, base) == {"start": [], "inside": [], "end": []}
