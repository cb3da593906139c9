"""Online matching against the batch matcher on simulated traces (the Rust tests cover the
lattice; this checks the Python front and the binding on a real lon/lat network)."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from roadpred._errors import ConfigError
from roadpred.matching import MatchConfig, match_trips, ubodt_cached
from roadpred.online import OnlineConfig, OnlineMatcher
from roadpred.serve.sample import sample_network
from roadpred.simulate import SimConfig, simulate_fleet


@pytest.fixture(scope="module")
def fleet():  # type: ignore[no-untyped-def]
    net = sample_network()
    sim = simulate_fleet(net, SimConfig(vehicles=4, hours=0.3, interval_s=10.0, seed=3))
    return net, sim.trips


def _batch_pieces(net, trips: pd.DataFrame, cfg: MatchConfig) -> dict[object, list[list[int]]]:  # type: ignore[no-untyped-def]
    res = match_trips(net, trips, cfg)
    out: dict[object, list[list[int]]] = {}
    for p in res:
        out.setdefault(p.trip_id, []).append(list(net.index_of(p.cpath)))
    return out


@pytest.mark.parametrize("fmm_exact", [False, True], ids=["defaults", "fmm_exact"])
@pytest.mark.parametrize("lag", [4096, 4])
def test_online_path_equals_batch_path(fleet, lag: int, fmm_exact: bool) -> None:  # type: ignore[no-untyped-def]
    net, trips = fleet
    # The same MatchConfig for both: its default transition terms (U-turn penalty, route time,
    # fallback search), or FMM exactly.
    cfg = MatchConfig(radius_m=100.0, gps_error_m=15.0, max_speed_kmh=150.0, fmm_exact=fmm_exact)
    batch = _batch_pieces(net, trips, cfg)
    om = OnlineMatcher(
        net,
        ubodt_cached(net, delta_m=cfg.delta_m, cache_dir=None),
        config=cfg,
        online=OnlineConfig(lag=lag, keep_segments=0),
    )
    n_forced = n_same = 0
    for tid, g in trips.groupby("trip_id", sort=True):
        tr = om.trace()
        t = (g["t"] - g["t"].iloc[0]).dt.total_seconds().to_numpy()
        for i in range(len(g)):  # one fix per call, as a live vehicle sends them
            tr.push(g["lon"].to_numpy()[i : i + 1], g["lat"].to_numpy()[i : i + 1], t[i : i + 1])
        forced = tr.forced
        raw = tr.finish()
        off = raw["piece_cpath_offsets"]
        online = [raw["cpath"][off[i] : off[i + 1]].tolist() for i in range(len(off) - 1)]
        same = online == batch.get(tid, [])
        if forced == 0:
            assert same, f"trip {tid}: nothing forced, yet online {online} != batch"
        n_forced += forced > 0
        n_same += same
    n = trips["trip_id"].nunique()
    if lag > 1000:
        assert n_forced == 0 and n_same == n
    else:
        assert n_same >= 0.8 * n, (n_same, n, n_forced)


def test_current_path_is_connected_and_bounded(fleet) -> None:  # type: ignore[no-untyped-def]
    net, trips = fleet
    cfg = MatchConfig(radius_m=100.0, gps_error_m=15.0)
    om = OnlineMatcher(
        net,
        ubodt_cached(net, delta_m=cfg.delta_m, cache_dir=None),
        config=cfg,
        online=OnlineConfig(lag=3, keep_segments=8),
    )
    tr = om.trace()
    for lon, lat in zip(trips["lon"], trips["lat"], strict=True):
        tr.push(np.array([lon]), np.array([lat]))
        cp, decided = tr.cpath()
        assert decided <= len(cp) <= 2 * 8 + 40
        for a, b in itertools.pairwise(cp):
            assert net.v_idx[a] == net.u_idx[b]
    assert tr.n_points == len(trips)
    with pytest.raises(ConfigError, match="lag"):
        OnlineConfig(lag=0).validate()


def test_online_rejects_posterior_decoding(fleet) -> None:  # type: ignore[no-untyped-def]
    from roadpred._errors import MatchError

    net, _ = fleet
    ub = ubodt_cached(net, delta_m=1000.0, cache_dir=None)
    with pytest.raises(MatchError, match=r"posterior_temperature.*batch matching only"):
        OnlineMatcher(net, ub, config=MatchConfig(posterior_temperature=1.0))


def test_online_rejects_a_foreign_ubodt(fleet, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from roadpred._errors import MatchError

    net, _ = fleet
    other = sample_network(4, 4)
    with pytest.raises(MatchError, match="another network"):
        OnlineMatcher(net, ubodt_cached(other, delta_m=1000.0, cache_dir=None))
