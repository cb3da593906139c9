"""GPS readers: the public taxi datasets, as distributed, into one trips table.

:func:`gps_import` and :func:`read_gps` turn a dataset *as it is distributed* into one Parquet
table of fixes in the trips schema of :mod:`roadpred.trips`.

Formats: ``tdrive`` (folder / .tar.gz / .zip of per-taxi text files, header optional),
``chengdu`` (2014 competition CSV ``id, latitude, longitude, occupied, time``, header optional),
``deeptte`` (DeepTTE JSON lines of Chengdu trips), ``porto`` (ECML/PKDD 2015 CSV with POLYLINE at
15 s), ``csv`` and ``parquet`` (generic, with a column mapping), ``gpx`` (the track points of
GPX files, read by GDAL through pyogrio: one vehicle per file, one trip per track segment).

Reading streams: inputs are cut into blocks of whole lines, each block is parsed with pyarrow's
CSV reader (fast path); a block that has any bad line is parsed again line by line (exact path),
which counts every malformed line and remembers file and line number of the first few. Chunks are
written incrementally with a :class:`pyarrow.parquet.ParquetWriter` to a temporary file that is
renamed onto the output when complete, so memory stays a small multiple of one chunk.
"""

from __future__ import annotations

import csv
import dataclasses
import gzip
import io
import json
import math
import re
import tarfile
import time
import zipfile
import zlib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from roadpred._errors import GPSError
from roadpred._geo import gcj02_to_wgs84
from roadpred._io import atomic_path, write_json
from roadpred._lazy import LazyModule
from roadpred._tables import find_column
from roadpred.config import check, option
from roadpred.trips import NAT_MS, crs_option, epoch_ms, report_path, trips_schema, user_crs

if TYPE_CHECKING:
    import pandas as pd
else:
    pd = LazyModule("pandas")

__all__ = ["FORMATS", "ImportConfig", "ImportReport", "gps_import", "read_gps"]

FORMATS = ("tdrive", "chengdu", "deeptte", "porto", "csv", "parquet", "gpx")

# Default time zone of naive timestamps per format (T-Drive and Chengdu log Beijing time).
_DEFAULT_TZ = {"tdrive": "Asia/Shanghai", "chengdu": "Asia/Shanghai", "deeptte": "Asia/Shanghai"}

_NULLS = ["", "nan", "NaN", "NAN", "null", "NULL", "NA", "None"]
_BLOCK_BYTES = 8 << 20


# --------------------------------------------------------------------------- configs


@dataclass
class ImportConfig:
    """Options of ``roadpred gps import``."""

    format: str = option("tdrive", f"input format: {'|'.join(FORMATS)}")
    id_col: str = option("id", "csv/parquet: column with the vehicle id")
    lon_col: str = option("lon", "csv/parquet: column with the longitude")
    lat_col: str = option("lat", "csv/parquet: column with the latitude")
    time_col: str = option("time", "csv/parquet: column with the time (epoch s/ms or ISO text)")
    trip_col: str = option("", "csv/parquet: column with a trip id ('' = one trip per vehicle)")
    occupied_col: str = option("", "csv/parquet: column with an occupied flag ('' = none)")
    delimiter: str = option(",", "csv: field delimiter ('\\t' for a tab)")
    time_unit: str = option("auto", "unit of numeric times: auto|s|ms (auto: ms when > 1e11)")
    tz: str = option(
        "",
        "time zone of naive timestamps ('' = format default: Asia/Shanghai for "
        "tdrive/chengdu/deeptte, UTC otherwise)",
    )
    deeptte_month: str = option("2014-08", "deeptte: year-month that dateID (day) refers to")
    gcj02: bool = option(False, "convert coordinates from GCJ-02 to WGS-84")
    crs: str | None = crs_option(
        "lon/lat (WGS-84); csv/parquet: --lon-col / --lat-col name the x / y columns"
    )
    strict: bool = option(False, "stop at the first malformed line instead of skipping it")
    chunk_rows: int = option(
        250_000, "approximate rows per chunk held in memory and written (peak ~300 B per row)"
    )
    max_listed_errors: int = option(20, "malformed lines listed in the report (all are counted)")

    def validate(self) -> None:
        check(self.format in FORMATS, "format", self.format, f"one of {', '.join(FORMATS)}")
        check(self.time_unit in ("auto", "s", "ms"), "time_unit", self.time_unit, "auto, s or ms")
        check(
            len(self.delimiter) == 1 or self.delimiter == "\\t",
            "delimiter",
            self.delimiter,
            "a single character (or \\t for a tab)",
        )
        check(self.chunk_rows >= 1000, "chunk_rows", self.chunk_rows, ">= 1000")
        check(self.max_listed_errors >= 0, "max_listed_errors", self.max_listed_errors, ">= 0")
        check(
            re.fullmatch(r"\d{4}-\d{2}", self.deeptte_month) is not None,
            "deeptte_month",
            self.deeptte_month,
            "YYYY-MM",
        )
        if self.tz:
            try:
                pd.Timestamp("2000-01-01").tz_localize(self.tz)
            except Exception:
                check(False, "tz", self.tz, "an IANA time zone such as UTC or Asia/Shanghai")
        for name in ("id_col", "lon_col", "lat_col", "time_col"):
            check(bool(getattr(self, name)), name, getattr(self, name), "a column name")
        if self.crs is not None:
            check(
                self.format in ("csv", "parquet"),
                "crs",
                self.crs,
                f"only for --format csv or parquet (x/y columns), not {self.format}",
            )
            user_crs(self.crs)

    def column_roles(self) -> dict[str, str]:
        """csv/parquet: the column of each role (id, lon, lat, time; trip, occupied if set)."""
        roles = {"id": self.id_col, "lon": self.lon_col, "lat": self.lat_col, "time": self.time_col}
        if self.trip_col:
            roles["trip"] = self.trip_col
        if self.occupied_col:
            roles["occupied"] = self.occupied_col
        return roles

    @property
    def time_zone(self) -> str:
        return self.tz or _DEFAULT_TZ.get(self.format, "UTC")


@dataclass
class ImportReport:
    """What an import read: counts, and the first malformed lines as ``file:line: reason``."""

    format: str
    input: str
    output: str
    files: int = 0
    points: int = 0
    vehicles: int = 0
    trips: int = 0
    malformed: int = 0
    malformed_examples: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# --------------------------------------------------------------------------- problems


class _Problems:
    """Counts malformed lines, keeps the first few, raises at the first one when strict."""

    def __init__(self, *, strict: bool, keep: int) -> None:
        self.strict = strict
        self.keep = keep
        self.count = 0
        self.examples: list[str] = []

    def add(self, source: str, line: int | str, reason: str) -> None:
        msg = f"{source}:{line}: {reason}"
        if self.strict:
            raise GPSError(f"{msg} (fix or drop the line, or import without --strict to skip it)")
        self.count += 1
        if len(self.examples) < self.keep:
            self.examples.append(msg)


# --------------------------------------------------------------------------- value parsing


def _strings(arr: pa.Array | pa.ChunkedArray, *, trim: bool = True) -> pa.Array:
    if isinstance(arr, pa.ChunkedArray):
        arr = arr.combine_chunks()
    if not pa.types.is_string(arr.type):
        arr = pc.cast(arr, pa.string())
    return pc.utf8_trim_whitespace(arr) if trim else arr


def _parse_numbers(arr: pa.Array) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
    """Strings -> float64; null-like text becomes NaN. Returns (values, unparsable mask)."""
    if isinstance(arr, pa.ChunkedArray):
        arr = arr.combine_chunks()
    if pa.types.is_floating(arr.type) or pa.types.is_integer(arr.type):
        values = pc.cast(arr, pa.float64()).to_numpy(zero_copy_only=False)
        return np.asarray(values, dtype=np.float64), np.zeros(len(arr), dtype=bool)
    s = _strings(arr)
    is_null = pc.fill_null(pc.or_(pc.is_null(s), pc.is_in(s, pa.array(_NULLS))), True)
    s = pc.if_else(is_null, pa.scalar(None, pa.string()), s)
    try:
        values = pc.cast(s, pa.float64()).to_numpy(zero_copy_only=False)
        return values.astype(np.float64, copy=False), np.zeros(len(s), dtype=bool)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        ser = pd.Series(s.to_pylist(), dtype=object)
        values = pd.to_numeric(ser, errors="coerce").to_numpy(dtype=np.float64, na_value=np.nan)
        bad = np.isnan(values) & ~is_null.to_numpy(zero_copy_only=False)
        return values, bad


def _bad_lonlat(
    lon: npt.NDArray[np.float64], lat: npt.NDArray[np.float64]
) -> npt.NDArray[np.bool_]:
    """Fixes that are not a place: NaN / inf (also empty cells), |lon| > 180 or |lat| > 90."""
    with np.errstate(invalid="ignore"):
        return ~(np.isfinite(lon) & np.isfinite(lat)) | (np.abs(lon) > 180) | (np.abs(lat) > 90)


_OFFSET = re.compile(r"(?:Z|[+-]\d{2}:?\d{2})$")


def _localize(naive: pd.Series, tz: str) -> npt.NDArray[np.int64]:
    """Naive datetimes (local to ``tz``) -> int64 ms since the epoch, UTC; NaT (also for local
    times that do not exist or are ambiguous at a clock change) -> INT64 min."""
    ser = pd.Series(pd.to_datetime(naive, errors="coerce"))
    # pandas 3 parses at microsecond (or second) resolution: convert the unit explicitly instead
    # of assuming nanoseconds (see NOTES.md: astype("int64") // 10**9 silently merges fixes).
    ms = ser.to_numpy(dtype="datetime64[ms]").astype(np.int64)
    valid = np.flatnonzero(ms != NAT_MS)
    if tz == "UTC" or len(valid) == 0:
        return ms
    # The UTC offset is looked up once per local hour (clock changes fall on whole hours in
    # practice; an hour whose start and end offsets differ is converted value by value).
    h = ms[valid] // 3_600_000
    lo, hi = int(h.min()), int(h.max())
    if hi - lo < 4_000_000:  # < 450 years: a lookup table instead of a sort
        present = np.zeros(hi - lo + 1, dtype=bool)
        present[h - lo] = True
        hours = np.flatnonzero(present) + lo
        inv = np.cumsum(present)[h - lo] - 1
    else:
        hours, inv = np.unique(h, return_inverse=True)
    starts = pd.DatetimeIndex((hours * 3_600_000).astype("datetime64[ms]"))
    off0 = _utc_offset_ms(starts, tz)
    off1 = _utc_offset_ms(starts + pd.Timedelta(milliseconds=3_599_999), tz)
    off = np.where(off0 == off1, off0, NAT_MS)[inv]
    out = np.full(len(ms), NAT_MS, dtype=np.int64)
    exact = off == NAT_MS
    out[valid[~exact]] = ms[valid[~exact]] - off[~exact]
    if exact.any():
        sub = pd.DatetimeIndex(ms[valid[exact]].astype("datetime64[ms]"))
        loc = sub.tz_localize(tz, ambiguous="NaT", nonexistent="NaT").tz_convert("UTC")
        out[valid[exact]] = loc.tz_localize(None).to_numpy(dtype="datetime64[ms]").astype(np.int64)
    return out


def _utc_offset_ms(local: pd.DatetimeIndex, tz: str) -> npt.NDArray[np.int64]:
    loc = local.tz_localize(tz, ambiguous="NaT", nonexistent="NaT")
    utc = loc.tz_convert("UTC").tz_localize(None)
    naive = local.to_numpy(dtype="datetime64[ms]").astype(np.int64)
    u = utc.to_numpy(dtype="datetime64[ms]").astype(np.int64)
    return np.where(u == NAT_MS, NAT_MS, naive - u)


def _parse_times(
    arr: pa.Array, *, tz: str, unit: str = "auto"
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
    """Time text (``YYYY-MM-DD HH:MM:SS``, other ISO 8601 forms, ``/`` dates, epoch s or ms,
    mixed in one column) -> int64 ms UTC. Returns (values, unparsable mask).

    Naive date-times are local to ``tz``; epoch numbers and texts with an offset are absolute.
    """
    if isinstance(arr, pa.ChunkedArray):
        arr = arr.combine_chunks()
    if pa.types.is_timestamp(arr.type) or pa.types.is_date(arr.type):
        if pa.types.is_date(arr.type) or arr.type.tz is None:
            naive = pc.cast(arr, pa.timestamp("ms")).to_numpy(zero_copy_only=False)
            vals = _localize(pd.Series(naive), tz)
        else:
            ms = pc.cast(pc.cast(arr, pa.timestamp("ms", tz="UTC")), pa.int64())
            vals = pc.fill_null(ms, NAT_MS).to_numpy(zero_copy_only=False).astype(np.int64)
        return vals, vals == NAT_MS
    s = _strings(arr)
    n = len(s)
    out = np.full(n, NAT_MS, dtype=np.int64)
    # 1. the common case, in C: "2008-02-02 16:06:08"
    fmt = "%Y-%m-%d %H:%M:%S"
    fast = pc.strptime(s, format=fmt, unit="s", error_is_null=True)
    # Arrow's strptime rolls impossible dates over (Feb 31 -> Mar 2, second 61): keep a value
    # only where its fields equal the digits of the text (pc.strftime would be ~10x slower).
    same = pc.and_kleene(pc.is_valid(fast), pc.equal(pc.utf8_length(s), 19))
    for start, part in ((8, pc.day), (17, pc.second)):
        # where the text matched the format, these two characters are digits
        digits = pc.if_else(same, pc.utf8_slice_codeunits(s, start, start + 2), "0")
        same = pc.and_kleene(same, pc.equal(part(fast), pc.cast(digits, pa.int64())))
    ok = pc.fill_null(same, False).to_numpy(zero_copy_only=False)
    if ok.any():
        naive_ms = pc.cast(fast, pa.int64()).to_numpy(zero_copy_only=False) * 1000
        if tz == "UTC":
            out[ok] = naive_ms[ok]
        else:
            out[ok] = _localize(pd.Series(naive_ms[ok].astype("datetime64[ms]")), tz)
    rest = np.flatnonzero(~ok)
    if len(rest) == 0:
        return out, np.zeros(n, dtype=bool)
    text = np.asarray(s.take(pa.array(rest)).to_pylist(), dtype=object)
    text = np.where(pd.isna(text), "", text)
    # 2. epoch numbers
    num = pd.to_numeric(pd.Series(text, dtype=object), errors="coerce").to_numpy(
        dtype=np.float64, na_value=np.nan
    )
    is_num = np.isfinite(num)
    if is_num.any():
        out[rest[is_num]] = epoch_ms(num[is_num], unit)
    # 3. other ISO 8601 forms ("2014/8/3 21:18:46", "T", fractions, offsets)
    others = np.flatnonzero(~is_num & (text != ""))
    if len(others):
        sub = pd.Series(text[others], dtype=object)
        has_off = sub.str.contains(_OFFSET).to_numpy(dtype=bool, na_value=False)
        if has_off.any():
            aware = pd.to_datetime(sub[has_off], format="ISO8601", errors="coerce", utc=True)
            vals = aware.dt.tz_localize(None).to_numpy(dtype="datetime64[ms]").astype(np.int64)
            out[rest[others[has_off]]] = vals
        if (~has_off).any():
            naive = pd.to_datetime(sub[~has_off], format="ISO8601", errors="coerce")
            out[rest[others[~has_off]]] = _localize(naive, tz)
    bad = out == NAT_MS
    return out, bad


# --------------------------------------------------------------------------- input members


def _natural_key(name: str) -> tuple[Any, ...]:
    return tuple(int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name))


_SUFFIXES: dict[str, tuple[str, ...]] = {
    "tdrive": (".txt", ".csv"),
    "chengdu": (".txt", ".csv"),
    "deeptte": (".json", ".jsonl", ".txt", ""),
    "porto": (".csv",),
    "csv": (".csv", ".txt", ".tsv"),
    "parquet": (".parquet", ".pq"),
    "gpx": (".gpx",),
}


def _wanted(name: str, fmt: str) -> bool:
    base = name.rsplit("/", 1)[-1]
    if not base or base.startswith(".") or "__MACOSX" in name:
        return False
    if base.endswith(".gz"):
        base = base[:-3]
    suffix = Path(base).suffix.lower()
    allowed = _SUFFIXES[fmt]
    return suffix in allowed or ("" in allowed and suffix not in (".md", ".gz", ".zip", ".tar"))


def _is_archive(path: Path) -> str:
    name = path.name.lower()
    if name.endswith((".tar.gz", ".tgz", ".tar", ".tar.bz2", ".tar.xz")):
        return "tar"
    if name.endswith(".zip"):
        return "zip"
    return ""


def _open_maybe_gz(name: str, raw: IO[bytes]) -> IO[bytes]:
    if name.lower().endswith(".gz"):
        return gzip.GzipFile(fileobj=raw)  # type: ignore[return-value]
    return raw


def _members(path: Path, fmt: str) -> tuple[int | None, Iterator[tuple[str, IO[bytes]]]]:
    """(number of members if known, iterator of (display name, binary stream))."""
    if not path.exists():
        raise FileNotFoundError(f"GPS input {path} does not exist")
    kind = _is_archive(path)
    if path.is_dir():
        files = sorted(
            (p for p in path.rglob("*") if p.is_file() and _wanted(p.name, fmt)),
            key=lambda p: _natural_key(str(p.relative_to(path))),
        )

        def it_dir() -> Iterator[tuple[str, IO[bytes]]]:
            for p in files:
                with p.open("rb") as raw, _open_maybe_gz(p.name, raw) as stream:
                    yield str(p), stream

        return len(files), it_dir()
    if kind == "zip":
        zf = zipfile.ZipFile(path)
        names = sorted(
            (i.filename for i in zf.infolist() if not i.is_dir() and _wanted(i.filename, fmt)),
            key=_natural_key,
        )

        def it_zip() -> Iterator[tuple[str, IO[bytes]]]:
            with zf:
                for n in names:
                    with zf.open(n) as raw, _open_maybe_gz(n, raw) as stream:
                        yield f"{path}!{n}", stream

        return len(names), it_zip()
    if kind == "tar":

        def it_tar() -> Iterator[tuple[str, IO[bytes]]]:
            # Stream mode: members are read in archive order without an index (bounded memory).
            with tarfile.open(path, mode="r|*") as tf:
                for m in tf:
                    if not m.isfile() or not _wanted(m.name, fmt):
                        continue
                    raw = tf.extractfile(m)
                    if raw is not None:
                        with raw, _open_maybe_gz(m.name, raw) as stream:
                            yield f"{path}!{m.name}", stream

        return None, it_tar()

    def it_one() -> Iterator[tuple[str, IO[bytes]]]:
        with path.open("rb") as raw, _open_maybe_gz(path.name, raw) as stream:
            yield str(path), stream

    return 1, it_one()


def _blocks(stream: IO[bytes], size: int) -> Iterator[tuple[int, bytes]]:
    """Whole-line blocks of a stream as (number of the first line, bytes ending in a newline)."""
    line_no = 1
    rest = b""
    while True:
        buf = stream.read(size)
        if not buf:
            break
        data = rest + buf
        cut = data.rfind(b"\n")
        if cut < 0:
            rest = data
            continue
        block, rest = data[: cut + 1], data[cut + 1 :]
        yield line_no, block
        line_no += block.count(b"\n")
    if rest:
        yield line_no, rest + b"\n"


# --------------------------------------------------------------------------- delimited formats


_SYNONYMS = {
    "id": ("id", "vehicle_id", "taxi_id", "taxiid", "driverid", "driver_id", "car_id", "carid"),
    "lat": ("lat", "latitude"),
    "lon": ("lon", "lng", "long", "longitude", "longitudes"),
    "occupied": ("occupied", "status", "state", "situation", "passenger", "carrying", "load"),
    "time": ("time", "timestamp", "datetime", "gps_time", "date_time", "t"),
}


@dataclass
class _Layout:
    """Which field index holds which role, and how many fields a line has."""

    ncols: int
    roles: dict[str, int]
    names: list[str]

    def key(self) -> tuple[Any, ...]:
        return (self.ncols, tuple(sorted(self.roles.items())))


def _split_header(line: str, delim: str) -> list[str]:
    return [f.strip().strip('"').strip("'").lstrip("\ufeff").strip() for f in line.split(delim)]


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _looks_like_header(fields: list[str]) -> bool:
    return not any(_is_number(f) for f in fields if f) and any(
        c.isalpha() for f in fields for c in f
    )


def _default_layout(fmt: str) -> _Layout | None:
    if fmt == "tdrive":
        return _Layout(4, {"id": 0, "time": 1, "lon": 2, "lat": 3}, ["id", "time", "lon", "lat"])
    if fmt == "chengdu":
        names = ["id", "lat", "lon", "occupied", "time"]
        return _Layout(5, {r: i for i, r in enumerate(names)}, names)
    return None


def _layout_from_header(fmt: str, fields: list[str], cfg: ImportConfig, source: str) -> _Layout:
    low = [f.lower() for f in fields]
    roles: dict[str, int] = {}
    if fmt == "tdrive":
        base = _default_layout("tdrive")
        assert base is not None
        if len(fields) != base.ncols:
            raise GPSError(f"{source}:1: T-Drive header {fields} should have 4 fields")
        return base
    if fmt == "chengdu":
        for role, names in _SYNONYMS.items():
            col = find_column(fields, names)
            if col is not None:
                roles[role] = fields.index(col)
        missing = [r for r in ("id", "lat", "lon", "time") if r not in roles]
        if missing:
            raise GPSError(
                f"{source}:1: Chengdu header {fields} has no column for {missing}; expected "
                "id, latitude, longitude, occupied, time (or no header in that order)"
            )
    elif fmt == "porto":
        want = {"trip": "trip_id", "id": "taxi_id", "time": "timestamp", "polyline": "polyline"}
        for role, name in want.items():
            if name not in low:
                raise GPSError(
                    f"{source}:1: Porto header {fields} has no {name.upper()} column; the "
                    "ECML/PKDD 2015 train.csv header is TRIP_ID,...,TIMESTAMP,...,POLYLINE"
                )
            roles[role] = low.index(name)
    else:
        for role, name in cfg.column_roles().items():
            if name in fields:
                roles[role] = fields.index(name)
            elif name.lower() in low:
                roles[role] = low.index(name.lower())
            else:
                # one field holding another delimiter: the file is split on the wrong one
                other = [d for d in (";", "\t", "|", ",") if len(fields) == 1 and d in fields[0]]
                hint = (
                    f"; the header is one field with {other[0]!r} in it: pass --delimiter "
                    + ("'\\t'" if other[0] == "\t" else repr(other[0]))
                    if other
                    else ""
                )
                raise GPSError(
                    f"{source}:1: no column {name!r} (for {role}) in the header {fields}; a "
                    "generic CSV needs a header line; map columns with --id-col / --lon-col / "
                    f"--lat-col / --time-col / --trip-col / --occupied-col{hint}"
                )
    return _Layout(len(fields), roles, fields)


@dataclass
class _Block:
    source: str
    first_line: int
    data: bytes
    layout: _Layout


class _Converter:
    """Turns string columns of one block into a trips table (rows with bad fields dropped)."""

    def __init__(self, cfg: ImportConfig, problems: _Problems) -> None:
        self.cfg = cfg
        self.problems = problems
        self.tz = cfg.time_zone
        self.trip_ids: dict[str, int] = {}  # trip key -> id, for formats whose trips have keys
        self.to_lonlat = None  # x/y in cfg.crs -> WGS-84 lon/lat
        if cfg.crs is not None:
            import pyproj

            self.to_lonlat = pyproj.Transformer.from_crs(
                user_crs(cfg.crs), "EPSG:4326", always_xy=True
            ).transform
        self.n_trips = 0
        self.vehicles: set[str] = set()
        self.occupied = cfg.format in ("chengdu", "deeptte") or bool(cfg.occupied_col)
        self.schema = trips_schema(occupied=self.occupied)
        if cfg.format == "porto":  # the source's TRIP_ID, as `gps clean` keeps source_trip_id
            self.schema = self.schema.append(pa.field("source_trip_id", pa.string()))

    def dense_trips(self, keys: pa.Array) -> npt.NDArray[np.int64]:
        """Dense trip ids (keys: strings) in order of first appearance across the import."""
        if len(keys) == 0:
            return np.zeros(0, dtype=np.int64)
        enc = pc.dictionary_encode(keys)  # dictionary in order of first appearance
        ids = np.empty(len(enc.dictionary), dtype=np.int64)
        for j, k in enumerate(enc.dictionary.to_pylist()):
            tid = self.trip_ids.get(k)
            if tid is None:
                tid = self.trip_ids[k] = self.n_trips
                self.n_trips += 1
            ids[j] = tid
        return ids[enc.indices.to_numpy(zero_copy_only=False)]

    def next_trip_ids(self, n: int) -> npt.NDArray[np.int64]:
        """Ids for ``n`` new trips without keys (one per Porto row / DeepTTE line)."""
        start = self.n_trips
        self.n_trips += n
        return np.arange(start, start + n, dtype=np.int64)

    def table(
        self,
        trip: npt.NDArray[np.int64],
        vehicle: pa.Array,
        t_ms: npt.NDArray[np.int64],
        lon: npt.NDArray[np.float64],
        lat: npt.NDArray[np.float64],
        occupied: npt.NDArray[np.int8] | None,
        source_trip: pa.Array | None = None,
    ) -> pa.Table:
        if self.cfg.gcj02 and len(lon):
            lon, lat = gcj02_to_wgs84(lon, lat)
        self.vehicles.update(pc.unique(vehicle).to_pylist())  # few per chunk
        cols: list[pa.Array] = [
            pa.array(trip, pa.int64()),
            vehicle,
            pa.array(t_ms, pa.int64()).cast(pa.timestamp("ms", tz="UTC")),
            pa.array(lon, pa.float64()),
            pa.array(lat, pa.float64()),
        ]
        if self.occupied:
            occ = occupied if occupied is not None else np.zeros(len(lon), np.int8)
            cols.append(pa.array(occ, pa.int8()))
        if source_trip is not None:
            cols.append(source_trip)
        return pa.Table.from_arrays(cols, schema=self.schema)

    def convert(
        self, cols: dict[str, pa.Array], layout: _Layout, where: Callable[[int], str] | None
    ) -> pa.Table | None:
        """Convert string columns. ``where(i)`` names row i for error messages; when ``where``
        is None (fast path) any bad row makes this return None so the block is redone exactly."""
        n = len(next(iter(cols.values())))
        bad = np.zeros(n, dtype=bool)
        reasons: list[tuple[npt.NDArray[np.bool_], str]] = []

        def flag(mask: npt.NDArray[np.bool_], reason: str) -> bool:
            if mask.any():
                if where is None:
                    return False
                reasons.append((mask & ~bad, reason))
                bad[mask] = True
            return True

        vid = _strings(cols["id"])
        empty_id = pc.fill_null(pc.equal(vid, ""), True).to_numpy(zero_copy_only=False)
        if not flag(empty_id, "empty vehicle id"):
            return None
        t_ms, bad_t = _parse_times(cols["time"], tz=self.tz, unit=self.cfg.time_unit)
        if not flag(bad_t, "time is not a date/time or epoch number"):
            return None
        if "polyline" in cols:
            return self._porto(cols, vid, t_ms, bad, reasons, where)
        lon, bad_lon = _parse_numbers(cols["lon"])
        if not flag(bad_lon, "longitude is not a number"):
            return None
        lat, bad_lat = _parse_numbers(cols["lat"])
        if not flag(bad_lat, "latitude is not a number"):
            return None
        what = "lon/lat"
        if self.to_lonlat is not None:
            lon, lat = (np.asarray(v, dtype=np.float64) for v in self.to_lonlat(lon, lat))
            what = f"x/y in {self.cfg.crs}"
        if not flag(_bad_lonlat(lon, lat), f"{what} is empty, not finite or out of range"):
            return None
        occ: npt.NDArray[np.int8] | None = None
        if "occupied" in cols:
            o, bad_o = _parse_numbers(cols["occupied"])
            with np.errstate(invalid="ignore"):
                bad_o |= ~np.isfinite(o) | (o != np.round(o)) | (np.abs(o) > 127)
            if not flag(bad_o, "occupied flag is not an integer"):
                return None
            occ = np.where(np.isfinite(o), o, 0).astype(np.int8)
        self._report(reasons, where)
        keep = ~bad
        vid_k = vid.filter(pa.array(keep)) if bad.any() else vid
        if "trip" in cols:
            keys = pc.binary_join_element_wise(vid, _strings(cols["trip"]), "\x1f")
        else:
            keys = vid
        if bad.any():
            keys = keys.filter(pa.array(keep))
        trip = self.dense_trips(keys)
        return self.table(
            trip,
            vid_k,
            t_ms[keep],
            lon[keep],
            lat[keep],
            None if occ is None else occ[keep],
        )

    def _report(
        self, reasons: list[tuple[npt.NDArray[np.bool_], str]], where: Callable[[int], str] | None
    ) -> None:
        if where is None or not reasons:
            return
        first: list[tuple[int, str]] = []
        for mask, reason in reasons:
            first.extend((int(i), reason) for i in np.flatnonzero(mask))
        for i, reason in sorted(first):
            src, _, line = where(i).rpartition(":")
            self.problems.add(src, line, reason)

    def _porto(
        self,
        cols: dict[str, pa.Array],
        vid: pa.Array,
        t0_ms: npt.NDArray[np.int64],
        bad: npt.NDArray[np.bool_],
        reasons: list[tuple[npt.NDArray[np.bool_], str]],
        where: Callable[[int], str] | None,
    ) -> pa.Table | None:
        poly = _strings(cols["polyline"])
        n = len(poly)
        text = poly.to_numpy(zero_copy_only=False)
        shaped = np.array([p.startswith("[") and p.endswith("]") for p in text], dtype=bool)
        flat = pc.replace_substring_regex(poly, r"[\[\]\s]", "")
        empty = pc.equal(flat, "").to_numpy(zero_copy_only=False)
        # "[]" (a trip without fixes) -> null -> no values
        flat = pc.if_else(pa.array(empty), pa.scalar(None, pa.string()), flat)
        parts = pc.split_pattern(flat, ",")
        lengths = pc.fill_null(pc.list_value_length(parts), 0).to_numpy(zero_copy_only=False)
        lengths = lengths.astype(np.int64)
        odd = (lengths % 2 == 1) | ~shaped
        if odd.any():
            if where is None:
                return None
            reasons.append((odd & ~bad, "POLYLINE is not a list of [lon, lat] pairs"))
            bad |= odd
        nums, bad_num = _parse_numbers(pc.list_flatten(parts))
        bad_num |= ~np.isfinite(nums)
        pairs = len(nums) // 2 * 2
        with np.errstate(invalid="ignore"):
            out = np.zeros(len(nums), dtype=bool)
            out[0:pairs:2] = np.abs(nums[0:pairs:2]) > 180
            out[1:pairs:2] = np.abs(nums[1:pairs:2]) > 90
        bad_num |= out
        value_row = np.repeat(np.arange(n), lengths)
        if bad_num.any():
            if where is None:
                return None
            row_bad = np.zeros(n, dtype=bool)
            row_bad[value_row[bad_num]] = True
            reasons.append(
                (row_bad & ~bad, "POLYLINE has a value that is not a number or out of range")
            )
            bad |= row_bad
        self._report(reasons, where)
        pts = nums[~bad[value_row]].reshape(-1, 2)
        npts = np.where(bad, 0, lengths // 2)
        trip_of_row = np.zeros(n, dtype=np.int64)
        trip_of_row[~bad] = self.next_trip_ids(int((~bad).sum()))
        point_row = np.repeat(np.arange(n), npts)
        # fix k of a trip is 15 s after fix k-1 (the Porto data's sampling)
        k = np.arange(len(point_row)) - np.repeat(np.cumsum(npts) - npts, npts)
        t_ms = t0_ms[point_row] + k * 15_000
        take = pa.array(point_row, pa.int64())
        return self.table(
            trip_of_row[point_row],
            vid.take(take),
            t_ms,
            pts[:, 0],
            pts[:, 1],
            None,
            source_trip=_strings(cols["trip"]).take(take) if "trip" in cols else None,
        )


class _DelimitedReader:
    """Reads T-Drive / Chengdu / Porto / generic CSV members as blocks, fast path first."""

    def __init__(self, cfg: ImportConfig, conv: _Converter, problems: _Problems) -> None:
        self.cfg = cfg
        self.conv = conv
        self.problems = problems
        self.delim = "\t" if cfg.format == "csv" and cfg.delimiter == "\\t" else cfg.delimiter
        # Times are first handed to Arrow's ISO 8601 parser (validating, in C); once an input's
        # times turn out to be other text (slashes, epoch numbers, offsets), they are read as
        # text and parsed by _parse_times for the rest of the import.
        self.typed_time = cfg.format in ("tdrive", "chengdu", "csv")

    def member_blocks(self, source: str, stream: IO[bytes]) -> Iterator[_Block]:
        layout: _Layout | None = None
        for first_line, data in _blocks(stream, _BLOCK_BYTES):
            if layout is None:
                data = data.removeprefix(b"\xef\xbb\xbf")  # a UTF-8 byte-order mark
                if not data.strip():  # blank lines (or a mark alone) before the header
                    continue
                # header: the first non-empty line (skipped for T-Drive / Chengdu if it is one)
                text_start = data[:4096].decode("utf-8", errors="replace")
                lines = text_start.split("\n")
                skip = 0
                while skip < len(lines) - 1 and not lines[skip].strip():
                    skip += 1
                head = lines[skip].rstrip("\r") if lines else ""
                fields = _split_header(head, self.delim)
                default = _default_layout(self.cfg.format)
                # a first line that is not data is a header when it has the fields of one
                # (T-Drive: 4; Chengdu, mapped by names: 4 or more), else a malformed line
                need = 4 if self.cfg.format in ("tdrive", "chengdu") else 0
                wide = len(fields) == 4 if self.cfg.format == "tdrive" else len(fields) >= need
                if default is not None and not (_looks_like_header(fields) and wide):
                    layout = default  # no header: the format's column order
                else:
                    layout = _layout_from_header(self.cfg.format, fields, self.cfg, source)
                    cut = 0
                    for _ in range(skip + 1):
                        cut = data.index(b"\n", cut) + 1
                    first_line += skip + 1
                    data = data[cut:]
                if not data:
                    continue
            yield _Block(source, first_line, data, layout)

    def read_batch(self, blocks: Sequence[_Block]) -> list[pa.Table]:
        """Parse blocks that share one layout: all at once (fast), or one by one exactly."""
        if not blocks:
            return []
        layout = blocks[0].layout
        data = b"".join(b.data for b in blocks)
        table = self._fast_any(data, layout)
        if table is not None:
            return [table]
        out = []
        for b in blocks:
            # one bad line sends only its own block (file) down the line-by-line path
            t = self._fast_any(b.data, layout) if len(blocks) > 1 else None
            if t is None:
                t = self._exact(b)
            if t is not None and t.num_rows:
                out.append(t)
        return out

    def _fast_any(self, data: bytes, layout: _Layout) -> pa.Table | None:
        if b"\r" in data and b"\r" in data.replace(b"\r\n", b""):
            return None  # a lone CR: Arrow would see a line break the exact path does not
        if self.typed_time:
            tab = self._fast(data, layout, typed_time=True)
            if tab is not None:
                return tab
        tab = self._fast(data, layout, typed_time=False)
        if tab is not None:
            self.typed_time = False
        return tab

    def _fast(self, data: bytes, layout: _Layout, *, typed_time: bool = False) -> pa.Table | None:
        names = [f"c{i}" for i in range(layout.ncols)]
        roles = layout.roles
        types = {
            **{n: pa.string() for n in names},
            **{names[roles[r]]: pa.float64() for r in ("lon", "lat", "occupied") if r in roles},
        }
        if typed_time:
            types[names[roles["time"]]] = pa.timestamp("ms")
        try:
            tab = pacsv.read_csv(
                io.BytesIO(data),
                read_options=pacsv.ReadOptions(column_names=names, block_size=1 << 24),
                parse_options=pacsv.ParseOptions(delimiter=self.delim),
                convert_options=pacsv.ConvertOptions(
                    # numbers parsed by Arrow directly (a bad one fails the whole call, and the
                    # block is redone line by line); ids and times as text
                    column_types=types,
                    include_columns=[f"c{i}" for i in layout.roles.values()],
                    null_values=_NULLS,
                    strings_can_be_null=False,
                    quoted_strings_can_be_null=False,
                ),
            )
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError, UnicodeDecodeError):
            return None
        cols = {r: tab.column(f"c{i}").combine_chunks() for r, i in layout.roles.items()}
        if tab.num_rows == 0:
            return None
        return self.conv.convert(cols, layout, None)

    def _exact(self, block: _Block) -> pa.Table | None:
        layout = block.layout
        text = block.data.decode("utf-8", errors="replace")
        lines = text.split("\n")
        if lines and lines[-1] == "":
            lines.pop()
        rows: list[list[str]] = []
        line_nos: list[int] = []
        for k, line in enumerate(lines):
            line = line.removesuffix("\r")
            if not line.strip():
                continue
            ln = block.first_line + k
            try:
                fields = next(csv.reader([line], delimiter=self.delim, strict=False))
            except (csv.Error, StopIteration) as e:
                self.problems.add(block.source, ln, f"unreadable line ({e})")
                continue
            if len(fields) != layout.ncols:
                self.problems.add(
                    block.source, ln, f"expected {layout.ncols} fields, got {len(fields)}"
                )
                continue
            rows.append(fields)
            line_nos.append(ln)
        if not rows:
            return None
        cols = {r: pa.array([row[i] for row in rows], pa.string()) for r, i in layout.roles.items()}
        src = block.source
        return self.conv.convert(cols, layout, lambda i: f"{src}:{line_nos[i]}")


# --------------------------------------------------------------------------- DeepTTE, Parquet


def _deeptte_tables(
    source: str,
    stream: IO[bytes],
    cfg: ImportConfig,
    conv: _Converter,
    problems: _Problems,
) -> Iterator[pa.Table]:
    """DeepTTE JSON lines: one trip per line with ``driverID, dateID, timeID, time_gap, lngs, lats,
    states``; the fix time is ``deeptte_month``-``dateID`` 00:00 local + timeID min + time_gap s."""
    y, m = (int(x) for x in cfg.deeptte_month.split("-"))
    month0 = np.datetime64(f"{y:04d}-{m:02d}-01", "D")
    buf: dict[str, list[Any]] = {k: [] for k in ("trip", "vid", "t", "lon", "lat", "occ")}

    def flush() -> pa.Table:
        n = len(buf["lon"])
        t_local = np.asarray(buf["t"], dtype=np.int64)
        t_ms = _localize(pd.Series(t_local.astype("datetime64[ms]")), conv.tz)
        tab = conv.table(
            np.asarray(buf["trip"], dtype=np.int64),
            pa.array(buf["vid"], pa.string()),
            t_ms,
            np.asarray(buf["lon"], dtype=np.float64),
            np.asarray(buf["lat"], dtype=np.float64),
            np.asarray(buf["occ"], dtype=np.int8),
        )
        for v in buf.values():
            v.clear()
        del n
        return tab

    for ln, raw_line in enumerate(stream, start=1):
        line = raw_line.decode("utf-8", errors="replace")
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
            if not isinstance(rec, dict):
                raise ValueError("not a JSON object")
            lngs, lats = rec["lngs"], rec["lats"]
            gaps = rec["time_gap"]
            states = rec.get("states") or [0] * len(lngs)
            if not (len(lngs) == len(lats) == len(gaps) == len(states)):
                raise ValueError(
                    f"lngs/lats/time_gap/states lengths differ ({len(lngs)}, {len(lats)}, "
                    f"{len(gaps)}, {len(states)})"
                )
            day = int(rec["dateID"])
            minute = float(rec["timeID"])
            t0 = (month0 + np.timedelta64(day - 1, "D")).astype("datetime64[ms]").astype(np.int64)
            lon = np.asarray(lngs, dtype=np.float64)
            lat = np.asarray(lats, dtype=np.float64)
            if _bad_lonlat(lon, lat).any():
                raise ValueError("lngs/lats hold values that are not finite or out of range")
            gap = np.asarray(gaps, dtype=np.float64)
            occ = np.asarray(states, dtype=np.float64)
            if not (np.isfinite(gap).all() and np.isfinite(occ).all() and math.isfinite(minute)):
                raise ValueError("time_gap/states/timeID must be finite numbers")
            t = t0 + np.round((minute * 60.0 + gap) * 1000.0).astype(np.int64)
            vid = str(rec["driverID"])
        except (ValueError, TypeError, KeyError, OverflowError) as e:
            reason = f"missing key {e}" if isinstance(e, KeyError) else str(e)
            problems.add(source, ln, f"bad DeepTTE record: {reason}"[:200])
            continue
        (tid,) = conv.next_trip_ids(1)
        buf["trip"].extend([tid] * len(lon))
        buf["vid"].extend([vid] * len(lon))
        buf["t"].extend(t.tolist())
        buf["lon"].extend(lon.tolist())
        buf["lat"].extend(lat.tolist())
        buf["occ"].extend(occ.astype(np.int8).tolist())
        if len(buf["lon"]) >= cfg.chunk_rows:
            yield flush()
    if buf["lon"]:
        yield flush()


def _gpx_tables(source: str, stream: IO[bytes], conv: _Converter) -> Iterator[pa.Table]:
    """The track points of one GPX file: the vehicle is the file's name, a trip each track
    segment; times with their offset (GPX's are UTC; a time without one is local to --tz), a
    point without a time is a malformed point."""
    import pyogrio
    import shapely

    try:
        _, tab = pyogrio.read_arrow(  # times as text: GDAL's timestamps drop the offset
            stream.read(),
            layer="track_points",
            columns=["track_fid", "track_seg_id", "time"],
            datetime_as_string=True,
        )
    except Exception as e:  # pyogrio's DataSourceError family: not GPX, or truncated
        raise GPSError(
            f"{source}: not a readable GPX file ({' '.join(str(e).split())}); check --format"
        ) from None
    if tab.num_rows == 0:
        return
    xy = shapely.get_coordinates(shapely.from_wkb(tab.column(tab.num_columns - 1).to_numpy(False)))
    n = tab.num_rows
    name = Path(source.rpartition("!")[2]).name
    vehicle = name[: -len(".gpx")] if name.lower().endswith(".gpx") else name
    trip = pc.binary_join_element_wise(
        pc.cast(tab.column("track_fid"), pa.string()),
        pc.cast(tab.column("track_seg_id"), pa.string()),
        "/",
    )
    cols = {
        "id": pa.array([vehicle] * n, pa.string()),
        "lon": pa.array(xy[:, 0]),
        "lat": pa.array(xy[:, 1]),
        "time": tab.column("time").combine_chunks(),
        "trip": trip.combine_chunks() if isinstance(trip, pa.ChunkedArray) else trip,
    }
    layout = _Layout(len(cols), {r: i for i, r in enumerate(cols)}, list(cols))
    out = conv.convert(cols, layout, lambda i: f"{source}:point {i + 1}")
    if out is not None and out.num_rows:
        yield out


def _parquet_tables(
    path: Path, cfg: ImportConfig, conv: _Converter, problems: _Problems
) -> Iterator[pa.Table]:
    try:
        pf = pq.ParquetFile(path)
    except (OSError, pa.ArrowException) as e:
        raise GPSError(f"{path}: not a readable Parquet file ({e}); check --format") from None
    names = pf.schema_arrow.names
    want = cfg.column_roles()
    for role, name in want.items():
        if name not in names:
            raise GPSError(
                f"{path}: no column {name!r} (for {role}); columns are {names}; map them with "
                "--id-col / --lon-col / --lat-col / --time-col"
            )
    layout = _Layout(len(names), {r: names.index(c) for r, c in want.items()}, names)
    row0 = 0
    for batch in pf.iter_batches(
        batch_size=cfg.chunk_rows, columns=list(dict.fromkeys(want.values()))
    ):
        cols: dict[str, pa.Array] = {}
        for role, name in want.items():
            cols[role] = batch.column(name)
        start = row0
        tab = conv.convert(cols, layout, lambda i, s=start: f"{path}:row {s + i + 1}")  # type: ignore[misc]
        row0 += batch.num_rows
        if tab is not None and tab.num_rows:
            yield tab


# --------------------------------------------------------------------------- import


def _iter_tables(
    path: Path, cfg: ImportConfig, conv: _Converter, problems: _Problems, report: ImportReport
) -> Iterator[pa.Table]:
    from tqdm import tqdm

    if cfg.format == "parquet":
        report.files = 1
        yield from _parquet_tables(path, cfg, conv, problems)
        return
    total, members = _members(path, cfg.format)
    bar = tqdm(total=total, unit="file", desc=f"import {cfg.format}", disable=None, leave=False)
    try:
        if cfg.format == "deeptte":
            for source, stream in members:
                report.files += 1
                bar.update(1)
                yield from _deeptte_tables(source, stream, cfg, conv, problems)
            return
        if cfg.format == "gpx":
            for source, stream in members:
                report.files += 1
                bar.update(1)
                yield from _gpx_tables(source, stream, conv)
            return
        reader = _DelimitedReader(cfg, conv, problems)
        # ~40 bytes per text line: gather about chunk_rows lines before parsing
        budget = cfg.chunk_rows * 40
        pending: list[_Block] = []
        size = 0
        for source, stream in members:
            report.files += 1
            for block in reader.member_blocks(source, stream):
                if pending and (
                    size + len(block.data) > budget or block.layout.key() != pending[0].layout.key()
                ):
                    yield from reader.read_batch(pending)
                    pending, size = [], 0
                pending.append(block)
                size += len(block.data)
            bar.update(1)
            bar.set_postfix(points=report.points, refresh=False)
        yield from reader.read_batch(pending)
    finally:
        bar.close()


def gps_import(
    input: str | Path, output: str | Path, *, config: ImportConfig | None = None
) -> ImportReport:
    """Read a GPS dataset and write it as a trips table (Parquet), chunk by chunk.

    Parameters
    ----------
    input
        A file, a folder of files, or a ``.tar.gz`` / ``.zip`` of them (T-Drive, Chengdu, Porto,
        DeepTTE, generic CSV; ``.gz`` members are decompressed), or one Parquet file.
    output
        The trips Parquet to write (atomically); a report ``<output>.report.json`` is written
        beside it.
    config
        Reader options (format, column mapping, time zone, ``gcj02``, ``strict``).

    Returns
    -------
    ImportReport
        Counts of files, points, vehicles, trips and malformed lines (first few listed).
    """
    cfg = config or ImportConfig()
    cfg.validate()
    path = Path(input)
    out = Path(output)
    problems = _Problems(strict=cfg.strict, keep=cfg.max_listed_errors)
    conv = _Converter(cfg, problems)
    report = ImportReport(format=cfg.format, input=str(path), output=str(out))
    t0 = time.perf_counter()
    with atomic_path(out) as tmp:
        writer = pq.ParquetWriter(tmp, conv.schema, compression="zstd", compression_level=1)
        try:
            for tab in _iter_tables(path, cfg, conv, problems, report):
                writer.write_table(tab)
                report.points += tab.num_rows
        except (EOFError, tarfile.TarError, zipfile.BadZipFile, zlib.error, gzip.BadGzipFile) as e:
            raise GPSError(
                f"{path}: truncated or corrupt compressed input "
                f"({' '.join(str(e).split()) or type(e).__name__}) after {report.points:,} "
                "points; check the download (gzip -t / tar -tzf) and import it again"
            ) from None
        finally:
            writer.close()
        if report.points == 0:
            first = f"; first: {problems.examples[0]}" if problems.examples else ""
            projected = (
                cfg.crs is None
                and cfg.format in ("csv", "parquet")
                and bool(problems.examples)
                and problems.examples[0].endswith("out of range")
            )
            raise GPSError(
                f"no GPS points could be read from {path} as {cfg.format} "
                f"({report.files} file(s), {problems.count} malformed line(s){first}); "
                "check --format and the column mapping"
                + ("; projected x/y (metres) need --crs EPSG:XXXX" if projected else "")
            )
    report.vehicles = len(conv.vehicles)
    report.trips = conv.n_trips
    report.malformed = problems.count
    report.malformed_examples = problems.examples
    report.seconds = round(time.perf_counter() - t0, 3)
    write_json(report_path(out), report.to_dict())
    return report


def read_gps(
    input: str | Path, *, config: ImportConfig | None = None
) -> tuple[pd.DataFrame, ImportReport]:
    """Read a GPS dataset into memory (small inputs; see :func:`gps_import` for large ones)."""
    cfg = config or ImportConfig()
    cfg.validate()
    path = Path(input)
    problems = _Problems(strict=cfg.strict, keep=cfg.max_listed_errors)
    conv = _Converter(cfg, problems)
    report = ImportReport(format=cfg.format, input=str(path), output="")
    tables = list(_iter_tables(path, cfg, conv, problems, report))
    tab = pa.concat_tables(tables) if tables else conv.schema.empty_table()
    report.points = tab.num_rows
    report.vehicles = len(conv.vehicles)
    report.trips = conv.n_trips
    report.malformed = problems.count
    report.malformed_examples = problems.examples
    return tab.to_pandas(), report
