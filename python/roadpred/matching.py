"""Map matching: GPS trips -> connected segment sequences (``cpath``) with Fast Map Matching.

The algorithm runs in the Rust core (``roadpred._core``): candidates from an R-tree, network
distances from an upper-bounded origin-destination table (UBODT), an HMM solved by Viterbi.
This module is its Python front: the typed :class:`MatchConfig`, the UBODT cache,
:func:`match_trips` (trips files are read by :func:`roadpred.trips.read_trips`) and the Parquet
output with one row per matched piece.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import math
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import numpy.typing as npt

from roadpred import _core
from roadpred._errors import MatchError
from roadpred._io import atomic_path
from roadpred._tables import find_column
from roadpred.config import check, option
from roadpred.trips import TRIP_ID_NAMES

if TYPE_CHECKING:  # pandas and pyarrow are imported where used: the CLI starts faster
    import pandas as pd
    import pyarrow as pa

log = logging.getLogger(__name__)

__all__ = [
    "PIECE_END",
    "POINT_STATUS",
    "MatchConfig",
    "MatchResult",
    "MatchedPiece",
    "build_ubodt",
    "load_ubodt",
    "match_trips",
    "save_ubodt",
    "ubodt_cached",
]

#: Status code of each input point (``MatchResult.status``), as written by the Rust core.
POINT_STATUS = ("matched", "no_candidate", "bad_coordinate", "bad_time", "duplicate_time")
#: Why a matched piece ended (``piece_end`` / the ``status`` column of the output).
PIECE_END = ("end", "unreachable", "too_fast")

# Trajectories per GIL-released call of the core: progress updates and Ctrl-C come between calls.
_CHUNK = 4096


class NetworkLike(Protocol):
    """What matching needs from a :class:`roadpred.network.RoadNetwork`."""

    core: _core.Network
    edge_id: npt.NDArray[np.int64]
    fingerprint: str
    crs_metric: str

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
        0.0, "Backward move allowed along one segment at no cost (m), for GPS jitter."
    )
    max_speed_kmh: float = option(
        0.0, "Reject transitions faster than this given timestamps (km/h); 0 = off."
    )
    fallback_delta_m: float = option(
        0.0,
        "When a pair beyond delta would split a trip, search the network up to this distance "
        "(m) on the fly; 0 = off (split instead).",
    )
    threads: int = option(0, "Worker threads (0 = all cores).")
    crs: str | None = option(
        None,
        "CRS of x/y trip columns (e.g. EPSG:3006 or EPSG:4326); default: the network's metric CRS.",
    )
    sort_by_time: bool = option(
        True,
        "Match each trip's points in time order, sorting rows that are out of order (counted); "
        "off: the given order, a time before the previous point's is skipped as bad_time.",
    )
    max_lattice_gb: float = option(
        4.0,
        "Refuse a trip whose candidate lattice (k x its points, ~80 bytes each) would exceed "
        "this many GB; 0 = no limit.",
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
            self.fallback_delta_m == 0
            or (self.fallback_delta_m > self.delta_m and np.isfinite(self.fallback_delta_m)),
            "fallback_delta_m",
            self.fallback_delta_m,
            "0 (off) or a finite distance larger than delta_m",
        )
        check(self.threads >= 0, "threads", self.threads, ">= 0 (0 = all cores)")
        check(
            self.max_lattice_gb >= 0 and np.isfinite(self.max_lattice_gb),
            "max_lattice_gb",
            self.max_lattice_gb,
            ">= 0 (0 = no limit)",
        )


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
    gb = cfg.k * n * LATTICE_STATE_BYTES / 1e9
    if gb > cfg.max_lattice_gb:
        raise MatchError(
            f"trip {trip_ids[i]!r} has {n:,} points: its candidate lattice (k {cfg.k} x {n:,} "
            f"points) would take about {gb:.1f} GB, above --max-lattice-gb "
            f"{cfg.max_lattice_gb:g}; lower --k, split long trips (`roadpred gps clean`), or "
            f"raise --max-lattice-gb to {math.ceil(gb)}"
        )


# ---------------------------------------------------------------------------------------- UBODT


def build_ubodt(net: NetworkLike, *, delta_m: float, threads: int = 0) -> _core.Ubodt:
    """Build the UBODT of ``net`` (bounded Dijkstra from every intersection)."""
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
    """Read a UBODT file, checking it belongs to ``net`` (and was built with ``delta_m``).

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


def _ubodt_name(net: NetworkLike, delta_m: float) -> str:
    key = hashlib.sha256(f"{net.fingerprint}|{float(delta_m)!r}".encode()).hexdigest()[:16]
    return f"ubodt-{float(delta_m):g}m-{key}.bin"


def ubodt_cached(
    net: NetworkLike, *, delta_m: float, cache_dir: str | Path | None, threads: int = 0
) -> _core.Ubodt:
    """The UBODT of ``net`` for ``delta_m``: read from ``cache_dir`` when a file for this network
    fingerprint and delta is there and valid, built (and saved there) otherwise."""
    if cache_dir is None:
        return build_ubodt(net, delta_m=delta_m, threads=threads)
    path = Path(cache_dir) / _ubodt_name(net, delta_m)
    if path.exists():
        try:
            return load_ubodt(net, path, delta_m=delta_m)
        except MatchError as e:
            log.warning("rebuilding the UBODT: %s", e)
    ub = build_ubodt(net, delta_m=delta_m, threads=threads)
    try:
        save_ubodt(ub, path)
    except OSError as e:  # a read-only network directory must not stop matching
        log.warning("cannot cache the UBODT at %s: %s", path, e)
    return ub


# ---------------------------------------------------------------------------------------- trips

_T_COLS = ("t", "time", "timestamp", "datetime", "ts")


def _seconds(col: pd.Series) -> npt.NDArray[np.float64]:
    """Timestamps as float seconds (numbers as they are; datetimes and ISO strings since 1970)."""
    import pandas as pd

    if pd.api.types.is_numeric_dtype(col) and not pd.api.types.is_bool_dtype(col):
        return col.to_numpy(dtype=np.float64, na_value=np.nan)
    num = pd.to_numeric(col, errors="coerce")
    if num.notna().any():  # numbers written as text: every value must be one
        bad = num.isna() & col.notna()
        if not bad.any():
            return num.to_numpy(dtype=np.float64, na_value=np.nan)
        raise MatchError(
            f"time column {col.name!r}: {int(bad.sum())} value(s) are not numbers (first: "
            f"{col[bad].iloc[0]!r}, row {int(np.flatnonzero(bad.to_numpy())[0]) + 1}); fix the "
            "column or drop it"
        )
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
    if bad.any():
        first = col[bad].iloc[0]
        raise MatchError(
            f"time column {col.name!r}: {int(bad.sum())} value(s) are neither numbers nor "
            f"timestamps (first: {first!r}, row {int(np.flatnonzero(bad.to_numpy())[0]) + 1}); "
            "fix the column or drop it"
        )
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
    if bad.any():
        raise MatchError(
            f"column {col!r}: {int(bad.sum())} value(s) are not numbers (first: "
            f"{c[bad].iloc[0]!r}, row {int(np.flatnonzero(bad.to_numpy())[0]) + 1})"
        )
    return num.to_numpy(np.float64, na_value=np.nan)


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
        )
    lon, lat = (
        find_column(df.columns, ("lon", "longitude", "lng")),
        find_column(df.columns, ("lat", "latitude")),
    )
    xc, yc = find_column(df.columns, ("x",)), find_column(df.columns, ("y",))
    if crs is not None:
        import pyproj

        try:
            user_crs = pyproj.CRS.from_user_input(crs)
        except pyproj.exceptions.CRSError:
            raise MatchError(
                f"unknown CRS {crs!r} (--crs); give an EPSG code such as EPSG:3006 or EPSG:4326"
            ) from None
        if lon and lat and not user_crs.is_geographic:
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
        raise MatchError(f"trips need lon/lat or x/y columns; got {list(df.columns)}")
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
        ubodt = ubodt_cached(net, delta_m=cfg.delta_m, cache_dir=cache_dir, threads=cfg.threads)
    elif ubodt.fingerprint != net.fingerprint:
        raise MatchError(
            f"the UBODT was built for network {ubodt.fingerprint[:12]}…, not this one "
            f"({net.fingerprint[:12]}…); rebuild it"
        )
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
            k=cfg.k,
            radius_m=cfg.radius_m,
            gps_error_m=cfg.gps_error_m,
            reverse_tolerance_m=cfg.reverse_tolerance_m,
            max_speed_mps=cfg.max_speed_kmh / 3.6,
            fallback_delta_m=cfg.fallback_delta_m,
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
    return MatchResult(
        trip_ids=batch.trip_ids,
        raw=raw,
        edge_id=np.asarray(net.edge_id, dtype=np.int64),
        point_offsets=batch.offsets,
        input_row=batch.row,
        seconds=seconds,
        vehicle_ids=batch.vehicle_ids,
        time_sorted_trips=batch.time_sorted_trips,
    )
