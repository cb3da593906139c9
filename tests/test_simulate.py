"""The fleet simulator: connected routes, fixes within noise of the route, determinism."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import shapely

from roadpred._errors import ConfigError
from roadpred.cleaning import CleanConfig, clean_trips
from roadpred.simulate import (
    SimConfig,
    _Graph,
    _Vehicle,
    _zones,
    attach_truth,
    read_truth,
    simulate,
    simulate_fleet,
)

SMALL = SimConfig(vehicles=4, hours=1.0, seed=7)


@pytest.fixture(scope="module")
def sim(helsinki):  # type: ignore[no-untyped-def]
    return simulate_fleet(helsinki, SMALL)


def test_paths_are_connected_segment_paths(helsinki, sim) -> None:  # type: ignore[no-untyped-def]
    assert len(sim.paths) >= 4
    for path in sim.paths.path:
        idx = helsinki.index_of(path)
        assert len(idx) > 50  # shifts of many consecutive legs give long paths
        for a, b in itertools.pairwise(idx):
            assert b in helsinki.successors(int(a)), f"{path} is not connected at {a}->{b}"


def test_fixes_lie_within_noise_of_the_route(helsinki, sim) -> None:  # type: ignore[no-untyped-def]
    tr, fx = sim.trips, sim.fixes
    assert len(tr) == len(fx) and (tr.trip_id.to_numpy() == fx.trip_id.to_numpy()).all()
    x, y = helsinki.to_metric(tr.lon.to_numpy(), tr.lat.to_numpy())
    tx, ty = helsinki.to_metric(fx.lon.to_numpy(), fx.lat.to_numpy())
    err = np.hypot(x - tx, y - ty)
    kind = fx.kind.to_numpy()
    # Gaussian noise sigma 5 m per axis: the radial error is Rayleigh, P(> 6 sigma) ~ 1e-8
    assert err[kind != 1].max() < 6 * SMALL.gps_sigma_m
    assert np.median(err[kind != 1]) == pytest.approx(SMALL.gps_sigma_m * 1.177, rel=0.2)
    if (kind == 1).any():
        assert err[kind == 1].min() >= SMALL.outlier_min_m - 1e-6
    # the true position is on the true segment, and that segment is on the trip's path
    seg = helsinki.index_of(fx.segment.to_numpy())
    lines = np.array([shapely.LineString(helsinki.segment_xy(int(s))) for s in seg])
    assert shapely.distance(lines, shapely.points(tx, ty)).max() < 1e-6
    for tid, g in fx.groupby("trip_id"):
        path = list(sim.paths.path[sim.paths.trip_id == tid].iloc[0])
        at = 0
        for s in g.segment:  # fixes visit the path in order (raises if a fix is off the path)
            at = path.index(s, at)


def test_sampling_interval_duplicates_and_dropouts(sim) -> None:  # type: ignore[no-untyped-def]
    for _, g in sim.trips.groupby("trip_id"):
        dt = g.t.diff().dt.total_seconds().to_numpy()[1:]
        assert (dt >= 0).all()
        k = g.index.to_numpy()
        dup = sim.fixes.kind.to_numpy()[k][1:] == 2
        assert (dt[dup] == 0).all() and (dt[~dup] >= SMALL.interval_s - 1).all()
    # some dropouts happened: gaps of more than one interval
    dts = sim.trips.groupby("trip_id").t.diff().dt.total_seconds().dropna()
    assert (dts > 1.5 * SMALL.interval_s).any()


def test_same_seed_same_output(helsinki, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    cfg = SimConfig(vehicles=2, hours=0.5, seed=3, interval_s=5)
    simulate(helsinki, tmp_path / "a", config=cfg)
    simulate(helsinki, tmp_path / "b", config=cfg)
    for f in ("trips.parquet", "truth.parquet"):
        assert pq.read_table(tmp_path / "a" / f).equals(pq.read_table(tmp_path / "b" / f))
    simulate(
        helsinki, tmp_path / "c", config=SimConfig(vehicles=2, hours=0.5, seed=4, interval_s=5)
    )
    assert not pq.read_table(tmp_path / "a" / "trips.parquet").equals(
        pq.read_table(tmp_path / "c" / "trips.parquet")
    )
    meta = json.loads((tmp_path / "a" / "config.json").read_text())
    assert meta["config"]["seed"] == 3 and meta["network_fingerprint"] == helsinki.fingerprint
    _paths, fixes = read_truth(tmp_path / "a")
    trips = pq.read_table(tmp_path / "a" / "trips.parquet").to_pandas()
    assert len(fixes) == len(trips) and (fixes.t.to_numpy() == trips.t.to_numpy()).all()
    assert list(trips.columns) == ["trip_id", "vehicle_id", "t", "lon", "lat"]


def test_routes_are_plausible_but_not_all_shortest(helsinki) -> None:  # type: ignore[no-untyped-def]
    g = _Graph(helsinki)
    cfg = SimConfig(seed=1)
    rng = np.random.default_rng(0)
    zones = _zones(g, cfg, rng)
    noisy = _Vehicle(g, cfg, np.random.default_rng(1), zones)
    plain = _Vehicle(g, SimConfig(route_noise=0.0), np.random.default_rng(1), zones)
    differ = 0
    for _ in range(30):
        a, b = (int(x) for x in rng.choice(helsinki.n_segments, size=2, replace=False))
        r1, r0 = noisy.route(a, b), plain.route(a, b)
        assert r1 is not None and r0 is not None
        assert r1[0] == a and r1[-1] == b
        assert all(y in helsinki.successors(x) for x, y in itertools.pairwise(r1))
        differ += r1 != r0
    assert 3 <= differ < 30
    # destinations concentrate in the popular zones
    members = np.unique(np.concatenate(zones[0]))
    dests = np.array([noisy.destination(-1) for _ in range(2000)])
    share_in = np.isin(dests, members).mean()
    assert len(members) / helsinki.n_segments < 0.5 and share_in > 0.85


def test_cleaning_finds_the_injected_errors(sim) -> None:  # type: ignore[no-untyped-def]
    clean, rep = clean_trips(sim.trips, CleanConfig())
    scored = attach_truth(clean, sim.fixes)
    assert len(scored) == len(clean) and scored.true_segment.notna().all()
    assert (scored.kind != 2).all()  # every duplicated fix was dropped
    assert (scored.kind == 1).sum() <= 0.2 * sim.info["outliers"]
    c = rep.counts
    assert c["duplicate_time"] == sim.info["duplicates"]
    caught = c["isolated_jump"] + c["speed_outlier"]
    assert sim.info["outliers"] * 0.8 <= caught <= sim.info["outliers"] + 5
    assert c["output_points"] >= 0.8 * len(sim.trips)


def test_planar_network_and_config_checks(toy_network) -> None:  # type: ignore[no-untyped-def]
    res = simulate_fleet(
        toy_network, SimConfig(vehicles=2, hours=0.2, min_leg_m=0, gps_sigma_m=0.01, outlier_prob=0)
    )
    assert len(res.trips) > 10
    for path in res.paths.path:
        idx = toy_network.index_of(path)
        assert all(b in toy_network.successors(int(a)) for a, b in itertools.pairwise(idx))
    with pytest.raises(ConfigError, match="interval_s"):
        SimConfig(interval_s=0.5).validate()
    with pytest.raises(ConfigError, match="start"):
        SimConfig(start="yesterday").validate()
    assert pd.Timestamp(SimConfig().start).tzinfo is not None
