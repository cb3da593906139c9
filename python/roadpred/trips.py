"""The trips table: its schema, and the one reader of trips files that matching and cleaning use.

A trips table holds GPS fixes, one row per fix, written by ``roadpred gps import`` (readers),
``roadpred gps clean`` (cleaning) and ``roadpred simulate``:

==========  ============================  ==================================================
column      type                          meaning
==========  ============================  ==================================================
trip_id     int64                         trip (after import: one per vehicle, or per source
                                          trip where the format has trips; after cleaning:
                                          one per cleaned trip, dense 0..n-1)
vehicle_id  string                        vehicle / taxi / driver id as in the source
t           timestamp[ms, tz=UTC]         fix time in UTC (naive source times are local to
                                          ``ImportConfig.tz`` and converted)
lon, lat    float64                       WGS-84 degrees (GCJ-02 converted with ``gcj02``)
occupied    int8 (only where the source   taxi occupied flag (Chengdu, DeepTTE, or a mapped
            has it)                       CSV column)
==========  ============================  ==================================================
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from roadpred._errors import ConfigError, GPSError
from roadpred._tables import find_column, sniff_separator
from roadpred.config import option

if TYPE_CHECKING:
    import pandas as pd
    import pyproj

__all__ = [
    "EPOCH_MS_ABOVE",
    "TRIPS_COLUMNS",
    "TRIP_ID_NAMES",
    "crs_option",
    "epoch_ms",
    "epoch_seconds",
    "read_trips",
    "report_path",
    "trips_schema",
    "user_crs",
]

#: The columns every trips table has (``occupied`` is optional).
TRIPS_COLUMNS = ("trip_id", "vehicle_id", "t", "lon", "lat")

#: Names a trip id column goes by in other tools' files, in order of preference.
TRIP_ID_NAMES = ("trip_id", "id", "traj_id", "tid", "trajectory_id")

# ``t`` as int64 milliseconds: the value of a missing time.
NAT_MS = np.iinfo(np.int64).min


#: Epoch numbers above this are milliseconds (after 1973 in ms; after 5138 in seconds).
EPOCH_MS_ABOVE = 1e11


def epoch_ms(values: npt.ArrayLike, unit: str = "auto") -> npt.NDArray[np.int64]:
    """Epoch numbers (``unit`` ``s``, ``ms``, or ``auto``: ms above :data:`EPOCH_MS_ABOVE`) as
    int64 ms; NaN, infinite or beyond about +-125,000 years of 1970 give :data:`NAT_MS`."""
    v = np.asarray(values, dtype=np.float64)
    if unit == "auto":
        scale = np.where(np.abs(v) > EPOCH_MS_ABOVE, 1.0, 1000.0)
    else:
        scale = np.full(v.shape, 1000.0 if unit == "s" else 1.0)
    ms = v * scale
    good = np.isfinite(ms) & (np.abs(ms) < 4e15)
    return np.where(good, np.round(np.where(good, ms, 0.0)), NAT_MS).astype(np.int64)


def trips_schema(*, occupied: bool = False) -> pa.Schema:
    """The Arrow schema of a trips table (see the module docstring)."""
    fields = [
        pa.field("trip_id", pa.int64(), nullable=False),
        pa.field("vehicle_id", pa.string(), nullable=False),
        pa.field("t", pa.timestamp("ms", tz="UTC"), nullable=False),
        pa.field("lon", pa.float64()),
        pa.field("lat", pa.float64()),
    ]
    if occupied:
        fields.append(pa.field("occupied", pa.int8()))
    return pa.schema(fields)


def read_trips(path: str | Path, *, require: Sequence[str] = ()) -> pd.DataFrame:
    """Read a file of GPS fixes into a DataFrame, with its columns as stored.

    Parameters
    ----------
    path
        Parquet (``.parquet``/``.pq``), or delimited text with the separator sniffed from the
        header line (``,``, ``;``, tab or ``|``). FMM's trajectory CSV, one row per trip with a
        WKT ``geom`` column of LineStrings and no coordinate columns, comes back as one row per
        vertex with columns ``trip_id, x, y``.
    require
        Columns that must be present, e.g. :data:`TRIPS_COLUMNS` for a table written by
        ``roadpred gps import``. Without it the caller finds its columns by name, as
        :func:`roadpred.matching.match_trips` does.

    Raises
    ------
    FileNotFoundError
        ``path`` does not exist.
    GPSError
        The file cannot be read, holds invalid WKT, or lacks a ``require``d column.
    """
    import pandas as pd
    import pyarrow.parquet as pq

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"trips file {path} does not exist")
    try:
        if path.suffix.lower() in (".parquet", ".pq"):
            df = pq.read_table(path).to_pandas()
        else:
            df = pd.read_csv(path, sep=sniff_separator(path))
    except (OSError, ValueError, pa.ArrowException) as e:
        raise GPSError(f"{path}: cannot read the trips table ({e})") from e
    geom = find_column(df.columns, ("geom", "geometry", "wkt"))
    if geom is not None and find_column(df.columns, ("x", "lon", "longitude")) is None:
        import shapely

        idc = find_column(df.columns, TRIP_ID_NAMES)
        try:
            lines = shapely.from_wkt(df[geom].to_numpy(dtype=object))
        except shapely.errors.ShapelyError as e:
            raise GPSError(f"{path}: column {geom!r} holds invalid WKT ({e})") from e
        xy, owner = shapely.get_coordinates(lines, return_index=True)
        ids = df[idc].to_numpy()[owner] if idc else owner
        df = pd.DataFrame({"trip_id": ids, "x": xy[:, 0], "y": xy[:, 1]})
    missing = [c for c in require if c not in df.columns]
    if missing:
        raise GPSError(
            f"{path} is not a trips table: columns {missing} are missing "
            f"(have {list(df.columns)}); make one with `roadpred gps import`"
        )
    return df


def report_path(out: str | Path) -> Path:
    """Where the JSON report of a stage that wrote the trips table ``out`` goes:
    ``trips.parquet`` -> ``trips.report.json``."""
    out = Path(out)
    return out.with_name(out.name.removesuffix(".parquet") + ".report.json")


def crs_option(default: str) -> Any:
    """The ``crs`` field (``--crs``) of the configs that read projected x/y fixes
    (``MatchConfig``, ``ImportConfig``): one definition; ``default`` says what no CRS means."""
    return option(
        None, f"CRS of x/y trip columns (e.g. EPSG:3006 or EPSG:3857); default: {default}."
    )


def user_crs(crs: str) -> pyproj.CRS:
    """The CRS ``--crs`` names, or a one-line error naming it."""
    import pyproj

    try:
        return pyproj.CRS.from_user_input(crs)
    except pyproj.exceptions.CRSError:
        raise ConfigError(
            f"unknown CRS {crs!r} (--crs); give an EPSG code such as EPSG:3006 or EPSG:4326"
        ) from None


def epoch_seconds(values: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Numeric times as float seconds: as they are, but epoch milliseconds (above
    :data:`EPOCH_MS_ABOVE`, as :func:`epoch_ms` reads them) divided by 1000."""
    v = np.asarray(values, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return np.where(np.abs(v) > EPOCH_MS_ABOVE, v / 1000.0, v)
