"""Cleaning: each rule on its own, invariants on random trips, and cleaning in parts."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from roadpred._errors import ConfigError
from roadpred._geo import haversine_m
from roadpred.cleaning import CleanConfig, clean_trips, gps_clean

# --------------------------------------------------------------------------- cleaning


def trips(
    rows: list[tuple[int, float, float, float]], occupied: list[int] | None = None
) -> pd.DataFrame:
    """(trip, seconds, east metres, north metres) around (116.4, 39.9) -> trips table."""
    a = np.array(rows, dtype=float)
    lat0, lon0 = 39.9, 116.4
    df = pd.DataFrame(
        {
            "trip_id": a[:, 0].astype(np.int64),
            "vehicle_id": [f"v{int(x)}" for x in a[:, 0]],
            "t": pd.Timestamp("2008-02-02", tz="UTC") + pd.to_timedelta(a[:, 1], unit="s"),
            "lon": lon0 + a[:, 2] / (111_320.0 * np.cos(np.radians(lat0))),
            "lat": lat0 + a[:, 3] / 110_574.0,
        }
    )
    if occupied is not None:
        df["occupied"] = np.array(occupied, dtype=np.int8)
    return df


def line(
    trip: int, n: int, *, dt: float = 15.0, step: float = 150.0, t0: float = 0.0
) -> list[tuple[int, float, float, float]]:
    return [(trip, t0 + i * dt, i * step, 0.0) for i in range(n)]


OFF = {
    "max_speed_kmh": 0.0,
    "jump_m": 0.0,
    "stationary_m": 0.0,
    "min_duration_s": 0.0,
    "min_points": 1,
}


def test_clean_keeps_a_good_trip() -> None:
    out, rep = clean_trips(trips(line(0, 10)), CleanConfig())
    assert len(out) == 10 and rep.counts["output_trips"] == 1
    assert out.trip_id.eq(0).all() and out.source_trip_id.eq(0).all()


def test_clean_invalid_coords_and_bbox() -> None:
    df = trips(line(0, 6))
    df.loc[1, "lon"] = np.nan
    df.loc[2, ["lon", "lat"]] = 0.0
    df.loc[3, "lat"] = 95.0
    out, rep = clean_trips(df, CleanConfig(**OFF))
    assert rep.counts["invalid_coords"] == 3 and len(out) == 3
    df = trips(line(0, 6))
    df.loc[4, "lon"] = 116.9  # east of the paper's box
    out, rep = clean_trips(df, CleanConfig(bbox="tdrive", **OFF))
    assert rep.counts["outside_bbox"] == 1
    _, rep = clean_trips(df, CleanConfig(bbox="116.0,39.0,117.0,40.0", **OFF))
    assert rep.counts["outside_bbox"] == 0
    with pytest.raises(ConfigError, match="bbox"):
        CleanConfig(bbox="1,2,3").validate()


def test_clean_duplicate_and_non_increasing_times() -> None:
    rows = line(0, 5)
    rows.insert(3, rows[2])  # exact duplicate
    rows.append((0, 30.0, 999.0, 0.0))  # earlier than its predecessor
    out, rep = clean_trips(trips(rows), CleanConfig(**OFF))
    assert rep.counts["duplicate_time"] == 2 and len(out) == 5  # sorted: the t=30 copy dups too
    assert out.t.is_monotonic_increasing
    out, rep = clean_trips(trips(rows), CleanConfig(sort_by_time=False, **OFF))
    assert rep.counts["duplicate_time"] == 1 and rep.counts["non_increasing_time"] == 1
    assert len(out) == 5


def test_clean_isolated_jump() -> None:
    rows = line(0, 6, dt=180.0, step=300.0)
    rows[3] = (0, rows[3][1], rows[3][2], 5000.0)  # 5 km north, then back
    out, rep = clean_trips(trips(rows), CleanConfig(**{**OFF, "jump_m": 2000.0}))
    assert rep.counts["isolated_jump"] == 1 and len(out) == 5
    assert (out.lat < 39.91).all()


def test_clean_speed_outlier_spike_and_cut() -> None:
    rows = line(0, 8)  # 150 m / 15 s = 36 km/h
    rows[4] = (0, rows[4][1], rows[4][2], 1500.0)  # 1.5 km off: 360 km/h in and out
    out, rep = clean_trips(trips(rows), CleanConfig(**{**OFF, "max_speed_kmh": 150.0}))
    assert rep.counts["speed_outlier"] == 1 and len(out) == 7
    # a teleport (all later fixes shifted) is a cut, not an endless chain of drops
    rows = line(0, 4) + [(0, 60.0 + 15 * i, 20_000.0 + 150 * i, 0.0) for i in range(4)]
    out, rep = clean_trips(trips(rows), CleanConfig(**{**OFF, "max_speed_kmh": 150.0}))
    assert rep.counts["speed_outlier"] == 0 and rep.counts["cut_at_speed"] == 1
    assert out.trip_id.nunique() == 2 and len(out) == 8


def test_clean_stationary_runs_compressed() -> None:
    rows = (
        line(0, 3)
        + [(0, 45.0 + 15 * i, 300.0 + (i % 2), 0.0) for i in range(6)]
        + [(0, 150.0, 600.0, 0.0)]
    )
    out, rep = clean_trips(trips(rows), CleanConfig(**{**OFF, "stationary_m": 10.0}))
    # fixes at 300 m: the one of line(0,3) plus six more; the run keeps its first and last
    assert rep.counts["stationary_compressed"] == 5 and len(out) == 5


def test_clean_cuts_at_gaps_and_occupied_and_drops_short_trips() -> None:
    rows = line(0, 5) + line(0, 5, t0=1000.0)
    out, rep = clean_trips(trips(rows), CleanConfig(**{**OFF, "max_gap_s": 600.0}))
    assert rep.counts["cut_at_gap"] == 1 and out.trip_id.nunique() == 2
    occ = [0, 0, 0, 1, 1, 1, 1, 0, 0, 0]
    out, rep = clean_trips(trips(line(3, 10), occ), CleanConfig(**OFF))
    assert rep.counts["cut_at_occupied"] == 2 and out.trip_id.nunique() == 3
    assert out.source_trip_id.eq(3).all() and out.groupby("trip_id").occupied.nunique().eq(1).all()
    out, rep = clean_trips(
        trips(line(3, 10), occ), CleanConfig(**{**OFF, "split_on_occupied": False})
    )
    assert out.trip_id.nunique() == 1
    out, rep = clean_trips(trips(line(3, 10), occ), CleanConfig(**{**OFF, "min_points": 4}))
    assert rep.counts["short_trips"] == 2 and rep.counts["short_trip_points"] == 6
    assert len(out) == 4 and out.trip_id.eq(0).all()
    out, rep = clean_trips(
        trips(line(0, 3) + line(1, 9)), CleanConfig(**{**OFF, "min_duration_s": 60.0})
    )
    assert rep.counts["short_trips"] == 1 and out.source_trip_id.eq(1).all()


def test_gps_clean_writes_output_and_report(tmp_path: Path) -> None:
    src = tmp_path / "trips.parquet"
    pq.write_table(pa.Table.from_pandas(trips(line(0, 10) + line(1, 2)), preserve_index=False), src)
    rep = gps_clean(src, tmp_path / "clean.parquet", config=CleanConfig())
    out = pq.read_table(tmp_path / "clean.parquet")
    assert out.num_rows == rep.counts["output_points"] == 10
    saved = json.loads((tmp_path / "clean.report.json").read_text())
    assert saved["counts"]["short_trips"] == 1 and saved["config"]["max_gap_s"] == 600.0


def test_gps_clean_reads_epoch_numbers_as_gps_import_does(tmp_path: Path) -> None:
    """A Parquet with ``t`` as epoch seconds (accepted as times) was read as nanoseconds: every
    fix of a trip fell in one millisecond and all were dropped as duplicates, exit 0 (audit9)."""
    df = trips(line(0, 10) + line(1, 8, t0=400.0))
    ref, _ = clean_trips(df, CleanConfig())
    ms = (df.t - pd.Timestamp(0, tz="UTC")) // pd.Timedelta(milliseconds=1)
    for t in (ms // 1000, ms):  # seconds, milliseconds (a float column is refused by name)
        src = tmp_path / "epoch.parquet"
        pq.write_table(pa.Table.from_pandas(df.assign(t=t), preserve_index=False), src)
        gps_clean(src, tmp_path / "clean.parquet", config=CleanConfig())
        out = pq.read_table(tmp_path / "clean.parquet").to_pandas()
        assert len(out) == len(ref) == 18
        assert (out.t.to_numpy() == ref.t.to_numpy()).all()


_fix = st.tuples(
    st.integers(0, 3),  # trip
    st.integers(0, 4000),  # seconds
    st.one_of(st.floats(-3000, 3000), st.just(float("nan"))),  # east metres
    st.floats(-3000, 3000),  # north metres
)


@settings(max_examples=150, deadline=None)
@given(rows=st.lists(_fix, max_size=40), sort=st.booleans(), occ=st.booleans())
def test_clean_invariants(
    rows: list[tuple[int, float, float, float]], sort: bool, occ: bool
) -> None:
    df = trips(rows) if rows else trips([(0, 0.0, 0.0, 0.0)]).iloc[:0]
    if occ:
        df["occupied"] = (np.arange(len(df)) // 5 % 2).astype(np.int8)
    cfg = CleanConfig(sort_by_time=sort, max_gap_s=600.0, min_points=2, min_duration_s=10.0)
    out, rep = clean_trips(df, cfg)
    c = rep.counts
    removed = sum(
        c[k]
        for k in (
            "invalid_coords",
            "outside_bbox",
            "non_increasing_time",
            "duplicate_time",
            "isolated_jump",
            "speed_outlier",
            "stationary_compressed",
            "short_trip_points",
        )
    )
    assert c["input_points"] - removed == c["output_points"] == len(out)
    assert c["output_trips"] == out.trip_id.nunique()
    if len(out):
        assert sorted(out.trip_id.unique()) == list(range(c["output_trips"]))
        for _, g in out.groupby("trip_id"):
            dt = g.t.diff().dt.total_seconds().to_numpy()[1:]
            assert (dt > 0).all() and (dt <= cfg.max_gap_s).all()
            assert len(g) >= cfg.min_points and g.t.iloc[-1] - g.t.iloc[0] >= pd.Timedelta(10, "s")
            d = haversine_m(
                g.lon.to_numpy()[:-1],
                g.lat.to_numpy()[:-1],
                g.lon.to_numpy()[1:],
                g.lat.to_numpy()[1:],
            )
            assert (d <= cfg.max_speed_kmh / 3.6 * dt + 1e-6).all()
            assert g.source_trip_id.nunique() == 1
            if occ:
                assert g.occupied.nunique() == 1


def test_gps_clean_in_parts_equals_in_memory(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    rows = []
    for trip in range(60):
        n = int(rng.integers(2, 80))
        t0 = float(rng.integers(0, 5000))
        rows += [
            (trip, t0 + 20 * i + rng.integers(0, 3) * 400, 120.0 * i, rng.normal(0, 30))
            for i in range(n)
        ]
    df = trips(rows)
    src = tmp_path / "trips.parquet"
    pq.write_table(pa.Table.from_pandas(df, preserve_index=False), src, row_group_size=500)
    whole = gps_clean(src, tmp_path / "a.parquet", config=CleanConfig())
    parts = gps_clean(src, tmp_path / "b.parquet", config=CleanConfig(memory_rows=1000))
    assert json.loads((tmp_path / "b.report.json").read_text())["parts"] == math.ceil(
        len(df) / 1000
    )
    assert whole.counts == parts.counts and whole.counts["cut_at_gap"] > 0
    a = pq.read_table(tmp_path / "a.parquet").to_pandas()
    b = pq.read_table(tmp_path / "b.parquet").to_pandas()
    assert sorted(b.trip_id.unique()) == list(range(whole.counts["output_trips"]))
    key = ["source_trip_id", "t"]
    cols = ["source_trip_id", "t", "lon", "lat"]
    pd.testing.assert_frame_equal(
        a[cols].sort_values(key).reset_index(drop=True),
        b[cols].sort_values(key).reset_index(drop=True),
    )
    # the same cuts: each cleaned trip of one is a cleaned trip of the other
    sig = lambda d: sorted(tuple(g.t) for _, g in d.groupby("trip_id"))  # noqa: E731
    assert sig(a) == sig(b)
