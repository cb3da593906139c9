"""Map matching: GPS trips -> connected segment sequences (``cpath``) with Fast Map Matching.

The algorithm runs in the Rust core (``roadpred._core``): candidates from an R-tree, network
distances from an upper-bounded origin-destination table (UBODT), an HMM solved by Viterbi.
This module is its Python front: the typed :class:`MatchConfig`, the UBODT cache,
:func:`match_trips` (trips files are read by :func:`roadpred.trips.read_trips`) and the Parquet
output with one row per matched piece.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import logging
import math
import os
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, cast

import numpy as np
import numpy.typing as npt

from roadpred import _core
from roadpred._errors import MatchError
from roadpred._io import atomic_path
from roadpred._tables import find_column
from roadpred.config import check, option
from roadpred.trips import TRIP_ID_NAMES, crs_option, epoch_seconds, user_crs

if TYPE_CHECKING:  # pandas and pyarrow are imported where used: the CLI starts faster
    import pandas as pd
    import pyarrow as pa

log = logging.getLogger(__name__)

__all__ = [
    "PIECE_END",
    "POINT_STATUS",
    "UBODT_MODES",
    "MatchConfig",
    "MatchResult",
    "MatchedPiece",
    "build_ubodt",
    "estimate_ubodt",
    "load_ubodt",
    "match_trips",
    "road_speeds_mps",
    "save_ubodt",
    "ubodt_cache_info",
    "ubodt_cached",
]

#: Status code of each input point (``MatchResult.status``), as written by the Rust core.
POINT_STATUS = (
    "matched",
    "no_candidate",
    "bad_coordinate",
    "bad_time",
    "duplicate_time",
    "thinned",
)
#: Why a matched piece ended (``piece_end`` / the ``status`` column of the output).
PIECE_END = ("end", "unreachable", "too_fast")
#: Values of :attr:`MatchConfig.ubodt_mode`.
UBODT_MODES = ("auto", "table", "on_demand")

#: The fix named by every "trips need a column" error: the matcher takes fixed names, the
#: generic reader maps any.
MAP_COLUMNS = (
    "; map other names with `roadpred gps import FILE --format csv|parquet --id-col ... "
    "--lon-col ... --lat-col ... --time-col ... [--trip-col ...]`"
)

# Trajectories per GIL-released call of the core: progress updates and Ctrl-C come between calls.
_CHUNK = 4096


class NetworkLike(Protocol):
    """What matching needs from a :class:`roadpred.network.RoadNetwork`."""

    core: _core.Network
    edge_id: npt.NDArray[np.int64]
    v_idx: npt.NDArray[np.uint32]
    fingerprint: str
    crs_metric: str
    highway: npt.NDArray[np.object_]
    maxspeed_kmh: npt.NDArray[np.float64]

    @property
    def planar(self) -> bool: ...

    def to_metric(
        self, lon: npt.ArrayLike, lat: npt.ArrayLike
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]: ...


@dataclasses.dataclass
class MatchConfig:
    """Options of Fast Map Matching (distances in metres of the network's metric CRS)."""

    k: int = option(8, "Candidate segments per GPS point.")
    radius_m: float = option(300.0, "Search radius for candidates around each GPS point (m).")
    gps_error_m: float = option(50.0, "GPS error standard deviation for the emission (m).")
    delta_m: float = option(3000.0, "UBODT bound: longest precomputed network distance (m).")
    reverse_tolerance_m: float = option(
        20.0,
        "Backward move allowed along one segment at no cost (m), for GPS jitter (FMM's own "
        "option; FMM's default is 0, which explains a fix a metre behind the last by a loop "
        "around the block).",
    )
    max_speed_kmh: float = option(
        0.0, "Reject transitions faster than this given timestamps (km/h); 0 = off."
    )
    fallback_delta_m: float = option(
        10000.0,
        "When a pair beyond delta would split a trip, search the network up to this distance "
        "(m) on the fly (the cost bound of that search); 0 or <= delta_m = off (split instead).",
    )
    # Beyond FMM: each term is off at 0; `fmm_exact` turns them all off at once. The defaults
    # are measured (docs/benchmarks.md, "Transition model beyond FMM").
    fmm_exact: bool = option(
        False,
        "Score exactly as FMM (the matcher before these options): the terms below and "
        "fallback_delta_m are ignored; FMM's own options (k, radius, GPS error, delta, reverse "
        "tolerance) apply as given (the matcher before: also --reverse-tolerance-m 0).",
    )
    transition_beta_m: float = option(
        0.0,
        "Newson & Krumm (2009) transition exp(-|route - straight line| / beta) (m) instead of "
        "FMM's min(1, straight / route); 0 = FMM's ratio.",
    )
    heading_weight: float = option(
        0.0,
        "Weight of the agreement between the direction of consecutive fixes and the candidate "
        "segment's direction (ST-Matching / IVMM), as weight * (cos - 1) in log space; 0 = off.",
    )
    uturn_penalty: float = option(
        3.0,
        "Log penalty of a U-turn (onto the reverse segment, backwards beyond "
        "reverse_tolerance_m, or arriving by the reverse segment); 0 = off.",
    )
    speed_weight: float = option(
        0.0,
        "Time plausibility (ST-Matching's temporal term, soft): with timestamps, penalise "
        "weight * (v / v_road - 1)^2 when the implied speed v exceeds the road speed "
        "(maxspeed, else a road-class default); 0 = off.",
    )
    route_time_weight: float = option(
        0.5,
        "Route cost between fixes as a mix of distance (0) and travel time (1) at the road "
        "speeds (fastmm FASTEST / Valhalla costing), so sparse fixes are joined along "
        "arterials; routes come from an on-demand bounded Dijkstra; 0 = the UBODT's distance.",
    )
    route_time_min_gap_m: float = option(
        500.0,
        "Use route_time_weight only between fixes at least this far apart (straight line, m): "
        "at dense rates a time cost only biases the candidates towards fast roads.",
    )
    route_cache_mb: float = option(
        1024.0,
        "Memory for the route rows shared by all trips of a job: the min-cost rows of "
        "route_time_weight, each search stopping once the next fix's candidates are reached, and "
        "the fallback search's rows (MB; the same results, fewer searches); 0 = each trip "
        "searches its own rows to the bound (as before).",
    )
    transition_beta_gap: float = option(
        0.0,
        "Newson & Krumm beta scaled with the gap: beta = max(transition_beta_m, this x the "
        "straight line between the fixes), so one setting suits every sampling rate; 0 = off.",
    )
    transition_beta_min_gap_m: float = option(
        150.0,
        "Newson & Krumm's transition (transition_beta_m, transition_beta_gap, "
        "transition_beta_per_s) only between fixes at least this far apart (m); closer fixes keep "
        "FMM's ratio (150 m: the simulator's 10 s fixes keep it, docs/benchmarks.md, seventh "
        "round). 0 = every gap.",
    )
    transition_beta_max_gap_m: float = option(
        0.0,
        "... and only between fixes less than this far apart (m); farther ones keep FMM's "
        "ratio. 0 = no limit.",
    )
    transition_beta_min_dt_s: float = option(
        10.0,
        "... and only between fixes at least this many seconds apart (needs timestamps: untimed "
        "fixes keep FMM's ratio), so that a slow car between sparse fixes gets it and a dense "
        "trace does not. 0 = no time gate.",
    )
    transition_beta_per_s: float = option(
        15.0,
        "Newson & Krumm's beta grown with the time between the fixes: beta = max("
        "transition_beta_m, transition_beta_gap x straight line, this x seconds) (m/s); "
        "untimed fixes keep the other two (and FMM's ratio when those are 0). 0 = off.",
    )
    heading_max_gap_m: float = option(
        0.0,
        "The heading term acts only between fixes at most this far apart (m); 0 = every gap.",
    )
    class_prior_weight: float = option(
        0.0,
        "Road-class prior on each candidate: weight * ln(v_road / v_fastest) in log space "
        "(road speeds from maxspeed or class), preferring the arterial of two near roads; 0 = off.",
    )
    sparse_k: int = option(
        0,
        "Adaptive candidates: a fix at least sparse_gap_m from the previous kept one gets "
        "max(k, this) candidates (the route between far fixes may leave either on more roads "
        "than the k nearest); 0 = always k.",
    )
    sparse_radius_m: float = option(
        0.0,
        "Adaptive candidates: a fix at least sparse_gap_m from the previous kept one is "
        "searched within max(radius_m, this) (m); 0 = radius_m.",
    )
    sparse_gap_m: float = option(
        500.0,
        "The straight-line gap from the previous kept fix (m) from which sparse_k and "
        "sparse_radius_m apply.",
    )
    turn_cost_m: float = option(
        100.0,
        "Turn cost along the route (Valhalla / Barefoot-style): between fixes at least "
        "route_time_min_gap_m apart, routes come from an edge-based search adding this many "
        "metres per radian of heading change at each junction, so the straighter of two "
        "similar routes is taken; 0 = off.",
    )
    posterior_temperature: float = option(
        0.0,
        "Posterior decoding: after the Viterbi pass a forward-backward pass gives each pair of "
        "consecutive candidates its posterior from the fixes on both sides, and the matched "
        "path is the one of the highest summed log pairwise posterior (Viterbi's score plus "
        "each inner fix's log posterior), log probabilities divided by this temperature "
        "(1 = the model's posterior); batch matching only. 0 = Viterbi.",
    )
    emission_huber_m: float = option(
        50.0,
        "Robust emission (Huber 1964): beyond this distance (m) from its fix a candidate's "
        "Gaussian emission continues along its tangent (linear), so a fix far from every road "
        "does not decide alone between far candidates; 0 = the Gaussian everywhere (FMM's).",
    )
    junction_penalty: float = option(
        0.0,
        "Fewer, longer links: a log penalty per junction a route passes (the end of a segment "
        "with two or more ways on besides its U-turn), so that of two routes of equal length "
        "along parallel roads the through road beats its service road; only on the routes "
        "between fixes at least route_time_min_gap_m apart (the turn-priced and min-cost "
        "ones). 0 = off.",
    )
    route_shape_weight: float = option(
        0.0,
        "Route shape (IVMM / ST-Matching's spatial analysis, soft): a log penalty of this x "
        "the farthest a route strays from the straight line between its two candidates, per "
        "metre between the fixes, so the route that keeps to the line between far fixes scores "
        "higher; only between fixes at least route_time_min_gap_m apart. 0 = off.",
    )
    min_step_m: float = option(
        0.0,
        "Thinning (Newson & Krumm 2009): a fix less than this far (m, straight line) from the "
        "previous kept fix is not matched (status 'thinned', counted as skipped): at dense "
        "rates it adds no route choice, only the chance that a standing or crawling car's GPS "
        "noise reads as a backward move, a loop or a U-turn. 0 = every fix is matched.",
    )
    k_roads: bool = option(
        False,
        "Candidates as the k nearest roads: the two directions of a two-way street (each "
        "other's reverse) take one of the k slots and both are kept (up to 2 k candidates), so "
        "that two-way side streets do not crowd out a farther road; off = the k nearest "
        "segments (FMM's).",
    )
    ubodt_mode: str = option(
        "auto",
        "Shortest paths: 'table' (the UBODT, built once and cached in the network directory), "
        "'on_demand' (rows computed only for the candidates this job meets, nothing written), "
        "or 'auto' (a cached table if there is one, else on_demand when 4 x the candidates' "
        "distinct end nodes < the network's nodes; see docs/benchmarks.md).",
    )
    ubodt_max_gb: float = option(
        4.0,
        "Refuse to build a UBODT (or on-demand rows) estimated above this size in GB, saying "
        "what it would take; 0 = no limit.",
    )
    ubodt_cache_keep: int = option(
        2, "UBODT tables kept per network directory (most recently used); older are deleted."
    )
    threads: int = option(0, "Worker threads (0 = all cores).")
    crs: str | None = crs_option("the network's metric CRS")
    sort_by_time: bool = option(
        True,
        "Match each trip's points in time order, sorting rows that are out of order (counted); "
        "off: the given order, a time before the previous point's is skipped as bad_time.",
    )
    max_lattice_gb: float = option(
        4.0,
        "Refuse a trip whose candidate lattice (k, 2 k with k_roads, x its points, ~80 bytes "
        "each) would exceed this many GB; 0 = no limit.",
    )

    def validate(self) -> None:
        check(1 <= self.k <= 1024, "k", self.k, "must be between 1 and 1024")
        check(self.radius_m > 0 and np.isfinite(self.radius_m), "radius_m", self.radius_m, "> 0")
        check(
            self.gps_error_m > 0 and np.isfinite(self.gps_error_m),
            "gps_error_m",
            self.gps_error_m,
            "> 0",
        )
        check(self.delta_m > 0 and np.isfinite(self.delta_m), "delta_m", self.delta_m, "> 0")
        check(
            self.reverse_tolerance_m >= 0 and np.isfinite(self.reverse_tolerance_m),
            "reverse_tolerance_m",
            self.reverse_tolerance_m,
            ">= 0",
        )
        check(
            self.max_speed_kmh >= 0 and np.isfinite(self.max_speed_kmh),
            "max_speed_kmh",
            self.max_speed_kmh,
            ">= 0 (0 = off)",
        )
        check(
            self.fallback_delta_m >= 0 and np.isfinite(self.fallback_delta_m),
            "fallback_delta_m",
            self.fallback_delta_m,
            ">= 0 (0 or <= delta_m = off)",
        )
        for name in _SCORING[:4]:
            v = getattr(self, name)
            check(v >= 0 and np.isfinite(v), name, v, ">= 0 (0 = off)")
        for name in _SCORING[5:]:
            v = getattr(self, name)
            check(v >= 0 and np.isfinite(v), name, v, ">= 0 (0 = off)")
        b = self.transition_beta_min_gap_m
        check(b >= 0 and np.isfinite(b), "transition_beta_min_gap_m", b, ">= 0 (0 = every gap)")
        b = self.transition_beta_max_gap_m
        check(b >= 0 and np.isfinite(b), "transition_beta_max_gap_m", b, ">= 0 (0 = no limit)")
        b = self.transition_beta_min_dt_s
        check(b >= 0 and np.isfinite(b), "transition_beta_min_dt_s", b, ">= 0 (0 = no time gate)")
        h = self.heading_max_gap_m
        check(h >= 0 and np.isfinite(h), "heading_max_gap_m", h, ">= 0 (0 = every gap)")
        check(isinstance(self.k_roads, bool), "k_roads", self.k_roads, "true or false")
        check(0 <= self.sparse_k <= 1024, "sparse_k", self.sparse_k, "between 0 (off) and 1024")
        g = self.sparse_gap_m
        check(g >= 0 and np.isfinite(g), "sparse_gap_m", g, ">= 0")
        w = self.route_time_weight
        check(0 <= w <= 1, "route_time_weight", w, "between 0 (distance) and 1 (time)")
        g = self.route_time_min_gap_m
        check(g >= 0 and np.isfinite(g), "route_time_min_gap_m", g, ">= 0")
        c = self.route_cache_mb
        check(c >= 0 and np.isfinite(c), "route_cache_mb", c, ">= 0 (0 = per trip only)")
        check(
            self.ubodt_mode in UBODT_MODES,
            "ubodt_mode",
            self.ubodt_mode,
            f"one of {', '.join(UBODT_MODES)}",
        )
        check(
            self.ubodt_max_gb >= 0 and np.isfinite(self.ubodt_max_gb),
            "ubodt_max_gb",
            self.ubodt_max_gb,
            ">= 0 (0 = no limit)",
        )
        check(self.ubodt_cache_keep >= 1, "ubodt_cache_keep", self.ubodt_cache_keep, ">= 1")
        check(self.threads >= 0, "threads", self.threads, ">= 0 (0 = all cores)")
        check(
            self.max_lattice_gb >= 0 and np.isfinite(self.max_lattice_gb),
            "max_lattice_gb",
            self.max_lattice_gb,
            ">= 0 (0 = no limit)",
        )

    def scoring(self) -> dict[str, float]:
        """The terms beyond FMM as the core takes them (all 0 when ``fmm_exact``)."""
        out = {n: 0.0 if self.fmm_exact else float(getattr(self, n)) for n in _SCORING}
        return out | {"sparse_k": 0 if self.fmm_exact else self.sparse_k}

    @property
    def max_candidates(self) -> int:
        """The most candidates a fix can get at ``k`` (twice ``k`` with ``k_roads``)."""
        return self.k * (2 if self.k_roads and not self.fmm_exact else 1)


#: Bytes the matcher keeps per candidate of a trip's lattice (a Viterbi state: the candidate,
#: its emission, score, back pointer and transition probability).
LATTICE_STATE_BYTES = 80


def check_lattice(
    batch_sizes: npt.NDArray[np.integer[Any]], trip_ids: Any, cfg: MatchConfig
) -> None:
    """Raise :class:`MatchError` when the longest trip's lattice exceeds ``max_lattice_gb``."""
    if not cfg.max_lattice_gb or len(batch_sizes) == 0:
        return
    i = int(np.argmax(batch_sizes))
    n = int(batch_sizes[i])
    gb = cfg.max_candidates * n * LATTICE_STATE_BYTES / 1e9
    if gb > cfg.max_lattice_gb:
        k = f"k {cfg.k}"
        if cfg.max_candidates > cfg.k:
            k += f" roads, up to {cfg.max_candidates} candidates"
        raise MatchError(
            f"trip {trip_ids[i]!r} has {n:,} points: its candidate lattice ({k} x {n:,} "
            f"points) would take about {gb:.1f} GB, "
            f"above --max-lattice-gb {cfg.max_lattice_gb:g}; lower --k, split long trips "
            f"(`roadpred gps clean`), or raise --max-lattice-gb to {math.ceil(gb)}"
        )


_SCORING = (
    "transition_beta_m",
    "heading_weight",
    "uturn_penalty",
    "speed_weight",
    "route_time_weight",
    "transition_beta_gap",
    "class_prior_weight",
    "sparse_radius_m",
    "turn_cost_m",
    "posterior_temperature",
    "emission_huber_m",
    "transition_beta_per_s",
    "junction_penalty",
    "route_shape_weight",
    "min_step_m",
)


def core_match_options(cfg: MatchConfig, net: NetworkLike | None) -> _core.MatchOptions:
    """The Rust core's ``options`` of a :class:`MatchConfig` (metres, m/s): the emission, the
    transition terms and the road speeds they need (from ``net``; ``None``: the caller sets
    ``road_speed_mps``). The batch matcher, the online matcher and the service all pass these,
    so they score alike. Its keys are exactly ``_core.MATCH_OPTIONS``: the core rejects a
    missing or unknown one."""
    scoring = cfg.scoring()
    needs_speeds = any(
        scoring[n] > 0 for n in ("speed_weight", "route_time_weight", "class_prior_weight")
    )
    options = {
        "k": cfg.k,
        "radius_m": cfg.radius_m,
        "gps_error_m": cfg.gps_error_m,
        "reverse_tolerance_m": cfg.reverse_tolerance_m,
        "max_speed_mps": cfg.max_speed_kmh / 3.6,
        "fallback_delta_m": 0.0 if cfg.fmm_exact else cfg.fallback_delta_m,
        **scoring,
        "route_time_min_gap_m": cfg.route_time_min_gap_m,
        "heading_max_gap_m": cfg.heading_max_gap_m,
        "transition_beta_min_gap_m": cfg.transition_beta_min_gap_m,
        "transition_beta_max_gap_m": cfg.transition_beta_max_gap_m,
        "transition_beta_min_dt_s": cfg.transition_beta_min_dt_s,
        "sparse_gap_m": cfg.sparse_gap_m,
        "k_roads": cfg.k_roads and not cfg.fmm_exact,
        "road_speed_mps": road_speeds_mps(net) if needs_speeds and net is not None else None,
    }
    return cast("_core.MatchOptions", options)


#: Road speed (km/h) of a segment without ``maxspeed``, by OSM ``highway`` class (urban
#: defaults of the kind Valhalla and OSRM's car profile use); other classes get ``_SPEED_OTHER``.
_SPEED_BY_CLASS = {
    "motorway": 100.0,
    "trunk": 80.0,
    "primary": 60.0,
    "secondary": 50.0,
    "tertiary": 40.0,
    "unclassified": 30.0,
    "residential": 30.0,
    "living_street": 10.0,
    "service": 20.0,
}
_SPEED_OTHER = 50.0


def road_speeds_mps(net: NetworkLike) -> npt.NDArray[np.float64]:
    """Speed of every segment (m/s): its ``maxspeed``, else its road class's default."""
    ms = np.asarray(net.maxspeed_kmh, dtype=np.float64)
    cls = [str(h).removesuffix("_link") if h is not None else "" for h in net.highway]
    default = np.array([_SPEED_BY_CLASS.get(c, _SPEED_OTHER) for c in cls], dtype=np.float64)
    kmh = np.where(np.isfinite(ms) & (ms > 0), ms, default)
    return np.ascontiguousarray(kmh / 3.6)


# ---------------------------------------------------------------------------------------- UBODT


def build_ubodt(net: NetworkLike, *, delta_m: float, threads: int = 0) -> _core.Ubodt:
    """Build the UBODT of ``net`` in memory (bounded Dijkstra from every intersection)."""
    check(delta_m > 0 and np.isfinite(delta_m), "delta_m", delta_m, "> 0")
    return _core.Ubodt.build(
        net.core, delta_m=float(delta_m), fingerprint=net.fingerprint, threads=threads
    )


def save_ubodt(ubodt: _core.Ubodt, path: str | Path) -> Path:
    """Write ``ubodt`` to ``path`` atomically."""
    path = Path(path)
    with atomic_path(path) as tmp:
        ubodt.save(tmp)
    return path


def load_ubodt(net: NetworkLike, path: str | Path, *, delta_m: float | None = None) -> _core.Ubodt:
    """Map a UBODT file, checking it belongs to ``net`` (and was built with ``delta_m``).

    The file is memory-mapped, not read: loading takes milliseconds whatever its size, and
    processes that map the same file share its pages.

    Raises
    ------
    MatchError
        The file is truncated, corrupt, of another version, or built for another network/delta.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"UBODT file {path} does not exist")
    try:
        return _core.Ubodt.load(
            net.core,
            path,
            fingerprint=net.fingerprint,
            delta_m=None if delta_m is None else float(delta_m),
        )
    except ValueError as e:
        raise MatchError(str(e)) from e


@dataclasses.dataclass(frozen=True)
class UbodtEstimate:
    """What a UBODT for one delta would hold, from a bounded Dijkstra over a sample of sources."""

    delta_m: float
    rows: float
    bytes: float
    rows_per_source: float
    n_nodes: int

    def describe(self) -> str:
        return (
            f"{self.n_nodes:,} sources x {self.rows_per_source:,.0f} nodes within "
            f"{self.delta_m:g} m of each = {self.rows:.3g} rows"
        )


def estimate_ubodt(net: NetworkLike, *, delta_m: float, threads: int = 0) -> UbodtEstimate:
    """Estimate the rows and bytes of the UBODT for ``delta_m`` without building it (a bounded
    Dijkstra from 256 sources spread over the network)."""
    check(delta_m > 0 and np.isfinite(delta_m), "delta_m", delta_m, "> 0")
    rows, nbytes, per = _core.Ubodt.estimate(
        net.core, delta_m=float(delta_m), samples=256, threads=threads
    )
    return UbodtEstimate(float(delta_m), rows, nbytes, per, net.core.n_nodes)


def _ubodt_name(net: NetworkLike, delta_m: float) -> str:
    key = hashlib.sha256(f"{net.fingerprint}|{float(delta_m)!r}".encode()).hexdigest()[:16]
    return f"ubodt-{float(delta_m):g}m-{key}.bin"


#: Prefix of the hidden folder a table is built in (host and process id follow, so that a
#: later run can tell a dead build from a live one).
_TMP_PREFIX = ".ubodt-build."


def _stale_tmp(cache_dir: Path) -> list[Path]:
    """Hidden build folders in ``cache_dir`` whose process is gone (killed builds)."""
    import socket

    host = socket.gethostname()
    stale = []
    for p in cache_dir.glob(".ubodt-*.tmp"):
        parts = p.name[len(_TMP_PREFIX) :].split(".") if p.name.startswith(_TMP_PREFIX) else []
        age = time.time() - p.stat().st_mtime
        if len(parts) >= 3 and parts[0] == host and parts[1].isdigit():
            try:
                os.kill(int(parts[1]), 0)
                alive = True
            except ProcessLookupError:
                alive = False
            except PermissionError:  # another user's live process
                alive = True
            if not alive:
                stale.append(p)
        elif age > 24 * 3600:  # another host's, or an older roadpred's atomic_path folder
            stale.append(p)
    return stale


def _dir_bytes(p: Path) -> int:
    if p.is_file():
        return p.stat().st_size
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())


def _clean_stale(cache_dir: Path) -> None:
    import shutil

    for p in _stale_tmp(cache_dir):
        size = _dir_bytes(p)
        shutil.rmtree(p, ignore_errors=True)
        log.warning("removed %s (%.1f MB) left by a killed UBODT build", p, size / 2**20)


def _evict(cache_dir: Path, keep: int, current: Path) -> None:
    """Delete all but the ``keep`` most recently used tables (mtime, touched on every use)."""
    tables = sorted(
        cache_dir.glob("ubodt-*.bin"), key=lambda p: (p == current, p.stat().st_mtime_ns)
    )
    for p in tables[: max(len(tables) - keep, 0)]:
        size = p.stat().st_size
        p.unlink(missing_ok=True)
        log.warning(
            "removed the UBODT %s (%.1f MB): a network directory keeps the %d most recently "
            "used tables (ubodt_cache_keep)",
            p.name,
            size / 2**20,
            keep,
        )


def _refuse_if_too_big(est: UbodtEstimate, nbytes: float, max_gb: float, what: str) -> None:
    if max_gb > 0 and nbytes > max_gb * 1e9:
        raise MatchError(
            f"{what} for delta_m = {est.delta_m:g} would take {nbytes / 1e9:.1f} GB "
            f"(estimated: {est.describe()}), above ubodt_max_gb = {max_gb:g} (--ubodt-max-gb); "
            f"lower --delta-m, raise --ubodt-max-gb to at least {nbytes / 1e9:.1f}"
            + (", or match small jobs with --ubodt-mode on_demand" if what == "the UBODT" else "")
        )


def ubodt_cached(
    net: NetworkLike,
    *,
    delta_m: float,
    cache_dir: str | Path | None,
    threads: int = 0,
    keep: int = 2,
    max_gb: float = 0.0,
) -> _core.Ubodt:
    """The UBODT of ``net`` for ``delta_m``: mapped from ``cache_dir`` when a file for this
    network fingerprint and delta is there and valid, built (into ``cache_dir``) otherwise.

    Before a build: hidden folders of killed builds are removed, and the table's size is
    estimated and refused above ``max_gb`` (0 = no limit). After it: the directory keeps the
    ``keep`` most recently used tables and deletes (and logs) the rest.
    """
    n = net.core.n_nodes
    if cache_dir is None:
        if max_gb > 0 and n * n * 12.0 > max_gb * 1e9:  # skipped when even a full table fits
            est = estimate_ubodt(net, delta_m=delta_m, threads=threads)
            _refuse_if_too_big(est, est.bytes, max_gb, "the UBODT")
        return build_ubodt(net, delta_m=delta_m, threads=threads)
    cache_dir = Path(cache_dir)
    path = cache_dir / _ubodt_name(net, delta_m)
    if path.exists():
        try:
            ub = load_ubodt(net, path, delta_m=delta_m)
            with contextlib.suppress(OSError):
                os.utime(path)  # most recently used, for eviction
            return ub
        except MatchError as e:
            log.warning("rebuilding the UBODT: %s", e)
    with contextlib.suppress(OSError):
        _clean_stale(cache_dir)
    if max_gb > 0 and n * n * 12.0 > max_gb * 1e9:
        est = estimate_ubodt(net, delta_m=delta_m, threads=threads)
        _refuse_if_too_big(est, est.bytes, max_gb, "the UBODT")
    import shutil
    import socket

    try:
        tmp = cache_dir / f"{_TMP_PREFIX}{socket.gethostname()}.{os.getpid()}.{time.time_ns()}.tmp"
        tmp.mkdir()
    except OSError as e:  # a read-only network directory must not stop matching
        log.warning("cannot cache the UBODT in %s: %s", cache_dir, e)
        return build_ubodt(net, delta_m=delta_m, threads=threads)
    try:
        ub = _core.Ubodt.build_file(
            net.core,
            tmp / path.name,
            delta_m=float(delta_m),
            fingerprint=net.fingerprint,
            threads=threads,
        )
        (tmp / path.name).replace(path)  # the map follows the file (same inode)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    with contextlib.suppress(OSError):
        _evict(cache_dir, keep, path)
    return ub


def ubodt_cache_info(cache_dir: str | Path, *, verify: NetworkLike | None = None) -> dict[str, Any]:
    """What a network directory holds on disk: UBODT tables per delta, leftovers of killed
    builds, and the total (as ``roadpred network info`` prints it).

    With ``verify`` (the directory's network), every table is also mapped and checked chunk by
    chunk against its checksums (a full read; a normal load checks a sample), and its entry gets
    ``"verified": "ok"`` or the error."""
    import datetime as dt

    cache_dir = Path(cache_dir)
    tables = []
    for p in sorted(cache_dir.glob("ubodt-*.bin")):
        st = p.stat()
        name = p.name.removeprefix("ubodt-")
        delta = name.split("m-", 1)[0]
        entry: dict[str, Any] = {
            "file": p.name,
            "delta_m": float(delta) if delta.replace(".", "").isdigit() else None,
            "bytes": st.st_size,
            "last_used": dt.datetime.fromtimestamp(st.st_mtime, dt.UTC).isoformat(
                timespec="seconds"
            ),
        }
        if verify is not None:
            try:
                load_ubodt(verify, p).verify()
                entry["verified"] = "ok"
            except (MatchError, ValueError, OSError) as e:
                entry["verified"] = str(e)
        tables.append(entry)
    stale = [{"path": p.name, "bytes": _dir_bytes(p)} for p in _stale_tmp(cache_dir)]
    total = sum(_dir_bytes(p) for p in cache_dir.iterdir())
    return {
        "disk_bytes": total,
        "ubodt_tables": tables,
        "ubodt_bytes": sum(t["bytes"] for t in tables),
        "stale_build_folders": stale,
    }


def _choose_ubodt(
    net: NetworkLike, cfg: MatchConfig, batch: _Batch, cache_dir: str | Path | None
) -> tuple[_core.Ubodt, dict[str, Any]]:
    """The shortest-path source for one job, and why it was picked.

    ``auto`` rule: a valid cached table costs a memory map, so it is used when present.
    Otherwise the table costs one bounded Dijkstra per node (``n_nodes``) plus its file, while
    on-demand rows cost one Dijkstra per distinct end node of the candidates the job meets
    (``sources``) and write nothing, but serve this job only, while a table serves every later
    job on the network. So on_demand is picked when it is clearly less work,
    ``4 x sources < n_nodes`` (the 4 stands for a few later jobs that would reuse the table; on
    the Kubicka 1 Hz tracks ``sources`` is a few hundred to a few thousand on 1k-155k nodes).
    ``sources`` is at most ``points x k``; when that bound
    does not already decide, the candidates are looked up (an R-tree query per point, the same
    the matcher makes; up to 1 M points, beyond which the table is taken) and counted. Both
    modes give the same ``cpath``s (the rows are computed by the same function).
    """
    n_nodes = net.core.n_nodes
    n_points = len(batch.x)
    bound = n_points * cfg.max_candidates
    mode = cfg.ubodt_mode
    t0 = time.perf_counter()
    cached = None if cache_dir is None else Path(cache_dir) / _ubodt_name(net, cfg.delta_m)
    if mode == "auto":
        if cached is not None and cached.exists():
            mode, reason = "table", "a cached table is in the network directory"
        elif 4 * bound < n_nodes:
            mode = "on_demand"
            reason = f"4 x points x k = {4 * bound:,} < {n_nodes:,} nodes"
        elif n_points <= 1_000_000:
            _, edge, *_ = net.core.nearest(
                batch.x, batch.y, k=cfg.max_candidates, radius_m=cfg.radius_m
            )
            bound = len(np.unique(net.v_idx[edge]))
            rel = "<" if 4 * bound < n_nodes else ">="
            mode = "on_demand" if 4 * bound < n_nodes else "table"
            reason = f"4 x candidate end nodes = {4 * bound:,} {rel} {n_nodes:,} nodes"
        else:
            mode, reason = "table", f"{n_points:,} points > 1 M"
    else:
        reason = "ubodt_mode"
    if mode == "on_demand":
        # Skipped when even full rows (every node within delta) of every source would fit.
        if cfg.ubodt_max_gb > 0 and min(bound, n_nodes) * n_nodes * 12.0 > cfg.ubodt_max_gb * 1e9:
            est = estimate_ubodt(net, delta_m=cfg.delta_m, threads=cfg.threads)
            # Rows of at most min(points x k, n_nodes) sources, 12 bytes each in memory.
            need = min(bound, n_nodes) * est.rows_per_source * 12.0
            _refuse_if_too_big(est, need, cfg.ubodt_max_gb, "on-demand UBODT rows")
        ub = _core.Ubodt.on_demand(
            net.core, delta_m=float(cfg.delta_m), fingerprint=net.fingerprint
        )
    else:
        ub = ubodt_cached(
            net,
            delta_m=cfg.delta_m,
            cache_dir=cache_dir,
            threads=cfg.threads,
            keep=cfg.ubodt_cache_keep,
            max_gb=cfg.ubodt_max_gb,
        )
    return ub, {"mode": mode, "reason": reason, "seconds": time.perf_counter() - t0}


# ---------------------------------------------------------------------------------------- trips

_T_COLS = ("t", "time", "timestamp", "datetime", "ts")


def _seconds(col: pd.Series) -> npt.NDArray[np.float64]:
    """Timestamps as float seconds (numbers as seconds, epoch ms above 1e11 as ms; datetimes and
    ISO strings since 1970)."""
    import pandas as pd

    if pd.api.types.is_datetime64_any_dtype(col):
        # before pd.to_numeric, which turns datetimes into ticks of their unit (ms for the
        # timestamp[ms] columns `gps clean` writes), not seconds
        ts = pd.to_datetime(col, utc=True)
        secs = (ts - pd.Timestamp(0, tz="UTC")) / pd.Timedelta(seconds=1)
        return np.asarray(secs.to_numpy(dtype=np.float64, na_value=np.nan), dtype=np.float64)
    if pd.api.types.is_numeric_dtype(col) and not pd.api.types.is_bool_dtype(col):
        # seconds as they are; epoch ms as `gps import` reads them (they were taken for s)
        return epoch_seconds(col.to_numpy(dtype=np.float64, na_value=np.nan))
    num = pd.to_numeric(col, errors="coerce")
    bad_num = num.isna() & col.notna()
    if num.notna().sum() > bad_num.sum():  # numbers written as text: one that is not is bad
        _skip_bad_cells(col, bad_num, "time", "bad_time")
        return epoch_seconds(num.to_numpy(dtype=np.float64, na_value=np.nan))
    try:
        with warnings.catch_warnings():  # "could not infer format": the check below says more
            warnings.simplefilter("ignore", UserWarning)
            ts = pd.to_datetime(col, utc=True, errors="coerce")
    except (ValueError, OverflowError, TypeError) as e:  # OutOfBoundsDatetime is a ValueError
        raise MatchError(
            f"time column {col.name!r} holds values that are neither numbers nor timestamps "
            f"({e}); fix the column or drop it"
        ) from None
    bad = ts.isna() & col.notna()
    if bad.sum() >= ts.notna().sum() and bad.any():  # mostly unreadable: a wrong column
        first = col[bad].iloc[0]
        raise MatchError(
            f"time column {col.name!r}: {int(bad.sum())} value(s) are neither numbers nor "
            f"timestamps (first: {first!r}, row {int(np.flatnonzero(bad.to_numpy())[0]) + 1}); "
            "fix the column or drop it"
        )
    _skip_bad_cells(col, bad, "date/time", "bad_time")
    secs = (ts - pd.Timestamp(0, tz="UTC")) / pd.Timedelta(seconds=1)
    return np.asarray(secs.to_numpy(dtype=np.float64, na_value=np.nan), dtype=np.float64)


@dataclasses.dataclass
class _Batch:
    trip_ids: npt.NDArray[Any]
    offsets: npt.NDArray[np.uint64]
    x: npt.NDArray[np.float64]
    y: npt.NDArray[np.float64]
    t: npt.NDArray[np.float64] | None
    row: npt.NDArray[np.int64]  # input row of each point
    vehicle_ids: npt.NDArray[Any] | None  # per trip, when the input has a vehicle_id column
    time_sorted_trips: int = 0  # trips whose rows were not in time order (sorted here)


def _numeric(df: pd.DataFrame, col: str) -> npt.NDArray[np.float64]:
    """Column ``col`` as floats (empty cells NaN); a cell that is not a number is an error."""
    import pandas as pd

    c = df[col]
    if pd.api.types.is_numeric_dtype(c) and not pd.api.types.is_bool_dtype(c):
        return c.to_numpy(np.float64, na_value=np.nan)
    num = pd.to_numeric(c, errors="coerce")
    bad = num.isna() & c.notna()
    if bad.sum() >= num.notna().sum() and bad.any():  # mostly unreadable: a wrong column
        raise MatchError(
            f"column {col!r}: {int(bad.sum())} value(s) are not numbers (first: "
            f"{c[bad].iloc[0]!r}, row {int(np.flatnonzero(bad.to_numpy())[0]) + 1}); check "
            "the column names"
        )
    _skip_bad_cells(c, bad, "number", "bad_coordinate")
    return num.to_numpy(np.float64, na_value=np.nan)


def _skip_bad_cells(col: pd.Series, bad: pd.Series, what: str, status: str) -> None:
    """A few malformed cells among good ones never stop a run: their fixes are skipped (as
    ``status``, counted in the summary) and the first one is named. (A column with at least as
    many unreadable cells as readable ones is an error: a wrong column, not a bad row.)"""
    if bad.any():
        log.warning(
            "column %r: %d value(s) are not a %s (first: %r, row %d); their fixes are skipped "
            "as %s",
            col.name,
            int(bad.sum()),
            what,
            col[bad].iloc[0],
            int(np.flatnonzero(bad.to_numpy())[0]) + 1,
            status,
        )


def _to_batch(
    net: NetworkLike,
    trips: pd.DataFrame | dict[str, Any],
    crs: str | None,
    *,
    sort_by_time: bool = False,
) -> _Batch:
    import pandas as pd

    df = trips if isinstance(trips, pd.DataFrame) else pd.DataFrame(dict(trips))
    idc = find_column(df.columns, TRIP_ID_NAMES)
    if idc is None:
        raise MatchError(
            f"trips need a trip id column ({'/'.join(TRIP_ID_NAMES)}); got {list(df.columns)}"
            + MAP_COLUMNS
        )
    lon, lat = (
        find_column(df.columns, ("lon", "longitude", "lng")),
        find_column(df.columns, ("lat", "latitude")),
    )
    xc, yc = find_column(df.columns, ("x",)), find_column(df.columns, ("y",))
    if crs is not None and not user_crs(crs).is_geographic and lon and lat:
        raise MatchError(
            f"--crs {crs} applies to x/y columns, but the trips have lon/lat columns (WGS84 "
            "degrees); drop --crs, or name the columns x, y"
        )
    if lon and lat:
        if net.planar:
            raise MatchError("trips have lon/lat columns but the network is planar; name them x, y")
        x, y = net.to_metric(_numeric(df, lon), _numeric(df, lat))
    elif xc and yc:
        x = _numeric(df, xc)
        y = _numeric(df, yc)
        if crs is not None and not net.planar:
            import pyproj

            tr = pyproj.Transformer.from_crs(crs, net.crs_metric, always_xy=True)
            x, y = tr.transform(x, y)
        elif crs is None and not net.planar:
            ok = np.isfinite(x) & np.isfinite(y)
            if ok.any() and (np.abs(x[ok]) <= 180).all() and (np.abs(y[ok]) <= 90).all():
                raise MatchError(
                    f"x/y look like lon/lat degrees but no CRS was given; pass crs='EPSG:4326' "
                    f"(--crs) or name the columns lon, lat (network CRS: {net.crs_metric})"
                )
    else:
        raise MatchError(f"trips need lon/lat or x/y columns; got {list(df.columns)}" + MAP_COLUMNS)
    x = np.ascontiguousarray(x, dtype=np.float64)
    y = np.ascontiguousarray(y, dtype=np.float64)
    tc = find_column(df.columns, _T_COLS)
    t = _seconds(df[tc]) if tc else None
    ids = df[idc].to_numpy()
    # Group points by trip in order of first appearance; within a trip by time when there is
    # one (rows shuffled within a trip would otherwise be skipped as bad_time), else as given.
    codes, uniq = pd.factorize(ids, use_na_sentinel=False)
    order = np.argsort(codes, kind="stable")
    counts = np.bincount(codes, minlength=len(uniq))
    time_sorted = 0
    if sort_by_time and t is not None and len(order) > 1:
        ts, same = t[order], codes[order][1:] == codes[order][:-1]
        back = same & (ts[1:] < ts[:-1])
        if back.any():
            time_sorted = len(np.unique(codes[order][1:][back]))
            order = np.lexsort((t, codes))  # NaN times last within their trip
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.uint64)
    vc = find_column(df.columns, ("vehicle_id",))
    vehicle_ids = None
    if vc is not None and len(order):
        # One vehicle per trip (the first fix's), carried to the output for vehicle-wise splits.
        vehicle_ids = df[vc].to_numpy()[order][offsets[:-1].astype(np.int64)]
    return _Batch(
        vehicle_ids=vehicle_ids,
        trip_ids=np.asarray(uniq),
        offsets=offsets,
        x=np.ascontiguousarray(x[order]),
        y=np.ascontiguousarray(y[order]),
        t=None if t is None else np.ascontiguousarray(t[order]),
        row=order.astype(np.int64),
        time_sorted_trips=time_sorted,
    )


# --------------------------------------------------------------------------------------- result


@dataclasses.dataclass
class MatchedPiece:
    """One connected matched piece of a trip (segment ids are external ``edge_id`` values).

    ``points`` are indices into the trip's points (in input order); ``opath``, ``offset``,
    ``distance``, ``ep``, ``tp`` and ``cpath_index`` have one entry per point.
    """

    trip_id: Any
    piece: int
    cpath: npt.NDArray[np.int64]
    opath: npt.NDArray[np.int64]
    points: npt.NDArray[np.uint32]
    offset: npt.NDArray[np.float64]
    distance: npt.NDArray[np.float64]
    ep: npt.NDArray[np.float64]
    tp: npt.NDArray[np.float64]
    cpath_index: npt.NDArray[np.uint32]
    status: str


@dataclasses.dataclass
class MatchResult:
    """The output of :func:`match_trips`: flat columns with CSR offsets, plus a summary.

    ``raw`` holds the core's arrays (dense segment indices); :meth:`piece`, iteration and
    :meth:`to_parquet` use external segment ids. Points are grouped by trip: trip ``i`` owns
    points ``point_offsets[i]:point_offsets[i + 1]``, and point ``j`` came from input row
    ``input_row[j]``.
    """

    trip_ids: npt.NDArray[Any]
    raw: dict[str, npt.NDArray[Any]]
    edge_id: npt.NDArray[np.int64]
    point_offsets: npt.NDArray[np.uint64]
    input_row: npt.NDArray[np.int64]
    seconds: float
    vehicle_ids: npt.NDArray[Any] | None = None
    #: Trips whose input rows were not in time order (matched sorted by time).
    time_sorted_trips: int = 0
    #: Seconds since 1970-01-01 UTC of each point (grouped by trip, as ``point_offsets``),
    #: when the input has a time column; written as the ``t`` list column of :meth:`to_arrow`.
    times: npt.NDArray[np.float64] | None = None
    #: How shortest paths were found: ``mode`` ("table" or "on_demand"), ``reason``,
    #: ``seconds`` to get the table (or make the on-demand store), ``delta_m``, ``sources`` and
    #: ``rows`` (on demand: computed for this job), ``bytes``, ``mapped``.
    ubodt: dict[str, Any] | None = None
    #: The min-cost searches of ``route_time_weight`` (None when there were none):
    #: ``lookups`` (rows a trip needed beyond its own), ``hits`` (answered by the job's shared
    #: rows, ``route_cache_mb``), ``searches`` (Dijkstra runs), ``settled`` (nodes settled by
    #: them), ``evictions`` (times part of the shared rows was dropped to stay in budget), and
    #: for the fallback search beyond ``delta_m``: ``fallback_lookups`` (rows a trip needed
    #: beyond its own) and ``fallback_hits`` (answered by the shared rows; the rest searched);
    #: for the turn-priced routes of ``turn_cost_m``: ``turn_lookups`` (rows asked for),
    #: ``turn_searches`` (searches run, the rest answered by the trip's own rows),
    #: ``turn_settled`` (segments settled by them), ``turn_bounds`` (network lower bounds made
    #: for them, one per step that searched) and ``turn_bound_settled`` (segments settled by
    #: those bounds' backward searches).
    routes: dict[str, int] | None = None

    @property
    def n_pieces(self) -> int:
        return len(self.raw["piece_trip"])

    @property
    def status(self) -> npt.NDArray[np.uint8]:
        """Status code of each input point, grouped by trip (see :data:`POINT_STATUS`)."""
        return self.raw["status"]

    def __len__(self) -> int:
        return self.n_pieces

    def piece(self, i: int) -> MatchedPiece:
        r = self.raw
        a, b = int(r["piece_point_offsets"][i]), int(r["piece_point_offsets"][i + 1])
        c, d = int(r["piece_cpath_offsets"][i]), int(r["piece_cpath_offsets"][i + 1])
        trip = int(r["piece_trip"][i])
        first = int(np.searchsorted(r["piece_trip"], trip, side="left"))
        return MatchedPiece(
            trip_id=self.trip_ids[trip],
            piece=i - first,
            cpath=self.edge_id[r["cpath"][c:d]],
            opath=self.edge_id[r["opath"][a:b]],
            points=r["point_index"][a:b],
            offset=r["offset"][a:b],
            distance=r["dist"][a:b],
            ep=r["ep"][a:b],
            tp=r["tp"][a:b],
            cpath_index=r["cpath_index"][a:b],
            status=PIECE_END[int(r["piece_end"][i])],
        )

    def __iter__(self) -> Iterator[MatchedPiece]:
        for i in range(self.n_pieces):
            yield self.piece(i)

    def summary(self) -> dict[str, Any]:
        st = self.status
        n_points = len(st)
        trips_with = len(np.unique(self.raw["piece_trip"]))
        counts = {name: int((st == code).sum()) for code, name in enumerate(POINT_STATUS)}
        return {
            "trips": len(self.trip_ids),
            "trips_matched": trips_with,
            "points": n_points,
            "matched": counts["matched"],
            "skipped": n_points - counts["matched"],
            "skipped_by_reason": {k: v for k, v in counts.items() if k != "matched" and v},
            "pieces": self.n_pieces,
            "splits": self.n_pieces - trips_with,
            "seconds": round(self.seconds, 3),
            "points_per_s": round(n_points / self.seconds, 1) if self.seconds > 0 else None,
            "time_sorted_trips": self.time_sorted_trips,
            "ubodt": self.ubodt,
            "routes": self.routes,
        }

    def to_arrow(self) -> pa.Table:
        """One row per matched piece: trip_id[, vehicle_id], piece, cpath, opath, offsets, ..."""
        import pyarrow as pa

        r = self.raw
        trip = r["piece_trip"].astype(np.int64)
        first = np.searchsorted(trip, trip, side="left")
        piece_no = np.arange(len(trip)) - first
        po = r["piece_point_offsets"].astype(np.int64)
        co = r["piece_cpath_offsets"].astype(np.int64)

        def lists(offsets: npt.NDArray[np.int64], values: npt.NDArray[Any]) -> pa.Array:
            cls = pa.LargeListArray if offsets[-1] > 2**31 - 1 else pa.ListArray
            off = offsets if cls is pa.LargeListArray else offsets.astype(np.int32)
            return cls.from_arrays(pa.array(off), pa.array(values))

        cols: dict[str, pa.Array] = {
            "trip_id": pa.array(self.trip_ids[trip]) if len(trip) else pa.array([], pa.int64()),
        }
        if self.vehicle_ids is not None:
            cols["vehicle_id"] = pa.array(self.vehicle_ids[trip])
        extra: dict[str, pa.Array] = {}
        if self.times is not None:
            # each matched point's time, for time-of-day features of the windows built on it
            base = self.point_offsets[:-1].astype(np.int64)[r["piece_trip"].astype(np.int64)]
            pt = np.repeat(base, np.diff(po)) + r["point_index"].astype(np.int64)
            extra["t"] = lists(po, self.times[pt] if len(pt) else np.zeros(0))
        return pa.table(
            {
                **cols,
                "piece": pa.array(piece_no, pa.int32()),
                "cpath": lists(co, self.edge_id[r["cpath"]]),
                "opath": lists(po, self.edge_id[r["opath"]]),
                "point_index": lists(po, r["point_index"]),
                "cpath_index": lists(po, r["cpath_index"]),
                "offsets": lists(po, r["offset"]),
                "distances": lists(po, r["dist"]),
                "ep": lists(po, r["ep"]),
                "tp": lists(po, r["tp"]),
                "status": pa.array([PIECE_END[int(e)] for e in r["piece_end"]], pa.string()),
                **extra,
            }
        )

    def to_frame(self) -> pd.DataFrame:
        return self.to_arrow().to_pandas()

    def to_parquet(self, path: str | Path) -> Path:
        """Write :meth:`to_arrow` to ``path`` atomically."""
        import pyarrow.parquet as pq

        path = Path(path)
        with atomic_path(path) as tmp:
            pq.write_table(self.to_arrow(), tmp)
        return path


# ------------------------------------------------------------------------------------- matching


def match_trips(
    net: NetworkLike,
    trips: pd.DataFrame | dict[str, Any],
    config: MatchConfig | None = None,
    *,
    ubodt: _core.Ubodt | None = None,
    cache_dir: str | Path | None = None,
    progress: bool | Callable[[int, int], None] = False,
) -> MatchResult:
    """Map-match many trips at once (Rust, multi-threaded, GIL released).

    Parameters
    ----------
    net
        The road network (:class:`roadpred.network.RoadNetwork`).
    trips
        A table (or dict of arrays) with a trip id column, ``lon``/``lat`` or ``x``/``y``
        (metric, or in ``config.crs``) and optionally a time column (seconds or datetimes).
        Points of a trip are matched in time order (rows out of order within a trip are
        sorted and counted in :attr:`MatchResult.time_sorted_trips`; ``sort_by_time=False``
        or no times: in the given order); a point with bad coordinates, no road within the
        radius, or a time not after the previous point's is skipped and reported in
        :attr:`MatchResult.status`.
    config
        Matching options; defaults as FMM.
    ubodt
        A prebuilt table; otherwise it is read from / saved to ``cache_dir`` (keyed by the
        network fingerprint and ``delta_m``) or built in memory.
    progress
        ``True`` for a progress bar, or a callable ``(done_trips, n_trips)``.

    Notes
    -----
    Shortest paths run over intersections, so consecutive ``cpath`` segments always share a
    node; on a network built with ``drop_uturns=True`` a route may still contain a U-turn that
    the network's successor lists leave out. Results do not depend on ``config.threads``.
    """
    cfg = config or MatchConfig()
    cfg.validate()
    # first: bad input fails before a UBODT build
    batch = _to_batch(net, trips, cfg.crs, sort_by_time=cfg.sort_by_time)
    off = batch.offsets.astype(np.int64)
    check_lattice(off[1:] - off[:-1], batch.trip_ids, cfg)
    if ubodt is None:
        ubodt, choice = _choose_ubodt(net, cfg, batch, cache_dir)
    elif ubodt.fingerprint != net.fingerprint:
        raise MatchError(
            f"the UBODT was built for network {ubodt.fingerprint[:12]}…, not this one "
            f"({net.fingerprint[:12]}…); rebuild it"
        )
    else:
        choice = {"mode": ubodt.mode, "reason": "given", "seconds": 0.0}
    n_trips = len(batch.trip_ids)
    bar: Any = None
    cb: Callable[[int], None] | None = None
    if progress is True:
        from tqdm.auto import tqdm

        bar = tqdm(total=n_trips, unit="trip", desc="match", leave=False)
        done = [0]

        def cb(n: int) -> None:
            bar.update(n - done[0])
            done[0] = n

    elif callable(progress):
        user = progress

        def cb(n: int) -> None:
            user(n, n_trips)

    start = time.perf_counter()
    try:
        raw = _core.match_batch(
            net.core,
            ubodt,
            batch.x,
            batch.y,
            batch.offsets,
            batch.t,
            options=core_match_options(cfg, net),
            route_cache_bytes=int(cfg.route_cache_mb * 2**20),
            threads=cfg.threads,
            progress=cb,
            chunk=_CHUNK,
        )
    except ValueError as e:
        raise MatchError(str(e)) from e
    finally:
        if bar is not None:
            bar.close()
    seconds = time.perf_counter() - start
    choice.update(
        delta_m=float(ubodt.delta_m),
        sources=ubodt.n_sources,
        rows=ubodt.n_rows,
        bytes=ubodt.memory_bytes,
        mapped=ubodt.mapped,
    )
    routes = raw.pop("route_stats")
    return MatchResult(
        ubodt=choice,
        routes=routes
        if routes["lookups"] or routes["fallback_lookups"] or routes["turn_lookups"]
        else None,
        trip_ids=batch.trip_ids,
        raw=raw,
        edge_id=np.asarray(net.edge_id, dtype=np.int64),
        point_offsets=batch.offsets,
        input_row=batch.row,
        seconds=seconds,
        vehicle_ids=batch.vehicle_ids,
        time_sorted_trips=batch.time_sorted_trips,
        times=batch.t,
    )
