"""A simulated taxi fleet on a real road network: the built-in default data.

Each vehicle drives a shift made of *trips* (periods of continuous driving, separated by breaks
without GPS); a trip is a chain of *legs* between origins and destinations drawn mostly from a few
popular zones, with short dwells at each destination. A leg's route is the fastest path in the
segment graph under a per-leg random perturbation of every segment's travel time and a road-class
preference, so routes are plausible but not all shortest. Speeds follow the road class (capped
by the speed limit) with per-vehicle and per-segment noise. GPS fixes are taken every
``interval_s`` with Gaussian noise, occasional far outliers, dropouts and duplicated fixes, so
that cleaning and matching are exercised; the true segment of every fix and the true segment path
of every trip are written beside the GPS so the pipeline can be scored end to end.

Output directory (written atomically by :func:`simulate`):

- ``trips.parquet``: the trips schema of :mod:`roadpred.trips` (``trip_id, vehicle_id, t, lon,
  lat``), one trip per period of continuous driving.
- ``truth.parquet``: one row per trip: ``trip_id, vehicle_id, path`` (list of external segment
  ids, consecutive ones are successors in the network), and per fix, aligned with the trip's
  rows of ``trips.parquet`` in order: ``fix_t``, ``fix_segment`` (external id), ``fix_offset_m``
  (metres along that segment), ``fix_lon``, ``fix_lat`` (true position) and ``fix_kind`` (0 fix,
  1 injected outlier, 2 duplicated fix). :func:`read_truth` returns both as flat tables.
- ``config.json``: the :class:`SimConfig`, the network's fingerprint and counts.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.parquet as pq

from roadpred._errors import ConfigError, NetworkError
from roadpred._io import atomic_path, write_json
from roadpred._lazy import LazyModule
from roadpred.config import check, option
from roadpred.network import RoadNetwork
from roadpred.trips import trips_schema

if TYPE_CHECKING:
    import pandas as pd
else:
    pd = LazyModule("pandas")

__all__ = [
    "KIND_DUPLICATE",
    "KIND_FIX",
    "KIND_OUTLIER",
    "SimConfig",
    "SimResult",
    "attach_truth",
    "read_truth",
    "simulate",
    "simulate_fleet",
]

Float64 = npt.NDArray[np.float64]
Int64 = npt.NDArray[np.int64]

#: Free-flow speed (km/h) by OSM road class; *_link classes use 80 % of their road's speed.
CLASS_SPEED_KMH = {
    "motorway": 90.0,
    "trunk": 70.0,
    "primary": 50.0,
    "secondary": 45.0,
    "tertiary": 40.0,
    "unclassified": 30.0,
    "residential": 25.0,
    "living_street": 12.0,
    "service": 15.0,
    "road": 25.0,
}
#: Route cost factor by road class (drivers prefer main roads), raised to ``class_preference``.
CLASS_COST = {
    "motorway": 0.8,
    "trunk": 0.85,
    "primary": 0.9,
    "secondary": 0.95,
    "tertiary": 1.0,
    "unclassified": 1.1,
    "residential": 1.25,
    "living_street": 1.6,
    "service": 1.8,
    "road": 1.2,
}

#: ``kind`` of a simulated fix (``fixes.kind``, ``fix_kind``): a plain fix, an injected far
#: outlier, or the second report of a duplicated fix
KIND_FIX, KIND_OUTLIER, KIND_DUPLICATE = 0, 1, 2


@dataclass
class SimConfig:
    """Options of ``roadpred simulate``."""

    vehicles: int = option(20, "number of vehicles (one shift each)")
    hours: float = option(2.0, "length of each vehicle's shift (hours)")
    interval_s: float = option(15.0, "GPS sampling interval (seconds, 1 .. 180)")
    seed: int = option(0, "random seed (the output is a pure function of seed and network)")
    start: str = option("2024-05-06T07:00:00Z", "shift start (ISO 8601, UTC if no offset)")
    start_spread_min: float = option(20.0, "vehicles start uniformly within this many minutes")
    trip_minutes: float = option(30.0, "mean driving time of one trip (minutes)")
    break_minutes: float = option(15.0, "mean break between trips, without GPS (minutes)")
    n_zones: int = option(4, "number of popular zones where legs start and end")
    zone_radius_m: float = option(200.0, "radius of a zone (metres)")
    zone_share: float = option(0.85, "share of destinations drawn from zones (rest: anywhere)")
    min_leg_m: float = option(300.0, "shortest leg (route length, metres)")
    dwell_max_s: float = option(60.0, "longest stop at a destination (uniform 0 .. this)")
    cruise_share: float = option(
        0.0,
        "share of legs driven cruising (a vacant taxi looking for a fare: at each junction a "
        "successor drawn by its turn angle) instead of routed to a destination",
    )
    cruise_minutes: float = option(3.0, "mean driving time of a cruising leg (minutes)")
    cruise_straight: float = option(
        1.5,
        "cruising: preference for going straight on (successor weight exp(k cos(turn angle)); "
        "0 = every turn alike)",
    )
    route_noise: float = option(0.35, "sigma of the per-leg log-normal perturbation of costs")
    driver_noise: float = option(
        0.0,
        "sigma of each driver's own log-normal perturbation of every segment's cost and of the "
        "road-class preference, kept for the whole shift (habits; 0 = all drivers alike)",
    )
    class_preference: float = option(1.0, "strength of the road-class preference (0 = none)")
    uturn_penalty_s: float = option(30.0, "extra route cost of a U-turn (seconds)")
    speed_noise: float = option(0.15, "sigma of the log-normal speed noise per segment")
    gps_sigma_m: float = option(5.0, "GPS noise, standard deviation per axis (metres)")
    outlier_prob: float = option(0.003, "probability that a fix is a far outlier")
    outlier_min_m: float = option(800.0, "smallest outlier displacement (metres)")
    outlier_max_m: float = option(3000.0, "largest outlier displacement (metres)")
    dropout_prob: float = option(0.005, "probability that a GPS dropout starts at a fix")
    dropout_max_fixes: int = option(8, "longest dropout (fixes lost)")
    duplicate_prob: float = option(0.005, "probability that a fix is reported twice")

    def validate(self) -> None:
        check(self.vehicles >= 1, "vehicles", self.vehicles, ">= 1")
        check(0 < self.hours <= 48, "hours", self.hours, "in (0, 48]")
        check(1.0 <= self.interval_s <= 180.0, "interval_s", self.interval_s, "in [1, 180] s")
        check(self.seed >= 0, "seed", self.seed, ">= 0")
        try:
            pd.Timestamp(self.start)
        except ValueError:
            check(False, "start", self.start, "an ISO 8601 date-time")
        check(self.start_spread_min >= 0, "start_spread_min", self.start_spread_min, ">= 0")
        check(self.trip_minutes > 0, "trip_minutes", self.trip_minutes, "> 0")
        check(self.break_minutes >= 0, "break_minutes", self.break_minutes, ">= 0")
        check(self.n_zones >= 1, "n_zones", self.n_zones, ">= 1")
        check(self.zone_radius_m > 0, "zone_radius_m", self.zone_radius_m, "> 0")
        check(0 <= self.zone_share <= 1, "zone_share", self.zone_share, "in [0, 1]")
        check(self.min_leg_m >= 0, "min_leg_m", self.min_leg_m, ">= 0")
        check(self.dwell_max_s >= 0, "dwell_max_s", self.dwell_max_s, ">= 0")
        check(0 <= self.cruise_share <= 1, "cruise_share", self.cruise_share, "in [0, 1]")
        check(self.cruise_minutes > 0, "cruise_minutes", self.cruise_minutes, "> 0")
        check(self.cruise_straight >= 0, "cruise_straight", self.cruise_straight, ">= 0")
        check(self.route_noise >= 0, "route_noise", self.route_noise, ">= 0")
        check(self.driver_noise >= 0, "driver_noise", self.driver_noise, ">= 0")
        check(self.class_preference >= 0, "class_preference", self.class_preference, ">= 0")
        check(self.uturn_penalty_s >= 0, "uturn_penalty_s", self.uturn_penalty_s, ">= 0")
        check(0 <= self.speed_noise <= 1, "speed_noise", self.speed_noise, "in [0, 1]")
        check(self.gps_sigma_m >= 0, "gps_sigma_m", self.gps_sigma_m, ">= 0")
        for name in ("outlier_prob", "dropout_prob", "duplicate_prob"):
            v = getattr(self, name)
            check(0 <= v < 0.5, name, v, "in [0, 0.5)")
        check(
            0 < self.outlier_min_m <= self.outlier_max_m,
            "outlier_min_m",
            self.outlier_min_m,
            "> 0 and <= outlier_max_m",
        )
        check(self.dropout_max_fixes >= 1, "dropout_max_fixes", self.dropout_max_fixes, ">= 1")


@dataclass
class SimResult:
    """A simulated fleet: GPS fixes (trips schema), truth per trip and per fix."""

    trips: pd.DataFrame
    paths: pd.DataFrame  # trip_id, vehicle_id, path (list of external segment ids)
    fixes: pd.DataFrame  # trip_id, t, segment, offset_m, lon, lat, kind (aligned with trips)
    info: dict[str, Any]


# --------------------------------------------------------------------------- network helpers


class _Graph:
    """Segment-graph arrays the simulator needs, computed once per network."""

    def __init__(self, net: RoadNetwork) -> None:
        if net.n_segments < 2:
            raise NetworkError("simulate: the network needs at least two segments")
        self.net = net
        n = net.n_segments
        off = net.geom_offsets.astype(np.int64)
        xy = net.xy
        seg_of_vertex = np.repeat(np.arange(n), np.diff(off))
        step = np.r_[0.0, np.hypot(*(xy[1:] - xy[:-1]).T)]
        step[off[:-1]] = 0.0  # first vertex of each segment
        cum = np.cumsum(step)
        self.vert_d = cum - cum[off[:-1]][seg_of_vertex]  # distance along own segment
        self.len_m = self.vert_d[off[1:] - 1].copy()  # metric (projected) polyline length
        self.len_m = np.maximum(self.len_m, 0.01)
        # one increasing key over all vertices: segment base + distance (1 m gap between segments)
        self.base = np.r_[0.0, np.cumsum(self.len_m + 1.0)[:-1]]
        self.key = self.base[seg_of_vertex] + self.vert_d
        self.off = off
        mid = self.point(np.arange(n), self.len_m / 2)
        self.mid = mid
        hw = np.array([str(h) for h in net.highway], dtype=object)
        base_hw = np.array([h.removesuffix("_link") for h in hw], dtype=object)
        speed = np.array([CLASS_SPEED_KMH.get(h, 25.0) for h in base_hw])
        speed = np.where([h.endswith("_link") for h in hw], 0.8 * speed, speed)
        limit = net.maxspeed_kmh
        speed = np.where(np.isfinite(limit) & (limit > 0), np.minimum(speed, limit), speed)
        self.speed_ms = speed / 3.6
        self.class_cost = np.array([CLASS_COST.get(h, 1.2) for h in base_hw])
        # successor CSR (a -> b); U-turn entries: b is a reversed
        so = net.succ_offsets.astype(np.int64)
        self.succ_offsets = so
        self.succ = net.succ.astype(np.int64)
        src = np.repeat(np.arange(n), np.diff(so))
        self.src = src
        self.uturn = (net.u_idx[self.succ] == net.v_idx[src]) & (
            net.v_idx[self.succ] == net.u_idx[src]
        )
        # cosine of the turn from each segment's exit heading into each successor's entry
        # heading (1 straight on, -1 back), for the cruising legs
        head_out = xy[off[1:] - 1] - xy[off[1:] - 2]
        head_in = xy[off[:-1] + 1] - xy[off[:-1]]
        a, b = head_out[src], head_in[self.succ]
        norm = np.hypot(*a.T) * np.hypot(*b.T)
        self.turn_cos = np.where(norm > 0, (a * b).sum(axis=1) / np.where(norm > 0, norm, 1), 0)

    def point(self, seg: Int64, offset: Float64) -> Float64:
        """Metric xy of the points ``offset`` metres along segments ``seg`` (vectorised)."""
        seg = np.asarray(seg, dtype=np.int64)
        offset = np.clip(np.asarray(offset, dtype=np.float64), 0.0, self.len_m[seg])
        j = np.searchsorted(self.key, self.base[seg] + offset, side="right") - 1
        j = np.clip(j, self.off[seg], self.off[seg + 1] - 2)
        d0, d1 = self.vert_d[j], self.vert_d[j + 1]
        f = np.where(d1 > d0, (offset - d0) / np.where(d1 > d0, d1 - d0, 1.0), 0.0)
        xy = self.net.xy
        return xy[j] + (xy[j + 1] - xy[j]) * f[:, None]


# --------------------------------------------------------------------------- one vehicle


@dataclass
class _Trip:
    segs: list[int]  # dense segment of each piece
    o0: list[float]  # offset at piece start
    o1: list[float]  # offset at piece end
    dur: list[float]  # seconds
    t0: float  # start, seconds since the simulation epoch


class _Vehicle:
    def __init__(self, g: _Graph, cfg: SimConfig, rng: np.random.Generator, zones: Any) -> None:
        self.g = g
        self.cfg = cfg
        self.rng = rng
        self.zones = zones
        self.speed_factor = float(np.clip(rng.normal(1.0, 0.08), 0.75, 1.25))
        # a driver's habits: own cost of every segment and own taste for main roads, so two
        # drivers with the same origin and destination take different routes; drawn only when
        # on, so that driver_noise = 0 keeps the random stream (and the output) of before
        self.habit: Float64 | float = 1.0
        self.class_preference = cfg.class_preference
        if cfg.driver_noise:
            self.habit = rng.lognormal(0.0, cfg.driver_noise, size=g.net.n_segments)
            self.class_preference *= float(rng.lognormal(0.0, cfg.driver_noise))

    def destination(self, exclude: int) -> int:
        g, cfg, rng = self.g, self.cfg, self.rng
        members, weights = self.zones
        for _ in range(50):
            if rng.random() < cfg.zone_share:
                z = rng.choice(len(members), p=weights)
                d = int(rng.choice(members[z]))
            else:
                d = int(rng.integers(g.net.n_segments))
            if d != exclude:
                return d
        return (exclude + 1) % g.net.n_segments

    def route(self, a: int, b: int) -> list[int] | None:
        """Fastest path a -> b (inclusive) under this leg's perturbed costs, or None."""
        g, cfg, rng = self.g, self.cfg, self.rng
        travel = g.len_m / g.speed_ms
        noise = rng.lognormal(0.0, cfg.route_noise, size=len(travel)) if cfg.route_noise else 1.0
        cost_node = travel * g.class_cost**self.class_preference * self.habit * noise
        w = cost_node[g.succ] + np.where(g.uturn, cfg.uturn_penalty_s, 0.0) + 1e-6
        n = g.net.n_segments
        import scipy.sparse as sp
        from scipy.sparse.csgraph import dijkstra

        mat = sp.csr_matrix((w, g.succ, g.succ_offsets), shape=(n, n))
        dist, pred = dijkstra(mat, directed=True, indices=a, return_predecessors=True)
        if not np.isfinite(dist[b]):
            return None
        path = [b]
        while path[-1] != a:
            path.append(int(pred[path[-1]]))
        return path[::-1]

    def cruise(self, a: int, seconds: float) -> list[int]:
        """A cruising path from ``a`` (inclusive) of about ``seconds`` of driving: at each
        junction a successor drawn with weight ``exp(cruise_straight * cos(turn))``, a U-turn
        only at a dead end."""
        g, cfg, rng = self.g, self.cfg, self.rng
        path = [a]
        t = 0.0
        while t < seconds or len(path) < 2:
            lo, hi = g.succ_offsets[path[-1]], g.succ_offsets[path[-1] + 1]
            if hi == lo:
                break
            ok = ~g.uturn[lo:hi]
            if not ok.any():
                ok[:] = True
            w = np.where(ok, np.exp(cfg.cruise_straight * g.turn_cos[lo:hi]), 0.0)
            nxt = int(g.succ[lo + rng.choice(hi - lo, p=w / w.sum())])
            path.append(nxt)
            t += g.len_m[nxt] / g.speed_ms[nxt]
        return path

    def speed(self, seg: int) -> float:
        noise = self.rng.lognormal(0.0, self.cfg.speed_noise) if self.cfg.speed_noise else 1.0
        return max(1.0, float(self.g.speed_ms[seg] * self.speed_factor * noise))

    def drive(self, t_start: float, t_end: float) -> list[_Trip]:
        """Trips of one shift, as pieces of constant speed (or dwells)."""
        g, cfg, rng = self.g, self.cfg, self.rng
        members, weights = self.zones
        z = rng.choice(len(members), p=weights)
        seg = int(rng.choice(members[z]))
        pos = float(rng.uniform(0.2, 0.8) * g.len_m[seg])
        trips: list[_Trip] = []
        t = t_start
        while t < t_end:
            target = min(t_end, t + cfg.trip_minutes * 60.0 * rng.uniform(0.6, 1.4))
            trip = _Trip([], [], [], [], t)
            t_trip = t
            legs = 0
            while t_trip < target and legs < 10_000:
                legs += 1
                path = None
                # drawn only when on, so that cruise_share = 0 keeps the output of before
                if cfg.cruise_share and rng.random() < cfg.cruise_share:
                    path = self.cruise(seg, rng.exponential(cfg.cruise_minutes * 60.0))
                    if len(path) < 2:
                        path = None
                for _ in range(0 if path is not None else 20):
                    dest = self.destination(seg)
                    path = self.route(seg, dest)
                    if (
                        path is not None
                        and g.len_m[path[1:-1]].sum() + g.len_m[dest] / 2 >= cfg.min_leg_m
                    ):
                        break
                if path is None:
                    break
                end_pos = float(rng.uniform(0.2, 0.8) * g.len_m[path[-1]])
                for k, s in enumerate(path):
                    a = pos if k == 0 else 0.0
                    b = end_pos if k == len(path) - 1 else float(g.len_m[s])
                    if b - a <= 1e-9:
                        continue
                    dur = (b - a) / self.speed(s)
                    trip.segs.append(s)
                    trip.o0.append(a)
                    trip.o1.append(b)
                    trip.dur.append(dur)
                    t_trip += dur
                seg, pos = path[-1], end_pos
                dwell = float(rng.uniform(0.0, cfg.dwell_max_s))
                if dwell > 0 and t_trip < target:
                    trip.segs.append(seg)
                    trip.o0.append(pos)
                    trip.o1.append(pos)
                    trip.dur.append(dwell)
                    t_trip += dwell
            if trip.segs:
                trips.append(trip)
            t = t_trip + cfg.break_minutes * 60.0 * rng.uniform(0.7, 1.3)
        return trips


def _zones(g: _Graph, cfg: SimConfig, rng: np.random.Generator) -> tuple[list[Int64], Float64]:
    """Popular zones: centres at random segments, members within the radius, Zipf weights."""
    n = g.net.n_segments
    centres = rng.choice(n, size=min(cfg.n_zones, n), replace=False)
    members = []
    for c in centres:
        d = np.hypot(*(g.mid - g.mid[c]).T)
        members.append(np.flatnonzero(d <= cfg.zone_radius_m))
    w = 1.0 / np.arange(1, len(centres) + 1)
    return members, w / w.sum()


# --------------------------------------------------------------------------- sampling


def _sample(
    g: _Graph, trip: _Trip, cfg: SimConfig, rng: np.random.Generator, phase: float
) -> dict[str, np.ndarray]:
    seg = np.asarray(trip.segs, dtype=np.int64)
    o0 = np.asarray(trip.o0)
    o1 = np.asarray(trip.o1)
    dur = np.asarray(trip.dur)
    ends = trip.t0 + np.cumsum(dur)
    starts = ends - dur
    t_end = ends[-1]
    times = trip.t0 + phase + np.arange(0.0, t_end - trip.t0 - phase + 1e-9, cfg.interval_s)
    # whole seconds, as GPS loggers report them (strictly increasing since interval_s >= 1)
    times = np.unique(np.round(times))
    times = times[(times >= trip.t0) & (times <= t_end)]
    k = np.clip(np.searchsorted(ends, times, side="right"), 0, len(seg) - 1)
    frac = np.clip((times - starts[k]) / dur[k], 0.0, 1.0)
    off = o0[k] + (o1[k] - o0[k]) * frac
    s = seg[k]
    true_xy = g.point(s, off)
    n = len(times)
    # dropouts: a run of lost fixes starts with dropout_prob
    keep = np.ones(n, dtype=bool)
    starts_drop = np.flatnonzero(rng.random(n) < cfg.dropout_prob)
    lengths = rng.integers(1, cfg.dropout_max_fixes + 1, size=len(starts_drop))
    for a, L in zip(starts_drop, lengths, strict=True):
        keep[a : a + L] = False
    keep[0] = keep[-1] = True  # the trip's ends are observed
    noise = rng.normal(0.0, cfg.gps_sigma_m, size=(n, 2)) if cfg.gps_sigma_m else np.zeros((n, 2))
    kind = np.full(n, KIND_FIX, dtype=np.int8)
    out = rng.random(n) < cfg.outlier_prob
    out[0] = out[-1] = False
    r = rng.uniform(cfg.outlier_min_m, cfg.outlier_max_m, size=n)
    ang = rng.uniform(0.0, 2 * np.pi, size=n)
    noise[out] = np.c_[r * np.cos(ang), r * np.sin(ang)][out]
    kind[out] = KIND_OUTLIER
    dup = (rng.random(n) < cfg.duplicate_prob) & keep
    obs_xy = true_xy + noise
    idx = np.flatnonzero(keep)
    # a duplicated fix appears twice in a row, identical
    rep = np.where(dup[idx], 2, 1)
    idx = np.repeat(idx, rep)
    kinds = kind[idx].copy()
    second = np.r_[False, idx[1:] == idx[:-1]]
    kinds[second] = KIND_DUPLICATE
    return {
        "t": times[idx],
        "x": obs_xy[idx, 0],
        "y": obs_xy[idx, 1],
        "true_x": true_xy[idx, 0],
        "true_y": true_xy[idx, 1],
        "seg": s[idx],
        "off": off[idx],
        "kind": kinds,
    }


def _path(trip: _Trip) -> list[int]:
    segs = trip.segs
    return [s for i, s in enumerate(segs) if i == 0 or s != segs[i - 1]]


# --------------------------------------------------------------------------- public API


def simulate_fleet(net: RoadNetwork, config: SimConfig | None = None) -> SimResult:
    """Simulate a fleet on ``net`` (in memory; see :func:`simulate` to write it out).

    Parameters
    ----------
    net
        The road network (its metric CRS is used for motion and noise).
    config
        Fleet, routing, speed and GPS options; the result is a pure function of it and ``net``.

    Returns
    -------
    SimResult
        GPS fixes in the trips schema, true paths per trip and true positions per fix.
    """
    cfg = config or SimConfig()
    cfg.validate()
    g = _Graph(net)
    root = np.random.SeedSequence(cfg.seed)
    zone_ss, *veh_ss = root.spawn(cfg.vehicles + 1)
    zones = _zones(g, cfg, np.random.default_rng(zone_ss))
    start = pd.Timestamp(cfg.start)
    start = start.tz_localize("UTC") if start.tzinfo is None else start.tz_convert("UTC")
    epoch_ms = int(start.value // 1_000_000)
    width = len(str(cfg.vehicles))
    rows: list[dict[str, np.ndarray]] = []
    paths: list[dict[str, Any]] = []
    trip_id = 0
    for v, ss in enumerate(veh_ss):
        rng = np.random.default_rng(ss)
        veh = _Vehicle(g, cfg, rng, zones)
        t0 = float(rng.uniform(0.0, cfg.start_spread_min * 60.0))
        vid = f"sim-{v + 1:0{width}d}"
        for trip in veh.drive(t0, t0 + cfg.hours * 3600.0):
            smp = _sample(g, trip, cfg, rng, phase=float(rng.uniform(0.0, cfg.interval_s)))
            if len(smp["t"]) < 2:
                continue
            smp["trip"] = np.full(len(smp["t"]), trip_id, dtype=np.int64)
            smp["vid"] = np.full(len(smp["t"]), vid, dtype=object)
            rows.append(smp)
            paths.append({"trip_id": trip_id, "vehicle_id": vid, "path": net.edge_id[_path(trip)]})
            trip_id += 1
    if not rows:
        raise ConfigError("simulate: no trip could be driven (is the network connected?)")
    cat = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}
    lon, lat = net.to_lonlat(cat["x"], cat["y"])
    tlon, tlat = net.to_lonlat(cat["true_x"], cat["true_y"])
    t = pd.to_datetime(epoch_ms + np.round(cat["t"] * 1000.0).astype(np.int64), unit="ms", utc=True)
    trips = pd.DataFrame(
        {
            "trip_id": cat["trip"],
            "vehicle_id": cat["vid"].astype(str),
            "t": t,
            "lon": lon,
            "lat": lat,
        }
    )
    fixes = pd.DataFrame(
        {
            "trip_id": cat["trip"],
            "t": t,
            "segment": net.edge_id[cat["seg"]],
            "offset_m": cat["off"],
            "lon": tlon,
            "lat": tlat,
            "kind": cat["kind"],
        }
    )
    path_df = pd.DataFrame(paths)
    info = {
        "trips": int(trip_id),
        "fixes": len(trips),
        "vehicles": cfg.vehicles,
        "outliers": int((cat["kind"] == KIND_OUTLIER).sum()),
        "duplicates": int((cat["kind"] == KIND_DUPLICATE).sum()),
        "path_segments": int(sum(len(p) for p in path_df["path"])),
        "network_fingerprint": net.fingerprint,
        "network_segments": net.n_segments,
        "zones": [len(m) for m in zones[0]],
    }
    return SimResult(trips=trips, paths=path_df, fixes=fixes, info=info)


def simulate(net: RoadNetwork, output: str | Path, *, config: SimConfig | None = None) -> SimResult:
    """Simulate a fleet on ``net`` and write ``trips.parquet``, ``truth.parquet`` and
    ``config.json`` into the directory ``output`` (atomically; see the module docstring)."""
    cfg = config or SimConfig()
    t0 = time.perf_counter()
    res = simulate_fleet(net, cfg)
    res.info["seconds"] = round(time.perf_counter() - t0, 3)
    trips_tab = pa.Table.from_pandas(res.trips, schema=trips_schema(), preserve_index=False)
    fx = res.fixes
    grouped = fx.groupby("trip_id", sort=True)
    ts = pa.timestamp("ms", tz="UTC")
    truth = pa.table(
        {
            "trip_id": pa.array(res.paths["trip_id"].to_numpy(), pa.int64()),
            "vehicle_id": pa.array(res.paths["vehicle_id"].tolist(), pa.string()),
            "path": pa.array([p.tolist() for p in res.paths["path"]], pa.list_(pa.int64())),
            "fix_t": pa.array([g.t.tolist() for _, g in grouped], pa.list_(ts)),
            "fix_segment": pa.array([g.segment.tolist() for _, g in grouped], pa.list_(pa.int64())),
            "fix_offset_m": pa.array(
                [g.offset_m.tolist() for _, g in grouped], pa.list_(pa.float64())
            ),
            "fix_lon": pa.array([g.lon.tolist() for _, g in grouped], pa.list_(pa.float64())),
            "fix_lat": pa.array([g.lat.tolist() for _, g in grouped], pa.list_(pa.float64())),
            "fix_kind": pa.array([g.kind.tolist() for _, g in grouped], pa.list_(pa.int8())),
        }
    )
    with atomic_path(output) as tmp:
        tmp.mkdir()
        pq.write_table(trips_tab, tmp / "trips.parquet", compression="zstd")
        pq.write_table(truth, tmp / "truth.parquet", compression="zstd")
        write_json(tmp / "config.json", {"config": dataclasses.asdict(cfg), **res.info})
    return res


def read_truth(path: str | Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Read a simulation's ``truth.parquet`` (or its directory) as two flat tables:
    paths ``(trip_id, vehicle_id, path)`` and fixes ``(trip_id, t, segment, offset_m, lon, lat,
    kind)`` in the order of ``trips.parquet``."""
    p = Path(path)
    if p.is_dir():
        p = p / "truth.parquet"
    if not p.is_file():
        raise FileNotFoundError(f"{p} does not exist; make it with `roadpred simulate`")
    tab = pq.read_table(p)
    paths = tab.select(["trip_id", "vehicle_id", "path"]).to_pandas()
    counts = pa.compute.list_value_length(tab.column("fix_t")).to_numpy(zero_copy_only=False)
    fixes = pd.DataFrame(
        {
            "trip_id": np.repeat(tab.column("trip_id").to_numpy(), counts),
            **{
                name: pa.compute.list_flatten(tab.column(f"fix_{name}")).to_pandas()
                for name in ("t", "segment", "offset_m", "lon", "lat", "kind")
            },
        }
    )
    return paths, fixes


def attach_truth(trips: pd.DataFrame, fixes: pd.DataFrame) -> pd.DataFrame:
    """Add the true segment of each fix to (cleaned) trips of a simulation.

    Parameters
    ----------
    trips
        Fixes of the simulation, raw (``trip_id``) or cleaned (``source_trip_id`` names the
        simulated trip, as :func:`roadpred.cleaning.clean_trips` writes it).
    fixes
        Per-fix truth, as the second table of :func:`read_truth` (or ``SimResult.fixes``).

    Returns
    -------
    DataFrame
        ``trips`` with ``true_segment``, ``true_offset_m`` and ``kind`` (0 fix, 1 outlier,
        2 duplicate), joined on the simulated trip and the fix time.
    """
    key = "source_trip_id" if "source_trip_id" in trips.columns else "trip_id"
    truth = fixes[fixes["kind"] != KIND_DUPLICATE].rename(
        columns={"trip_id": key, "segment": "true_segment", "offset_m": "true_offset_m"}
    )[[key, "t", "true_segment", "true_offset_m", "kind"]]
    out = trips.merge(truth, on=[key, "t"], how="left", validate="many_to_one")
    return out
