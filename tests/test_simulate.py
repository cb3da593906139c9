"""The fleet simulator: connected routes, fixes within noise of the route, determinism."""

from __future__ import annotations

import dataclasses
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


def _inputs_seen_share(net, sim, config) -> tuple[float, int]:  # type: ignore[no-untyped-def]
    """Share of test inputs (first L_in segments of each window) that occur in training, on
    the true paths under the dataset's trip-disjoint split, and the number of windows."""
    from roadpred.dataset import cut_windows, rows_in, split_windows
    from roadpred.segment_graph import SegmentGraph

    graph = SegmentGraph.from_network(net)
    paths = [net.index_of(np.asarray(p)) for p in sim.paths.path]
    offsets = np.r_[0, np.cumsum([len(p) for p in paths])]
    windows, piece = cut_windows(
        np.concatenate(paths), offsets, graph, l_in=config.l_in, l_out=config.l_out
    )[:2]
    split = split_windows(len(windows), groups=piece, config=config)
    src = windows[:, : config.l_in]
    return float(rows_in(src[split == 2], src[split == 0]).mean()), len(windows)


def test_cruising_and_habits_give_varied_routes(helsinki) -> None:  # type: ignore[no-untyped-def]
    """Cruising legs and driver habits spread the fleet's paths over the network: fewer test
    inputs recur in training than with routed legs alone (which follow the same main roads)."""
    from roadpred.demo import DemoConfig

    demo = DemoConfig()
    varied = simulate_fleet(helsinki, demo.sim)
    routed = simulate_fleet(
        helsinki,
        dataclasses.replace(demo.sim, cruise_share=0.0, driver_noise=0.0, zone_share=0.85),
    )
    seen_varied, n_varied = _inputs_seen_share(helsinki, varied, demo.dataset)
    seen_routed, n_routed = _inputs_seen_share(helsinki, routed, demo.dataset)
    assert n_varied > 2000 and n_routed > 2000
    # measured (seed 0, true paths): 0.52 against 0.84 (seeds 1, 2: 0.58, 0.62)
    assert seen_varied < 0.6 and seen_routed > seen_varied + 0.2

    # distinct 8-segment paths per window, and the share of the network driven: routes that
    # repeat a few paths score low (measured, seed 0: 0.54 and 0.92 against 0.24 and 0.62)
    def spread(sim) -> tuple[float, float]:  # type: ignore[no-untyped-def]
        paths = [helsinki.index_of(np.asarray(p)) for p in sim.paths.path]
        grams = {tuple(p[i : i + 8]) for p in paths for i in range(len(p) - 7)}
        n = sum(max(len(p) - 7, 0) for p in paths)
        covered = len(np.unique(np.concatenate(paths))) / helsinki.n_segments
        return len(grams) / n, covered

    (grams_varied, cover_varied), (grams_routed, cover_routed) = spread(varied), spread(routed)
    assert grams_varied > 0.45 and grams_routed < 0.35
    assert cover_varied > 0.8 and cover_varied > cover_routed + 0.15


def test_cruising_turns_by_angle_and_avoids_uturns(helsinki) -> None:  # type: ignore[no-untyped-def]
    g = _Graph(helsinki)
    zones = _zones(g, SimConfig(), np.random.default_rng(0))

    def turns(straight: float) -> tuple[float, float]:
        veh = _Vehicle(g, SimConfig(cruise_straight=straight), np.random.default_rng(2), zones)
        cos, uturns = [], 0
        for a in range(0, helsinki.n_segments, 7):
            path = veh.cruise(a, 120.0)
            assert path[0] == a and len(path) >= 2
            for x, y in itertools.pairwise(path):
                lo, hi = g.succ_offsets[x], g.succ_offsets[x + 1]
                j = lo + int(np.flatnonzero(g.succ[lo:hi] == y)[0])
                cos.append(g.turn_cos[j])
                # a U-turn only where nothing else continues the road
                if g.uturn[j]:
                    uturns += 1
                    assert g.uturn[lo:hi].all()
        return float(np.mean(cos)), uturns / len(cos)

    free, u_free = turns(0.0)
    straight, u_straight = turns(3.0)
    assert straight > free + 0.05  # going straight on is preferred when asked for
    assert u_free < 0.05 and u_straight < 0.05


def test_driver_habits_change_routes(helsinki) -> None:  # type: ignore[no-untyped-def]
    g = _Graph(helsinki)
    cfg = SimConfig(route_noise=0.0, driver_noise=0.5)
    zones = _zones(g, cfg, np.random.default_rng(0))
    a_drv = _Vehicle(g, cfg, np.random.default_rng(1), zones)
    b_drv = _Vehicle(g, cfg, np.random.default_rng(2), zones)
    same = _Vehicle(g, SimConfig(route_noise=0.0), np.random.default_rng(3), zones)
    rng = np.random.default_rng(4)
    differ = 0
    for _ in range(30):
        a, b = (int(x) for x in rng.choice(helsinki.n_segments, size=2, replace=False))
        # without noise a driver always takes one route; two drivers often take two
        assert a_drv.route(a, b) == a_drv.route(a, b)
        assert same.route(a, b) == _Vehicle(g, SimConfig(route_noise=0.0), rng, zones).route(a, b)
        differ += a_drv.route(a, b) != b_drv.route(a, b)
    assert differ >= 5
    with pytest.raises(ConfigError, match="cruise_share"):
        SimConfig(cruise_share=1.5).validate()
