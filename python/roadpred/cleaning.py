"""Cleaning of raw GPS fixes into trips.

:func:`clean_trips` applies the rules of :class:`CleanConfig` in a fixed order, fully vectorised,
and returns a report with a count per rule; :func:`gps_clean` does it file to file, in parts
when the input is large.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.parquet as pq

from roadpred._errors import GPSError
from roadpred._geo import near_m
from roadpred._io import atomic_path, write_json
from roadpred._lazy import LazyModule
from roadpred.config import check, option
from roadpred.trips import (
    NAT_MS,
    TRIPS_COLUMNS,
    epoch_ms,
    read_trips,
    report_path,
    trips_schema,
)

if TYPE_CHECKING:
    import pandas as pd
else:
    pd = LazyModule("pandas")

__all__ = ["BBOX_PRESETS", "CleanConfig", "CleanReport", "clean_trips", "gps_clean"]

#: Named bounding boxes ``(lon_min, lat_min, lon_max, lat_max)``; ``tdrive`` is the paper's box.
BBOX_PRESETS: dict[str, tuple[float, float, float, float]] = {
    "tdrive": (116.14, 39.74, 116.80, 40.10),
    "chengdu": (103.26, 30.29, 104.61, 31.04),
}


@dataclass
class CleanConfig:
    """Options of ``roadpred gps clean``: each rule with its threshold (0 switches a rule off)."""

    bbox: str = option(
        "",
        "keep fixes inside a box: a preset (tdrive = the paper's lat 39.74..40.10, lon "
        "116.14..116.80; chengdu) or lon_min,lat_min,lon_max,lat_max; '' = no box",
    )
    sort_by_time: bool = option(
        True,
        "sort each trip's fixes by time (off: drop fixes not later than an earlier fix)",
    )
    max_speed_kmh: float = option(150.0, "drop fixes implying a speed above this (0 = off)")
    jump_m: float = option(
        2000.0,
        "drop isolated jumps: a fix farther than this from both neighbours while they are "
        "closer than this to each other (0 = off)",
    )
    stationary_m: float = option(
        10.0,
        "compress stationary runs (consecutive fixes closer than this) to their first and "
        "last fix; a stop longer than max_gap_s then ends the trip (0 = off)",
    )
    max_gap_s: float = option(600.0, "cut a trip where two fixes are more than this apart in time")
    split_on_occupied: bool = option(True, "cut a trip where the occupied flag changes")
    min_points: int = option(3, "drop trips with fewer fixes than this")
    min_duration_s: float = option(60.0, "drop trips shorter than this (seconds)")
    memory_rows: int = option(
        4_000_000,
        "gps clean: clean at most about this many fixes at once; a larger input is split by "
        "trip into parts cleaned one after another (same result, bounded memory)",
    )

    def validate(self) -> None:
        self.box()
        check(self.memory_rows >= 1000, "memory_rows", self.memory_rows, ">= 1000")
        check(self.max_speed_kmh >= 0, "max_speed_kmh", self.max_speed_kmh, ">= 0")
        check(self.jump_m >= 0, "jump_m", self.jump_m, ">= 0")
        check(self.stationary_m >= 0, "stationary_m", self.stationary_m, ">= 0")
        check(self.max_gap_s > 0, "max_gap_s", self.max_gap_s, "> 0")
        check(self.min_points >= 1, "min_points", self.min_points, ">= 1")
        check(self.min_duration_s >= 0, "min_duration_s", self.min_duration_s, ">= 0")

    def box(self) -> tuple[float, float, float, float] | None:
        """The bounding box ``(lon_min, lat_min, lon_max, lat_max)``, or None."""
        if not self.bbox:
            return None
        if self.bbox in BBOX_PRESETS:
            return BBOX_PRESETS[self.bbox]
        try:
            vals = tuple(float(x) for x in self.bbox.split(","))
        except ValueError:
            vals = ()
        check(
            len(vals) == 4 and vals[0] < vals[2] and vals[1] < vals[3],
            "bbox",
            self.bbox,
            f"a preset ({', '.join(BBOX_PRESETS)}) or lon_min,lat_min,lon_max,lat_max",
        )
        return vals  # type: ignore[return-value]


@dataclass
class CleanReport:
    """Counts of a cleaning run, one per rule, in the order the rules apply."""

    counts: dict[str, int]
    config: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return {"counts": self.counts, "config": self.config}

    def rows(self) -> list[tuple[str, int, str]]:
        return [(k, v, _RULE_HELP.get(k, "")) for k, v in self.counts.items()]


_RULE_HELP = {
    "input_points": "fixes read",
    "input_trips": "trips (or vehicles) read",
    "invalid_coords": "fixes with NaN, 0/0 or out-of-range coordinates, or no time",
    "outside_bbox": "fixes outside the bounding box",
    "non_increasing_time": "fixes not later than an earlier fix of the trip",
    "duplicate_time": "fixes with the same time as the previous fix",
    "isolated_jump": "fixes far from both neighbours",
    "speed_outlier": "fixes implying a speed above max_speed_kmh",
    "stationary_compressed": "fixes inside stationary runs",
    "cut_at_gap": "trip cuts at time gaps above max_gap_s",
    "cut_at_occupied": "trip cuts at changes of the occupied flag",
    "cut_at_speed": "trip cuts at a remaining jump above max_speed_kmh",
    "short_trips": "trips dropped (too few fixes or too short)",
    "short_trip_points": "fixes of the dropped trips",
    "output_points": "fixes kept",
    "output_trips": "trips kept",
}


def clean_trips(
    df: pd.DataFrame, config: CleanConfig | None = None
) -> tuple[pd.DataFrame, CleanReport]:
    """Clean raw fixes into trips (vectorised over all trips at once).

    Rules, in order: invalid coordinates; bounding box; non-increasing / duplicate times;
    isolated jumps; speed outliers (a fix whose speed from the previous *and* to the next fix is
    above ``max_speed_kmh``, or an end fix with one such leg; repeated until stable); stationary
    runs compressed; trips cut at time gaps, changes of the occupied flag and remaining
    impossible jumps; short trips dropped.

    Parameters
    ----------
    df
        Fixes in the trips schema (``trip_id, vehicle_id, t, lon, lat`` [, ``occupied``]).
    config
        The rules' thresholds.

    Returns
    -------
    (DataFrame, CleanReport)
        Cleaned fixes sorted by ``trip_id, t`` with new dense ``trip_id`` (0..n-1) and the input
        trip in ``source_trip_id`` (the input's own ``source_trip_id`` where it has one, such as
        Porto's ``TRIP_ID`` kept by the import); and the counts per rule.
    """
    cfg = config or CleanConfig()
    cfg.validate()
    missing = [c for c in ("trip_id", "vehicle_id", "t", "lon", "lat") if c not in df.columns]
    if missing:
        raise GPSError(f"clean_trips: columns {missing} missing from the input")
    counts: dict[str, int] = {"input_points": len(df), "input_trips": int(df["trip_id"].nunique())}

    trip = df["trip_id"].to_numpy(dtype=np.int64)
    epoch = pd.api.types.is_numeric_dtype(df["t"]) and not pd.api.types.is_bool_dtype(df["t"])
    if epoch:
        # epoch numbers, as `gps import` reads them (pd.to_datetime took them for ns: every
        # fix of a trip fell in one ms, and all were dropped as duplicate times)
        t = epoch_ms(df["t"].to_numpy(dtype=np.float64, na_value=np.nan))
    else:
        t_col = pd.to_datetime(df["t"], utc=True)
        t = t_col.dt.tz_localize(None).to_numpy(dtype="datetime64[ms]").astype(np.int64)
    lon = df["lon"].to_numpy(dtype=np.float64)
    lat = df["lat"].to_numpy(dtype=np.float64)
    has_occ = "occupied" in df.columns
    # a missing flag (-1) differs from both 0 and 1, so the trip is cut around it
    occ = (
        pd.to_numeric(df["occupied"], errors="coerce").fillna(-1).to_numpy(dtype=np.int64)
        if has_occ
        else np.zeros(len(df), np.int64)
    )
    t_read = t  # per row of df, for the output of epoch numbers
    idx = np.arange(len(df))  # rows of df still kept

    def keep(mask: npt.NDArray[np.bool_], name: str) -> None:
        nonlocal idx, trip, t, lon, lat, occ
        dropped = len(mask) - int(np.count_nonzero(mask))
        counts[name] = counts.get(name, 0) + dropped
        if dropped:
            idx, trip, t, lon, lat, occ = (a[mask] for a in (idx, trip, t, lon, lat, occ))

    # 1. invalid coordinates (and missing times)
    with np.errstate(invalid="ignore"):
        valid = (
            np.isfinite(lon)
            & np.isfinite(lat)
            & (np.abs(lon) <= 180)
            & (np.abs(lat) <= 90)
            & ~((np.abs(lon) < 1e-9) & (np.abs(lat) < 1e-9))
            & (t != NAT_MS)
        )
    keep(valid, "invalid_coords")
    # 2. bounding box
    box = cfg.box()
    if box is not None:
        keep((lon >= box[0]) & (lon <= box[2]) & (lat >= box[1]) & (lat <= box[3]), "outside_bbox")
    else:
        counts["outside_bbox"] = 0
    # 3. order, non-increasing and duplicate times
    order = np.lexsort((t, trip)) if cfg.sort_by_time else np.argsort(trip, kind="stable")
    idx, trip, t, lon, lat, occ = (a[order] for a in (idx, trip, t, lon, lat, occ))
    same = np.r_[False, trip[1:] == trip[:-1]][: len(trip)]
    if cfg.sort_by_time:
        counts["non_increasing_time"] = 0
    else:
        prev_max = pd.Series(t).groupby(trip).cummax().groupby(trip).shift(1).to_numpy()
        with np.errstate(invalid="ignore"):
            keep(~(same & (t < np.nan_to_num(prev_max, nan=-np.inf))), "non_increasing_time")
        same = np.r_[False, trip[1:] == trip[:-1]][: len(trip)]
    keep(~(same & np.r_[False, t[1:] == t[:-1]][: len(t)]), "duplicate_time")

    def legs() -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """(same trip as previous, distance to previous (m), time since previous (s))."""
        s = np.r_[False, trip[1:] == trip[:-1]][: len(trip)]
        d = np.r_[np.inf, near_m(lon[:-1], lat[:-1], lon[1:], lat[1:])][: len(lon)]
        dt = np.r_[np.inf, (t[1:] - t[:-1]) / 1000.0][: len(t)]
        return s, d, dt

    # 4. isolated jumps: far from both neighbours, neighbours close to each other
    if cfg.jump_m > 0 and len(t) > 2:
        s, d, _ = legs()
        inner = s & np.r_[s[1:], False]
        d_next = np.r_[d[1:], np.inf]
        d_skip = np.r_[np.inf, near_m(lon[:-2], lat[:-2], lon[2:], lat[2:]), np.inf]
        keep(
            ~(inner & (d > cfg.jump_m) & (d_next > cfg.jump_m) & (d_skip < cfg.jump_m)),
            "isolated_jump",
        )
    else:
        counts["isolated_jump"] = 0
    # 5. speed outliers
    counts["speed_outlier"] = 0
    if cfg.max_speed_kmh > 0:
        vmax = cfg.max_speed_kmh / 3.6
        for _ in range(8):
            s, d, dt = legs()
            fast_in = s & (d > vmax * dt)
            fast_out = np.r_[fast_in[1:], False][: len(s)]
            first = ~s
            last = ~np.r_[s[1:], False][: len(s)]
            drop = (fast_in & fast_out) | (fast_in & last) | (fast_out & first)
            if not drop.any():
                break
            keep(~drop, "speed_outlier")
    # 6. stationary runs: keep the first and last fix of each run
    if cfg.stationary_m > 0 and len(t) > 2:
        s, d, _ = legs()
        still = s & (d < cfg.stationary_m)
        keep(~(still & np.r_[still[1:], False]), "stationary_compressed")
    else:
        counts["stationary_compressed"] = 0
    # 7. cut into trips
    s, d, dt = legs()
    gap = s & (dt > cfg.max_gap_s)
    occ_cut = (
        s & ~gap & np.r_[False, occ[1:] != occ[:-1]][: len(occ)]
        if has_occ and cfg.split_on_occupied
        else np.zeros(len(s), bool)
    )
    speed_cut = (
        s & ~gap & ~occ_cut & (d > cfg.max_speed_kmh / 3.6 * dt)
        if cfg.max_speed_kmh > 0
        else np.zeros(len(s), bool)
    )
    counts["cut_at_gap"] = int(gap.sum())
    counts["cut_at_occupied"] = int(occ_cut.sum())
    counts["cut_at_speed"] = int(speed_cut.sum())
    new_trip = np.cumsum(~s | gap | occ_cut | speed_cut) - 1
    # 8. short trips
    if len(new_trip):
        sizes = np.bincount(new_trip)
        starts = np.r_[0, np.cumsum(sizes)[:-1]]
        dur = (t[starts + sizes - 1] - t[starts]) / 1000.0
        ok_trip = (sizes >= cfg.min_points) & (dur >= cfg.min_duration_s)
        ok = ok_trip[new_trip]
    else:
        ok_trip = np.zeros(0, bool)
        ok = np.zeros(0, bool)
    counts["short_trips"] = int((~ok_trip).sum())
    counts["short_trip_points"] = int((~ok).sum())
    src_trip = trip[ok]
    new_trip = new_trip[ok]
    idx = idx[ok]
    dense = (
        np.unique(new_trip, return_inverse=True)[1].astype(np.int64) if len(new_trip) else new_trip
    )
    out = df.iloc[idx].reset_index(drop=True).copy()
    if epoch:  # written as the trips schema's timestamps, not as the numbers read
        out["t"] = pd.to_datetime(t_read[idx], unit="ms", utc=True)
    out.insert(0, "trip_id_new", dense)
    out = out.drop(columns=["trip_id"]).rename(columns={"trip_id_new": "trip_id"})
    if "source_trip_id" not in out.columns:  # else keep the source's own key (Porto's TRIP_ID)
        out["source_trip_id"] = src_trip
    cols = ["trip_id", "vehicle_id", "t", "lon", "lat"] + (["occupied"] if has_occ else [])
    cols += ["source_trip_id"]
    out = out[cols]
    counts["output_points"] = len(out)
    counts["output_trips"] = int(len(ok_trip) - counts["short_trips"])
    return out, CleanReport(counts=counts, config=dataclasses.asdict(cfg))


def cleaned_schema(out: pd.DataFrame) -> pa.Schema:
    """The Arrow schema of a table from :func:`clean_trips`: the trips schema plus
    ``source_trip_id`` (the input's trip id, or the source's own string key where the import
    kept one)."""
    integer = pd.api.types.is_integer_dtype(out["source_trip_id"].dtype)
    key = pa.int64() if integer else pa.string()
    return trips_schema(occupied="occupied" in out.columns).append(pa.field("source_trip_id", key))


def gps_clean(
    input: str | Path, output: str | Path, *, config: CleanConfig | None = None
) -> CleanReport:
    """Clean a trips Parquet into trips (see :func:`clean_trips`); writes ``output`` and
    ``<output>.report.json`` atomically and returns the report.

    An input of more than ``config.memory_rows`` fixes is first split by trip into parts (each
    trip whole in one part), which are cleaned one after another; trip ids stay dense overall.
    """
    cfg = config or CleanConfig()
    cfg.validate()
    in_path = Path(input)
    if not in_path.exists():
        raise FileNotFoundError(f"trips file {in_path} does not exist")
    try:
        pf = pq.ParquetFile(in_path)
    except (OSError, pa.ArrowException) as e:
        raise GPSError(
            f"{in_path}: not a trips Parquet file ({e}); make one with `roadpred gps import`"
        ) from None
    n_rows = pf.metadata.num_rows
    kinds = {
        "trip_id": (pa.types.is_integer, "integers"),
        "t": (lambda t: pa.types.is_timestamp(t) or pa.types.is_integer(t), "timestamps"),
        "lon": (lambda t: pa.types.is_floating(t) or pa.types.is_integer(t), "numbers"),
        "lat": (lambda t: pa.types.is_floating(t) or pa.types.is_integer(t), "numbers"),
    }
    for name, (ok, what) in kinds.items():
        i = pf.schema_arrow.get_field_index(name)
        if i >= 0 and not ok(pf.schema_arrow.field(i).type):
            raise GPSError(
                f"{in_path}: column {name!r} holds {pf.schema_arrow.field(i).type}, not {what}: "
                "not a trips table written by `roadpred gps import`; import it first"
            )
    parts = max(1, math.ceil(n_rows / cfg.memory_rows))
    out_path = Path(output)
    report: CleanReport | None = None
    with atomic_path(out_path) as tmp:
        writer: pq.ParquetWriter | None = None
        offset = 0
        try:
            for df in _trip_parts(in_path, parts, tmp.parent):
                out, rep_k = clean_trips(df, cfg)
                out["trip_id"] += offset
                offset += rep_k.counts["output_trips"]
                schema = cleaned_schema(out)
                table = pa.Table.from_pandas(out, schema=schema, preserve_index=False)
                if writer is None:
                    writer = pq.ParquetWriter(tmp, schema, compression="zstd")
                writer.write_table(table)
                if report is None:
                    report = rep_k
                else:
                    for k, v in rep_k.counts.items():
                        report.counts[k] += v
        finally:
            if writer is not None:
                writer.close()
    assert report is not None
    d = report.to_dict()
    d["input"], d["output"], d["parts"] = str(input), str(out_path), parts
    write_json(report_path(out_path), d)
    return report


def _trip_parts(path: Path, parts: int, scratch: Path) -> Iterator[pd.DataFrame]:
    """The trips of ``path`` as ``parts`` DataFrames, each trip whole in one of them."""
    if parts == 1:
        yield read_trips(path, require=TRIPS_COLUMNS)
        return
    pf = pq.ParquetFile(path)
    names = [scratch / f"part-{k}.parquet" for k in range(parts)]
    writers = [pq.ParquetWriter(n, pf.schema_arrow) for n in names]
    try:
        for batch in pf.iter_batches(batch_size=1 << 20):
            trip = batch.column("trip_id").to_numpy(zero_copy_only=False).astype(np.uint64)
            # Fibonacci hashing spreads consecutive trip ids over the parts
            with np.errstate(over="ignore"):
                bucket = (trip * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(40)
            bucket = (bucket % np.uint64(parts)).astype(np.int64)
            for k in range(parts):
                writers[k].write_table(pa.Table.from_batches([batch.filter(pa.array(bucket == k))]))
    finally:
        for w in writers:
            w.close()
    for n in names:
        df = read_trips(n, require=TRIPS_COLUMNS)
        n.unlink()
        yield df
