"""Map matching: FMM's toy example, connectivity, property tests, bad input, UBODT files."""

from __future__ import annotations

import ast
import dataclasses
import functools
import itertools
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from roadpred import _core
from roadpred._errors import ConfigError, MatchError
from roadpred.matching import (
    POINT_STATUS,
    MatchConfig,
    MatchResult,
    build_ubodt,
    core_match_options,
    estimate_ubodt,
    load_ubodt,
    match_trips,
    save_ubodt,
    ubodt_cache_info,
    ubodt_cached,
)
from roadpred.network import RoadNetwork, network_from_arrays
from roadpred.trips import read_trips
from tests._matchnet import ALL, SHARED, lattice, toy_network

TOY = SHARED / "fmm_example_data" / "toy_network"
# FMM-exact mode: today's matcher, as FMM scores (its toy example's exact cpaths).
# FMM's example settings (its reverse tolerance is 0: the network's units are not metres).
TOY_CFG = MatchConfig(
    k=4, radius_m=0.4, gps_error_m=0.5, delta_m=3, reverse_tolerance_m=0.0, fmm_exact=True
)
TOY_EXPECTED = {1: [2, 5, 13, 14, 23], 2: [25, 4, 3, 5, 17, 19], 3: [8, 11, 13, 18, 20, 24]}


def needs_toy() -> None:
    if not (TOY / "edges.shp").exists():
        pytest.skip("shared FMM toy data not available")


@functools.cache
def toy() -> RoadNetwork:
    needs_toy()
    return toy_network()


@functools.cache
def grid() -> RoadNetwork:
    return lattice(7, 7, 100.0)


def assert_connected(net: RoadNetwork, res: MatchResult) -> None:
    for p in res:
        idx = net.index_of(p.cpath)
        for a, b in itertools.pairwise(idx):
            assert b in net.successors(int(a)), f"trip {p.trip_id}: {p.cpath} is not connected"
        # Each point's segment sits at its cpath index, in order.
        assert (p.cpath[p.cpath_index] == p.opath).all()
        assert (np.diff(p.cpath_index.astype(np.int64)) >= 0).all()


# ------------------------------------------------------------------------- FMM's toy example


@pytest.mark.parametrize("exact", [True, False])
@pytest.mark.parametrize("name", ["trips.csv", "gps.csv", "gps_timestamps.csv"])
def test_toy_example_reproduces_fmm(name: str, exact: bool) -> None:
    net = toy()
    assert net.n_segments == 30
    cfg = TOY_CFG if exact else dataclasses.replace(TOY_CFG, fmm_exact=False)
    res = match_trips(net, read_trips(TOY / name), cfg)
    got = {int(p.trip_id): p.cpath.tolist() for p in res}
    assert got == TOY_EXPECTED
    assert all(p.status == "end" for p in res)
    assert_connected(net, res)
    s = res.summary()
    assert (s["points"], s["matched"], s["skipped"], s["splits"]) == (17, 17, 0, 0)


def test_toy_expected_file_agrees() -> None:
    needs_toy()
    mr = pd.read_csv(TOY / "mr.txt", sep=";")
    want = {int(r.id): [int(x) for x in r.cpath.split(",")] for r in mr.itertuples()}
    assert want == TOY_EXPECTED


def test_toy_parquet_output(tmp_path: Path) -> None:
    net = toy()
    res = match_trips(net, read_trips(TOY / "gps.csv"), TOY_CFG)
    out = res.to_parquet(tmp_path / "m.parquet")
    tab = pq.read_table(out).to_pandas()
    assert list(tab.columns[:7]) == [
        "trip_id",
        "piece",
        "cpath",
        "opath",
        "point_index",
        "cpath_index",
        "offsets",
    ]
    assert {int(r.trip_id): list(r.cpath) for r in tab.itertuples()} == TOY_EXPECTED
    assert (tab["piece"] == 0).all()
    assert tab["distances"].map(len).sum() == 17


# ------------------------------------------------------------------------- property tests


@st.composite
def paths(draw: Any) -> list[int]:
    """A random drive of 1..8 segments on the lattice without immediate U-turns (dense idx)."""
    net = grid()
    cur = draw(st.integers(0, net.n_segments - 1))
    out = [cur]
    for _ in range(draw(st.integers(0, 7))):
        nxt = [int(b) for b in net.successors(cur) if net.v_idx[b] != net.u_idx[cur]]
        cur = draw(st.sampled_from(nxt))
        out.append(cur)
    return out


def sample(net: RoadNetwork, path: list[int], fracs: list[float]) -> tuple[np.ndarray, np.ndarray]:
    xs, ys = [], []
    for e in path:
        a, b = net.xy[net.geom_offsets[e]], net.xy[net.geom_offsets[e + 1] - 1]
        for f in fracs:
            xs.append(a[0] + f * (b[0] - a[0]))
            ys.append(a[1] + f * (b[1] - a[1]))
    return np.array(xs), np.array(ys)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(path=paths(), fracs=st.sampled_from([[0.25, 0.75], [0.2, 0.5, 0.8], [0.4, 0.6]]))
def test_zero_noise_trace_matches_back_to_its_path(path: list[int], fracs: list[float]) -> None:
    net = grid()
    x, y = sample(net, path, fracs)
    trips = {"trip_id": np.zeros(len(x), dtype=np.int64), "x": x, "y": y}
    res = match_trips(
        net, trips, MatchConfig(k=8, radius_m=30, gps_error_m=5, delta_m=1500), ubodt=grid_ubodt()
    )
    assert len(res) == 1
    (p,) = res
    assert p.cpath.tolist() == net.edge_id[path].tolist()
    assert_connected(net, res)


@functools.cache
def grid_ubodt() -> Any:
    return build_ubodt(grid(), delta_m=1500)


def noisy_trips(n: int, seed: int) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    net = grid()
    rows = []
    for trip in range(n):
        cur = int(rng.integers(net.n_segments))
        path = [cur]
        for _ in range(int(rng.integers(1, 10))):
            cur = int(rng.choice(net.successors(cur)))
            path.append(cur)
        x, y = sample(net, path, [0.3, 0.7])
        x = x + rng.normal(0, 8, len(x))
        y = y + rng.normal(0, 8, len(y))
        rows.append(pd.DataFrame({"trip_id": trip, "x": x, "y": y, "t": np.arange(len(x)) * 5.0}))
    return pd.concat(rows, ignore_index=True)


def test_every_cpath_is_connected_on_noisy_traces() -> None:
    net = grid()
    res = match_trips(net, noisy_trips(80, 1), MatchConfig(radius_m=60, gps_error_m=10))
    assert res.summary()["matched"] == res.summary()["points"]
    assert_connected(net, res)


def test_results_do_not_depend_on_thread_count() -> None:
    net = grid()
    trips = noisy_trips(120, 2)
    cfg1 = MatchConfig(radius_m=60, gps_error_m=10, threads=1)
    cfg2 = MatchConfig(radius_m=60, gps_error_m=10, threads=2)
    a = match_trips(net, trips, cfg1, ubodt=grid_ubodt())
    b = match_trips(net, trips, cfg2, ubodt=grid_ubodt())
    assert a.raw.keys() == b.raw.keys()
    for k in a.raw:
        np.testing.assert_array_equal(a.raw[k], b.raw[k], err_msg=k)
    u1 = build_ubodt(net, delta_m=800, threads=1)
    u2 = build_ubodt(net, delta_m=800, threads=2)
    for s in range(0, 49, 7):
        for t in range(49):
            assert u1.get(s, t) == u2.get(s, t)


# ------------------------------------------------------------------------- bad input


def test_bad_points_are_skipped_and_reported() -> None:
    net = grid()
    trips = pd.DataFrame(
        {
            "trip_id": ["a"] * 7 + ["one"] + ["far"] * 2,
            "x": [20, np.nan, 60, 80, 90, 95, 1e9, 150, 5e4, 5e4],
            "y": [1, 1, 1, 1, np.inf, 1, 1, 1, 5e4, 5e4],
            "t": [0, 1, 2, 2, 3, 1, 5, 0, 0, 1],
        }
    )
    res = match_trips(net, trips, MatchConfig(radius_m=30, gps_error_m=5, sort_by_time=False))
    names = [POINT_STATUS[s] for s in res.status]
    assert names == [
        "matched",
        "bad_coordinate",
        "matched",
        "duplicate_time",
        "bad_coordinate",
        "bad_time",
        "no_candidate",
        "matched",
        "no_candidate",
        "no_candidate",
    ]
    s = res.summary()
    assert (s["points"], s["matched"], s["skipped"], s["trips_matched"]) == (10, 3, 7, 2)
    a, one = list(res)
    assert (a.trip_id, a.points.tolist()) == ("a", [0, 2])
    assert (one.trip_id, len(one.cpath)) == ("one", 1)


def test_thinning_skips_fixes_near_the_previous_kept_one_and_fmm_exact_turns_it_off() -> None:
    # The Rust test's case: the fix at 55 is 5 m behind the one at 60 (without a tolerance
    # the path loops round the block to reach it); at 10 m it and the fix at 66 are thinned,
    # the one at 72 (12 m from 60, the previous kept fix) is kept.
    net = grid()
    trips = {"trip_id": [1] * 6, "x": [20.0, 60.0, 55.0, 66.0, 72.0, 90.0], "y": [1.0] * 6}
    base = {"k": 4, "radius_m": 40.0, "gps_error_m": 10.0, "reverse_tolerance_m": 0.0}
    thin = match_trips(net, trips, MatchConfig(min_step_m=10.0, **base))
    names = [POINT_STATUS[s] for s in thin.status]
    assert names == ["matched", "matched", "thinned", "thinned", "matched", "matched"]
    s = thin.summary()
    assert (s["matched"], s["skipped"], s["skipped_by_reason"]["thinned"]) == (4, 2, 2)
    (piece,) = list(thin)
    assert piece.points.tolist() == [0, 1, 4, 5] and len(piece.cpath) == 1
    for cfg in (MatchConfig(**base), MatchConfig(fmm_exact=True, min_step_m=10.0, **base)):
        (every,) = list(match_trips(net, trips, cfg))
        assert every.points.tolist() == list(range(6)) and len(every.cpath) > 1


def test_empty_input_and_missing_columns() -> None:
    net = grid()
    empty = pd.DataFrame({"trip_id": [], "x": [], "y": []})
    res = match_trips(net, empty)
    assert len(res) == 0 and res.summary()["points"] == 0
    assert res.to_arrow().num_rows == 0
    with pytest.raises(MatchError, match="trip id"):
        match_trips(net, pd.DataFrame({"x": [1.0], "y": [2.0]}))
    with pytest.raises(MatchError, match="lon/lat or x/y"):
        match_trips(net, pd.DataFrame({"trip_id": [1], "a": [1.0]}))
    with pytest.raises(MatchError, match="planar"):
        match_trips(net, pd.DataFrame({"trip_id": [1], "lon": [1.0], "lat": [2.0]}))


def test_unsorted_trips_and_datetimes() -> None:
    net = grid()
    t0 = pd.Timestamp("2024-01-01 08:00:00")
    trips = pd.DataFrame(
        {
            "trip_id": [7, 8, 7, 8, 7],
            "x": [20.0, 400.0, 50.0, 440.0, 80.0],
            "y": [1.0, 301.0, 1.0, 301.0, 1.0],
            "timestamp": [t0 + pd.Timedelta(seconds=s) for s in (0, 0, 5, 5, 10)],
        }
    )
    res = match_trips(net, trips, MatchConfig(radius_m=30, gps_error_m=5))
    assert res.trip_ids.tolist() == [7, 8]
    assert res.input_row.tolist() == [0, 2, 4, 1, 3]
    assert res.vehicle_ids is None
    with_vehicle = trips.assign(vehicle_id=["car-a", "car-b", "car-a", "car-b", "car-a"])
    tab = match_trips(net, with_vehicle, MatchConfig(radius_m=30, gps_error_m=5)).to_arrow()
    assert tab.column_names[:2] == ["trip_id", "vehicle_id"]
    assert tab.column("vehicle_id").to_pylist() == ["car-a", "car-b"]
    assert res.summary()["matched"] == 5
    assert [p.points.tolist() for p in res] == [[0, 1, 2], [0, 1]]


def test_a_gap_splits_into_pieces_and_fallback_joins() -> None:
    net = grid()
    trips = {"trip_id": [1] * 4, "x": [20.0, 60.0, 550.0, 590.0], "y": [1.0] * 4}
    cfg = MatchConfig(radius_m=30, gps_error_m=5, delta_m=200, fmm_exact=True)
    res = match_trips(net, trips, cfg)
    assert [p.status for p in res] == ["unreachable", "end"]
    assert [p.piece for p in res] == [0, 1]
    assert res.summary()["splits"] == 1
    for joined in (
        MatchConfig(radius_m=30, gps_error_m=5, delta_m=200, fallback_delta_m=2000),
        MatchConfig(radius_m=30, gps_error_m=5, delta_m=200),  # the defaults join too
    ):
        res = match_trips(net, trips, joined)
        assert len(res) == 1
        assert len(next(iter(res)).cpath) == 6
        assert_connected(net, res)


def test_speed_bound_splits() -> None:
    net = grid()
    trips = {"trip_id": [1] * 3, "x": [20.0, 60.0, 560.0], "y": [1.0] * 3, "t": [0.0, 1.0, 2.0]}
    res = match_trips(net, trips, MatchConfig(radius_m=30, gps_error_m=5, max_speed_kmh=200))
    assert [p.status for p in res] == ["too_fast", "end"]


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("k", 0),
        ("radius_m", -1.0),
        ("gps_error_m", 0.0),
        ("delta_m", float("nan")),
        ("reverse_tolerance_m", -1.0),
        ("threads", -1),
        ("fallback_delta_m", -1.0),
        ("route_time_weight", 1.5),
        ("heading_weight", -1.0),
        ("route_time_min_gap_m", -1.0),
        ("transition_beta_gap", -0.1),
        ("heading_max_gap_m", float("inf")),
        ("class_prior_weight", -1.0),
        ("sparse_k", -1),
        ("sparse_k", 2000),
        ("sparse_radius_m", -1.0),
        ("sparse_gap_m", float("nan")),
        ("turn_cost_m", -0.1),
        ("posterior_temperature", -1.0),
        ("transition_beta_min_gap_m", -1.0),
        ("transition_beta_max_gap_m", float("nan")),
        ("transition_beta_min_dt_s", -1.0),
        ("emission_huber_m", float("inf")),
        ("transition_beta_per_s", -1.0),
        ("junction_penalty", -0.5),
        ("route_shape_weight", float("nan")),
        ("min_step_m", -1.0),
    ],
)
def test_config_validation(field: str, value: Any) -> None:
    cfg = MatchConfig(**{field: value})
    with pytest.raises(ConfigError, match=field):
        cfg.validate()


def _stub_match_options() -> list[str]:
    """The keys of the ``MatchOptions`` TypedDict in ``_core.pyi``."""
    tree = ast.parse((Path(_core.__file__).parent / "_core.pyi").read_text())
    (cls,) = (n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "MatchOptions")
    return [ast.unparse(n.target) for n in cls.body if isinstance(n, ast.AnnAssign)]


@pytest.mark.parametrize("cfg", [MatchConfig(), MatchConfig(fmm_exact=True)])
def test_core_match_options_are_the_bindings(cfg: MatchConfig) -> None:
    # The options dict, the binding's struct and the stub name the same keys (no drift).
    opts = core_match_options(cfg, grid())
    assert len(set(_core.MATCH_OPTIONS)) == len(_core.MATCH_OPTIONS)
    assert sorted(opts) == sorted(_core.MATCH_OPTIONS)
    assert _stub_match_options() == list(_core.MATCH_OPTIONS)


def test_core_rejects_unknown_missing_and_mistyped_options() -> None:
    net, ub = grid(), grid_ubodt()
    opts = dict(core_match_options(MatchConfig(), net))
    x, y = np.array([1.0, 2.0]), np.array([50.0, 150.0])
    off = np.array([0, 2], dtype=np.uint64)

    def batch(options: dict[str, Any]) -> Any:
        return _core.match_batch(
            net.core, ub, x, y, off, options=options, route_cache_bytes=0, threads=1, chunk=8
        )

    def online(options: dict[str, Any]) -> Any:
        return _core.OnlineMatcher(net.core, ub, options=options, lag=4, keep_segments=0)

    assert len(batch(opts)["status"]) == 2
    online(opts)
    missing = {k: v for k, v in opts.items() if k != "junction_penalty"}
    for call in (batch, online):
        with pytest.raises(ValueError, match="unknown matcher option 'junction_penalti'"):
            call({**missing, "junction_penalti": 0.0})
        with pytest.raises(ValueError, match="'junction_penalty' is missing"):
            call(missing)
        with pytest.raises(TypeError, match=r"MatchOptions\.k"):
            call({**opts, "k": "eight"})
        # A bad value is the core's to reject, and its message names the option.
        with pytest.raises(ValueError, match="radius_m"):
            call({**opts, "radius_m": -1.0})


def test_turn_cost_and_sparse_candidates_act_and_fmm_exact_turns_them_off() -> None:
    # From the street x = 0 heading north to the row y = 300 heading east: every route is 5
    # blocks; the turn cost takes the only one with a single turn (as the Rust test).
    net = grid()
    trips = {"trip_id": [1, 1], "x": [1.0, 350.0], "y": [50.0, 301.0]}
    base = {"radius_m": 40.0, "gps_error_m": 10.0, "reverse_tolerance_m": 0.0}
    plain = next(iter(match_trips(net, trips, MatchConfig(fmm_exact=True, **base))))
    res = match_trips(net, trips, MatchConfig(turn_cost_m=50.0, route_time_min_gap_m=0, **base))
    turned = next(iter(res))
    # The turn-priced searches are counted (one per source segment of the first fix, at least).
    assert res.routes is not None and res.routes["turn_searches"] >= 1
    assert res.routes["turn_lookups"] >= res.routes["turn_searches"]
    assert res.routes["turn_settled"] >= 7
    # each step that searched first made its network lower bound (a backward search)
    assert 1 <= res.routes["turn_bounds"] <= res.routes["turn_searches"]
    assert res.routes["turn_bound_settled"] >= res.routes["turn_bounds"]
    assert len(turned.cpath) == len(plain.cpath) == 7
    idx = net.index_of(turned.cpath)
    heads = [
        tuple(np.round(net.xy[net.geom_offsets[e + 1] - 1] - net.xy[net.geom_offsets[e]]))
        for e in idx
    ]
    assert sum(a != b for a, b in itertools.pairwise(heads)) == 1, heads
    off = MatchConfig(fmm_exact=True, turn_cost_m=50.0, sparse_k=16, sparse_radius_m=500, **base)
    res = match_trips(net, trips, off)
    again = next(iter(res))
    assert again.cpath.tolist() == plain.cpath.tolist()
    assert res.routes is None or res.routes["turn_lookups"] == 0


def test_huber_emission_lets_the_routes_decide_and_fmm_exact_turns_it_off() -> None:
    # Driving east along y = 0, the middle fix 30 m north of it and 25 m east of the street
    # x = 100 (the Rust test's case): the Gaussian takes that street, Huber's tail from 10 m
    # the straight drive.
    net = grid()
    trips = {"trip_id": [1] * 3, "x": [10.0, 125.0, 290.0], "y": [0.0, 30.0, 0.0]}
    base = {"k": 4, "radius_m": 40.0, "gps_error_m": 10.0, "reverse_tolerance_m": 0.0}
    base |= {"uturn_penalty": 0.0, "fallback_delta_m": 0.0}

    def middle_heading(cfg: MatchConfig) -> tuple[float, float]:
        e = net.index_of(next(iter(match_trips(net, trips, cfg))).opath)[1]
        a, b = net.xy[net.geom_offsets[e]], net.xy[net.geom_offsets[e + 1] - 1]
        return tuple(np.round(b - a).tolist())

    assert middle_heading(MatchConfig(**base)) in {(0.0, 100.0), (0.0, -100.0)}
    assert middle_heading(MatchConfig(emission_huber_m=10.0, **base)) == (100.0, 0.0)
    exact = MatchConfig(fmm_exact=True, emission_huber_m=10.0, **base)
    assert middle_heading(exact) in {(0.0, 100.0), (0.0, -100.0)}


def test_route_terms_price_the_junctions_and_the_shape_and_fmm_exact_turns_them_off() -> None:
    # The turn test's two fixes: one 7-segment route through 6 nodes of the 7 x 7 grid, none a
    # corner, so every one is a junction (2 or 3 ways on besides the U-turn): the transition
    # falls by exp(-penalty) per junction, on the same route.
    net = grid()
    trips = {"trip_id": [1, 1], "x": [1.0, 350.0], "y": [50.0, 301.0]}
    base = {"radius_m": 40.0, "gps_error_m": 10.0, "reverse_tolerance_m": 0.0}
    base |= {"turn_cost_m": 50.0, "route_time_min_gap_m": 0.0}

    def matched(cfg: MatchConfig) -> tuple[list[int], float]:
        p = next(iter(match_trips(net, trips, cfg)))
        return p.cpath.tolist(), float(p.tp[1])

    path, tp = matched(MatchConfig(**base))
    priced, tp_priced = matched(MatchConfig(junction_penalty=0.25, **base))
    assert priced == path and len(path) == 7
    assert tp_priced == pytest.approx(tp * np.exp(-0.25 * 6), rel=1e-12)
    # Below route_time_min_gap_m the table's routes are scored, without the penalty.
    far = base | {"route_time_min_gap_m": 1000.0}
    assert matched(MatchConfig(junction_penalty=0.25, **far)) == matched(MatchConfig(**far))
    exact = MatchConfig(fmm_exact=True, junction_penalty=0.25, **base)
    assert matched(exact) == matched(MatchConfig(fmm_exact=True, **base))
    # The route shape: the one candidate per fix (k 1) keeps the route, whose corner (0, 300)
    # is 203 m off the line between the candidates (0, 50) and (350, 300) (the Rust test
    # checks the value).
    one = base | {"k": 1}
    path, tp = matched(MatchConfig(**one))
    shaped, tp_shaped = matched(MatchConfig(route_shape_weight=1.0, **one))
    assert shaped == path
    lateral = 250.0 * 350.0 / np.hypot(350.0, 250.0)
    assert tp_shaped == pytest.approx(tp * np.exp(-lateral / np.hypot(349.0, 251.0)), rel=1e-9)
    exact = MatchConfig(fmm_exact=True, route_shape_weight=1.0, **one)
    assert matched(exact) == matched(MatchConfig(fmm_exact=True, **one))


def test_newson_krumm_time_gate_needs_timestamps_that_far_apart() -> None:
    # A route of 400 m between fixes 341 m apart (the Rust test's case): Newson & Krumm's
    # transition differs from FMM's ratio; gated at 10 s it applies to fixes 30 s apart only.
    net = grid()
    xy = {"trip_id": [1, 1], "x": [50.0, 102.0], "y": [1.0, 340.0]}
    base = {"k": 4, "radius_m": 40.0, "gps_error_m": 10.0, "reverse_tolerance_m": 0.0}
    # FMM's ratio, the default Newson & Krumm by time (and its gates) off
    base |= {"transition_beta_per_s": 0.0, "transition_beta_min_dt_s": 0.0}
    base |= {"transition_beta_min_gap_m": 0.0}

    def tp(cfg: MatchConfig, dt: float | None) -> float:
        trips = xy | ({"t": [0.0, dt]} if dt is not None else {})
        return float(next(iter(match_trips(net, trips, cfg))).tp[1])

    ratio, nk = MatchConfig(**base), MatchConfig(transition_beta_m=100.0, **base)
    gated = dataclasses.replace(nk, transition_beta_min_dt_s=10.0)
    assert tp(nk, 30.0) != tp(ratio, 30.0)
    assert tp(gated, 30.0) == tp(nk, 30.0)
    assert tp(gated, 5.0) == tp(ratio, 5.0)
    assert tp(gated, None) == tp(ratio, None)


def test_default_newson_krumm_needs_timed_fixes_10_s_and_150_m_apart() -> None:
    # The default transition (docs/benchmarks.md, seventh round): Newson & Krumm with a beta
    # of 15 m/s x the seconds between two timed fixes at least 10 s and 150 m apart, FMM's
    # ratio between the others. Fixes 341 m and 130 m apart, routes longer than the line.
    net = grid()
    base = {"k": 4, "radius_m": 40.0, "gps_error_m": 10.0, "reverse_tolerance_m": 0.0}
    default, ratio = MatchConfig(**base), MatchConfig(transition_beta_per_s=0.0, **base)
    assert (default.transition_beta_per_s, default.transition_beta_min_dt_s) == (15.0, 10.0)

    def tp(cfg: MatchConfig, y: float, dt: float | None) -> float:
        trips = {"trip_id": [1, 1], "x": [50.0, 102.0], "y": [1.0, y]}
        trips |= {"t": [0.0, dt]} if dt is not None else {}
        return float(next(iter(match_trips(net, trips, cfg))).tp[1])

    assert tp(default, 340.0, 30.0) != tp(ratio, 340.0, 30.0)
    assert tp(default, 340.0, 5.0) == tp(ratio, 340.0, 5.0)
    assert tp(default, 340.0, None) == tp(ratio, 340.0, None)
    assert tp(default, 120.0, 30.0) == tp(ratio, 120.0, 30.0)
    ungated = dataclasses.replace(default, transition_beta_min_gap_m=0.0)
    assert tp(ungated, 120.0, 30.0) != tp(ratio, 120.0, 30.0)


def test_posterior_decoding_keeps_the_pieces_and_fmm_exact_turns_it_off() -> None:
    # The decoder changes which candidate each fix takes within a piece, never the pieces or
    # the fixes (the Rust tests check the choice against a brute-force posterior).
    net = grid()
    trips = noisy_trips(80, 3)
    base = {"radius_m": 60.0, "gps_error_m": 10.0, "route_time_min_gap_m": 0.0}
    viterbi = match_trips(net, trips, MatchConfig(**base), ubodt=grid_ubodt())
    post = match_trips(
        net, trips, MatchConfig(posterior_temperature=1.0, **base), ubodt=grid_ubodt()
    )
    assert_connected(net, post)
    for k in ("piece_trip", "piece_end", "point_index", "status"):
        np.testing.assert_array_equal(viterbi.raw[k], post.raw[k], err_msg=k)
    assert not np.array_equal(viterbi.raw["opath"], post.raw["opath"]), "no fix changed"
    exact = MatchConfig(fmm_exact=True, **base)
    a = match_trips(net, trips, exact, ubodt=grid_ubodt())
    b = match_trips(
        net, trips, dataclasses.replace(exact, posterior_temperature=1.0), ubodt=grid_ubodt()
    )
    np.testing.assert_array_equal(a.raw["cpath"], b.raw["cpath"])


# ------------------------------------------------------------------------- UBODT files


def test_ubodt_round_trip_and_errors(tmp_path: Path) -> None:
    net = grid()
    ub = build_ubodt(net, delta_m=500)
    assert ub.fingerprint == net.fingerprint and ub.delta_m == 500
    f = save_ubodt(ub, tmp_path / "u.bin")
    back = load_ubodt(net, f, delta_m=500)
    assert back.n_rows == ub.n_rows
    for s in range(0, 49, 5):
        for t in range(49):
            assert back.get(s, t) == ub.get(s, t)
    path = back.path(net.core, 0, 3)
    assert path is not None and len(path) == 3

    with pytest.raises(MatchError, match="delta"):
        load_ubodt(net, f, delta_m=400)
    other = lattice(7, 7, 90.0)
    with pytest.raises(MatchError, match="built for network"):
        load_ubodt(other, f)
    data = f.read_bytes()
    (tmp_path / "cut.bin").write_bytes(data[: len(data) // 2])
    with pytest.raises(MatchError, match="truncated"):
        load_ubodt(net, tmp_path / "cut.bin")
    bad = bytearray(data)
    bad[-30] ^= 0xFF
    (tmp_path / "bad.bin").write_bytes(bytes(bad))
    with pytest.raises(MatchError, match="corrupt"):
        load_ubodt(net, tmp_path / "bad.bin")
    (tmp_path / "junk.bin").write_bytes(b"hello")
    with pytest.raises(MatchError, match="not a roadpred UBODT"):
        load_ubodt(net, tmp_path / "junk.bin")
    with pytest.raises(FileNotFoundError):
        load_ubodt(net, tmp_path / "missing.bin")
    with pytest.raises(MatchError, match="built for network"):
        match_trips(other, {"trip_id": [1], "x": [1.0], "y": [1.0]}, ubodt=ub)


def test_ubodt_cache_reuses_and_rebuilds(tmp_path: Path) -> None:
    net = grid()
    a = ubodt_cached(net, delta_m=300, cache_dir=tmp_path)
    (f,) = tmp_path.glob("ubodt-*.bin")
    inode = f.stat().st_ino
    b = ubodt_cached(net, delta_m=300, cache_dir=tmp_path)
    # Reused (same file; its mtime now records the last use, for eviction), memory-mapped.
    assert f.stat().st_ino == inode and b.n_rows == a.n_rows and b.mapped
    ubodt_cached(net, delta_m=400, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("ubodt-*.bin"))) == 2
    f.write_bytes(f.read_bytes()[:100])
    c = ubodt_cached(net, delta_m=300, cache_dir=tmp_path)
    assert c.n_rows == a.n_rows
    assert load_ubodt(net, f, delta_m=300).n_rows == a.n_rows


# ------------------------------------------------------------------------- UBODT modes


@pytest.mark.parametrize("mode", ["table", "on_demand"])
def test_toy_example_exact_cpaths_in_both_modes(mode: str) -> None:
    net = toy()
    cfg = dataclasses.replace(TOY_CFG, ubodt_mode=mode)
    res = match_trips(net, read_trips(TOY / "gps.csv"), cfg)
    assert {int(p.trip_id): p.cpath.tolist() for p in res} == TOY_EXPECTED
    assert res.ubodt is not None and res.ubodt["mode"] == mode
    assert res.summary()["ubodt"]["mode"] == mode


def random_network(seed: int) -> RoadNetwork:
    """A jittered grid: streets dropped at random, some one-way, curved (longer than straight)."""
    rng = np.random.default_rng(seed)
    w, h, step = int(rng.integers(3, 9)), int(rng.integers(3, 9)), 100.0
    pos = np.stack(
        [np.tile(np.arange(w), h), np.repeat(np.arange(h), w)], axis=1
    ) * step + rng.uniform(-15, 15, (w * h, 2))
    src, dst, coords = [], [], []
    for a in range(w * h):
        for b in ([a + 1] if a % w + 1 < w else []) + ([a + w] if a // w + 1 < h else []):
            if rng.random() < 0.15:
                continue
            r = rng.random()
            dirs = [(a, b), (b, a)] if r < 0.6 else [(a, b)] if r < 0.8 else [(b, a)]
            bend = (pos[a] + pos[b]) / 2 + rng.uniform(-20, 20, 2)
            for s, t in dirs:
                src.append(s)
                dst.append(t)
                coords += [pos[s], bend, pos[t]]
    n = len(src)
    return network_from_arrays(
        edge_id=np.arange(1, n + 1) * 3,
        u=np.array(src),
        v=np.array(dst),
        geom_offsets=np.arange(0, 3 * n + 1, 3),
        coords=np.array(coords, dtype=np.float64),
        planar=True,
        config=ALL,
    )


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**32 - 1),
    delta=st.floats(120.0, 900.0),
    k=st.integers(1, 8),
    fallback=st.booleans(),
)
def test_on_demand_equals_the_table_on_random_networks(
    seed: int, delta: float, k: int, fallback: bool
) -> None:
    net = random_network(seed)
    rng = np.random.default_rng(seed + 1)
    n = int(rng.integers(1, 60))
    lo, hi = net.xy.min(axis=0), net.xy.max(axis=0)
    start = rng.uniform(lo, hi, (8, 2))
    steps = rng.normal(0, 40, (8, n, 2)).cumsum(axis=1) + start[:, None, :]
    trips = {
        "trip_id": np.repeat(np.arange(8), n),
        "x": steps[..., 0].ravel(),
        "y": steps[..., 1].ravel(),
    }
    base = MatchConfig(
        k=k,
        radius_m=80,
        gps_error_m=20,
        delta_m=delta,
        fallback_delta_m=2 * delta if fallback else 0.0,
    )
    a = match_trips(net, trips, dataclasses.replace(base, ubodt_mode="table"))
    b = match_trips(net, trips, dataclasses.replace(base, ubodt_mode="on_demand"))
    assert a.ubodt is not None and b.ubodt is not None
    assert (a.ubodt["mode"], b.ubodt["mode"]) == ("table", "on_demand")
    assert a.raw.keys() == b.raw.keys()
    for key in a.raw:
        np.testing.assert_array_equal(a.raw[key], b.raw[key], err_msg=key)
    # On demand computed rows for some of the sources only, never more than the table holds.
    assert b.ubodt["sources"] <= net.n_nodes and b.ubodt["rows"] <= a.ubodt["rows"]
    assert_connected(net, b)


def test_auto_mode_rule_and_report(tmp_path: Path) -> None:
    net = grid()  # 49 nodes
    small = {"trip_id": [1, 1], "x": [110.0, 190.0], "y": [2.0, 3.0]}
    cfg = MatchConfig(k=2, radius_m=30, gps_error_m=10, delta_m=300)
    r = match_trips(net, small, cfg, cache_dir=tmp_path)
    assert r.ubodt is not None and r.ubodt["mode"] == "on_demand"
    assert "points x k" in r.ubodt["reason"] and not list(tmp_path.glob("ubodt-*.bin"))
    big = noisy_trips(40, 3)
    r = match_trips(net, big, cfg, cache_dir=tmp_path)
    assert r.ubodt is not None and r.ubodt["mode"] == "table" and r.ubodt["mapped"]
    assert "candidate end nodes" in r.ubodt["reason"]
    # Now a table is cached: auto takes it even for the small job.
    r = match_trips(net, small, cfg, cache_dir=tmp_path)
    assert r.ubodt is not None and r.ubodt["mode"] == "table"
    assert r.ubodt["reason"].startswith("a cached table")
    r = match_trips(net, big, dataclasses.replace(cfg, ubodt_mode="on_demand"))
    assert r.ubodt is not None and r.ubodt["mode"] == "on_demand"
    with pytest.raises(ConfigError, match="ubodt_mode"):
        MatchConfig(ubodt_mode="lazy").validate()


def test_ubodt_cache_keeps_the_most_recent_and_cleans_killed_builds(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    import os
    import socket

    net = grid()
    dead = tmp_path / f".ubodt-build.{socket.gethostname()}.999999999.1.tmp"
    dead.mkdir()
    (dead / "x.bin").write_bytes(b"\0" * 1000)
    live = tmp_path / f".ubodt-build.{socket.gethostname()}.{os.getpid()}.2.tmp"
    live.mkdir()
    info = ubodt_cache_info(tmp_path)
    assert [s["path"] for s in info["stale_build_folders"]] == [dead.name]
    for d in (200, 300, 400):
        ubodt_cached(net, delta_m=d, cache_dir=tmp_path, keep=2)
    assert not dead.exists() and live.exists()
    assert "killed UBODT build" in caplog.text and "ubodt_cache_keep" in caplog.text
    info = ubodt_cache_info(tmp_path)
    assert sorted(t["delta_m"] for t in info["ubodt_tables"]) == [300.0, 400.0]
    assert info["ubodt_bytes"] == sum(t["bytes"] for t in info["ubodt_tables"])
    # Using the older table makes it the most recent: the next build evicts 400, not 300.
    ubodt_cached(net, delta_m=300, cache_dir=tmp_path, keep=2)
    ubodt_cached(net, delta_m=500, cache_dir=tmp_path, keep=2)
    info = ubodt_cache_info(tmp_path)
    assert sorted(t["delta_m"] for t in info["ubodt_tables"]) == [300.0, 500.0]


def test_ubodt_size_is_estimated_and_refused_above_the_limit(tmp_path: Path) -> None:
    net = grid()
    est = estimate_ubodt(net, delta_m=1e9)
    assert est.rows == 49 * 48  # every node reaches every other; all 49 sources sampled
    ub = build_ubodt(net, delta_m=1e9)
    assert abs(est.bytes - ub.memory_bytes) / ub.memory_bytes < 0.05
    trips = noisy_trips(5, 4)
    cfg = MatchConfig(delta_m=1e9, ubodt_max_gb=1e-5, ubodt_mode="table")
    with pytest.raises(MatchError, match=r"would take .* GB .* ubodt_max_gb"):
        match_trips(net, trips, cfg, cache_dir=tmp_path)
    assert not list(tmp_path.iterdir())
    with pytest.raises(MatchError, match="on-demand"):
        match_trips(net, trips, dataclasses.replace(cfg, ubodt_mode="on_demand", ubodt_max_gb=1e-7))
    ok = match_trips(net, trips, dataclasses.replace(cfg, ubodt_max_gb=0), cache_dir=tmp_path)
    assert ok.ubodt is not None and ok.ubodt["rows"] == 49 * 48


# ------------------------------------------------------------------------- command line


def roadpred_cli(*args: str) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "roadpred", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


def test_cli_match_toy(tmp_path: Path) -> None:
    net = toy()
    net.save(tmp_path / "toy")
    out = tmp_path / "m.parquet"
    toy_opts = ["--k", "4", "--radius-m", "0.4", "--gps-error-m", "0.5", "--delta-m", "3"]
    r = roadpred_cli(
        "match", str(tmp_path / "toy"), str(TOY / "gps_timestamps.csv"), "-o", str(out), *toy_opts
    )
    assert r.returncode == 0, r.stderr
    assert "points 17, matched 17, skipped 0" in r.stdout and "splits 0" in r.stdout
    tab = pq.read_table(out).to_pandas()
    assert {int(row.trip_id): list(row.cpath) for row in tab.itertuples()} == TOY_EXPECTED
    assert len(list((tmp_path / "toy").glob("ubodt-*.bin"))) == 1
    assert "ubodt: table" in r.stdout
    r = roadpred_cli("network", "info", str(tmp_path / "toy"))
    assert r.returncode == 0, r.stderr
    assert "UBODT tables: 1 (3 m:" in r.stdout
    (table,) = (tmp_path / "toy").glob("ubodt-*.bin")
    r = roadpred_cli("network", "info", str(tmp_path / "toy"), "--verify")
    assert r.returncode == 0 and f"{table.name}: ok" in r.stdout, r.stderr
    good = table.read_bytes()
    bad = bytearray(good)
    bad[4096 + 10] ^= 1  # a row byte
    table.write_bytes(bytes(bad))
    r = roadpred_cli("network", "info", str(tmp_path / "toy"), "--verify")
    assert r.returncode == 1 and "checksum mismatch" in r.stdout and "corrupt UBODT" in r.stderr
    table.write_bytes(good)
    r = roadpred_cli(
        "match", str(tmp_path / "toy"), str(TOY / "gps_timestamps.csv"), "-o", str(out),
        *toy_opts[:-1], "1e9", "--ubodt-mode", "table", "--ubodt-max-gb", "1e-6",
    )  # fmt: skip
    assert r.returncode == 1 and "would take" in r.stderr and "Traceback" not in r.stderr

    r = roadpred_cli(
        "match", str(tmp_path / "toy"), str(TOY / "gps.csv"), "-o", str(out), "--k", "0"
    )
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    assert r.returncode == 1 and len(lines) == 1 and "--k 0 is invalid" in lines[0]
    r = roadpred_cli("match", str(tmp_path / "toy"), str(tmp_path / "nope.csv"), "-o", str(out))
    assert r.returncode == 1 and "nope.csv" in r.stderr and "Traceback" not in r.stderr


# ------------------------------------------------------------------------- real ground truth

KUBICKA_PINNED = [
    # track, rate (s), min precision, min recall (measured 0.9994/0.9998, 1.0/0.9998, 0.991/0.990,
    # 0.980/1.0, 0.988/1.0 with FMM's defaults; see docs/benchmarks.md)
    ("00000000", 1, 0.99, 0.99),
    ("00000000", 30, 0.99, 0.99),
    ("00000000", 60, 0.98, 0.98),
    ("00000003", 30, 0.97, 0.99),
    ("00000003", 60, 0.97, 0.99),
]


@pytest.mark.parametrize("track", sorted({t for t, *_ in KUBICKA_PINNED}))
def test_kubicka_tracks_match_their_true_routes(track: str) -> None:
    from benchmarks.bench_match_accuracy import KUBICKA, kubicka_track

    if not (KUBICKA / track).exists():
        pytest.skip("shared Kubicka data not available")
    pins = [(r, p, c) for t, r, p, c in KUBICKA_PINNED if t == track]
    cfgs = {
        (mode, r): MatchConfig(delta_m=1000.0 if r == 1 else 3000.0, fmm_exact=mode == "fmm")
        for r, _, _ in pins
        for mode in ("fmm", "defaults")
    }
    rows = {(row["variant"], row["rate_s"]): row for row in kubicka_track(track, cfgs)}
    for (mode, rate), row in rows.items():
        _, min_p, min_r = next(p for p in pins if p[0] == rate)
        assert row["precision"] >= min_p and row["recall"] >= min_r, (mode, row)


def test_kubicka_subsample_keeps_each_window_s_first_fix_and_the_track_s_last() -> None:
    from benchmarks.bench_match_accuracy import subsample

    t = np.array([0.0, 10.0, 29.0, 30.0, 45.0, 61.0, 75.0])
    # one fix per 30 s window: 0, 30, 61; the protocol keeps the last fix (75) too
    assert subsample(t, 30).tolist() == [True, False, False, True, False, True, True]
    assert subsample(t, 30, keep_last=False).tolist() == [
        True, False, False, True, False, True, False,
    ]  # fmt: skip
    # a last fix that opens its own window is kept either way, and kept once
    assert subsample(t[:6], 30).tolist() == subsample(t[:6], 30, keep_last=False).tolist()
    assert subsample(t[:6], 30).sum() == 3
    # windows count from the first fix, not from zero
    assert subsample(t + 15.0, 30).tolist() == subsample(t, 30).tolist()
    # at 1 Hz every fix stays; a one-fix track is its own first and last fix
    assert subsample(t, 1).all() and subsample(t, 1, keep_last=False).all()
    assert subsample(np.array([5.0]), 60).tolist() == [True]
    assert subsample(np.array([]), 60).tolist() == []


def test_kubicka_unobserved_route_is_cut_at_the_first_and_last_fix() -> None:
    from benchmarks.bench_match_accuracy import _unobserved

    # a route east along the equator over nodes 0..5 (1 km apart), then back over arc 0's
    # twin: arcs 0..4 are 0->1 .. 4->5, arc 5 is 1->0
    nodes = np.array([[0.009 * i, 0.0] for i in range(6)])
    arcs = np.array([[i, i + 1] for i in range(5)] + [[1, 0]])
    arc_len = np.full(6, 1000.0)
    # the first fix on arc 1, the last on arc 3: arc 0 is before, arc 4 (and 5) after; an
    # arc driven on both sides of the fixes is unobserved on neither
    pts = np.array([[0.0135, 0.0001], [0.0315, -0.0001]])
    assert _unobserved([0, 1, 2, 3, 4], nodes, arcs, arc_len, pts) == (1000.0, 1000.0)
    assert _unobserved([0, 1, 2, 3, 4, 5], nodes, arcs, arc_len, pts) == (1000.0, 2000.0)
    assert _unobserved([0, 1, 2, 3, 4, 0], nodes, arcs, arc_len, pts) == (0.0, 1000.0)
    # fixes at both ends of the route: nothing unobserved
    ends = np.array([[0.0, 0.0], [0.045, 0.0]])
    assert _unobserved([0, 1, 2, 3, 4], nodes, arcs, arc_len, ends) == (0.0, 0.0)


def test_output_carries_each_matched_fix_time() -> None:
    net = grid()
    trips = pd.DataFrame(
        {
            "trip_id": ["a"] * 4 + ["b"] * 2,
            "x": [20.0, np.nan, 60.0, 80.0, 150.0, 5e4],
            "y": [1.0, 1.0, 1.0, 1.0, 1.0, 5e4],
            "t": [100.0, 101.0, 102.0, 107.0, 50.0, 51.0],
        }
    )
    tab = match_trips(net, trips, MatchConfig(radius_m=30, gps_error_m=5)).to_arrow()
    got = dict(zip(tab.column("trip_id").to_pylist(), tab.column("t").to_pylist(), strict=True))
    # the skipped fixes (no coordinate; no road within 30 m) leave their times out
    assert got == {"a": [100.0, 102.0, 107.0], "b": [50.0]}
    assert [len(t) for t in got.values()] == [len(p) for p in tab.column("point_index").to_pylist()]
    untimed = trips.drop(columns="t")
    assert "t" not in match_trips(net, untimed, MatchConfig(radius_m=30)).to_arrow().column_names


@pytest.mark.parametrize("unit", ["s", "ms", "us", "ns"])
def test_datetime_times_are_read_as_seconds(unit: str) -> None:
    """`gps clean` writes timestamp[ms]: its fixes' times (and the speed bound) are in seconds,
    whatever the datetime unit, not in ticks of the unit."""
    net = grid()
    t0 = pd.Timestamp("2008-02-02 16:00:00", tz="UTC")
    t = pd.Series([t0 + pd.Timedelta(seconds=s) for s in (0, 2, 4)]).astype(
        f"datetime64[{unit}, UTC]"
    )
    trips = pd.DataFrame({"trip_id": [1] * 3, "x": [20.0, 60.0, 100.0], "y": [1.0] * 3, "t": t})
    tab = match_trips(net, trips, MatchConfig(radius_m=30, gps_error_m=5)).to_arrow()
    first = t0.timestamp()
    assert tab.column("t").to_pylist() == [[first, first + 2.0, first + 4.0]]
    # 40 m in 2 s is 72 km/h: a 50 km/h bound cuts every step when the times are in seconds
    cut = match_trips(net, trips, MatchConfig(radius_m=30, gps_error_m=5, max_speed_kmh=50))
    assert len(cut) != 1 or len(cut.to_arrow().column("cpath").to_pylist()[0]) < 2


def test_epoch_millisecond_numbers_are_read_as_gps_import_reads_them() -> None:
    """Integer epoch ms were taken for seconds (10 s apart read as 10,000 s): on audit9's
    Montevideo trips 10 of 61 pieces got another cpath. Above 1e11 they are ms, as in
    `gps import` and `gps clean`; smaller numbers (FMM's, epoch seconds) stay seconds."""
    net = grid()
    first = pd.Timestamp("2008-02-02 16:00:00", tz="UTC").timestamp()
    xy = {"trip_id": [1] * 3, "x": [20.0, 60.0, 100.0], "y": [1.0] * 3}
    for t in ([first, first + 2, first + 4], [7.0, 9.0, 11.0]):
        for scale, kind in ((1, "int64"), (1000, "int64"), (1000, "str")):
            col = pd.Series(np.round(np.array(t) * scale)).astype("int64")
            trips = pd.DataFrame({**xy, "t": col.astype(kind)})
            tab = match_trips(net, trips, MatchConfig(radius_m=30, gps_error_m=5)).to_arrow()
            want = t if t[0] > 1e8 or scale == 1 else [x * 1000 for x in t]
            assert tab.column("t").to_pylist() == [want], (t, scale, kind)
