"""Map matching scored against the simulator's truth (roadpred.simulate_eval)."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq
import pytest

from roadpred.cleaning import clean_trips
from roadpred.matching import MatchConfig, match_trips
from roadpred.simulate import SimConfig, read_truth, simulate
from roadpred.simulate_eval import matching_accuracy, write_matched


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

    write_matched(result, cleaned, tmp_path / "matched.parquet")
    table = pq.read_table(tmp_path / "matched.parquet")
    # trip_id is the simulated trip, so every cleaned part of one trip keeps its id
    assert set(table.column("trip_id").to_pylist()) <= set(paths["trip_id"].tolist())
    assert "clean_trip_id" in table.column_names and "vehicle_id" in table.column_names
