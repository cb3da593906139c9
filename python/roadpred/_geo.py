"""Coordinate helpers: great-circle and short-range distances on WGS-84 lon/lat, and the
GCJ-02 ("Mars coordinates") conversion used by Chinese taxi datasets."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

__all__ = ["EARTH_RADIUS_M", "gcj02_to_wgs84", "haversine_m", "near_m", "wgs84_to_gcj02"]

Degrees = npt.NDArray[np.float64]
Metres = npt.NDArray[np.float64]

#: Mean Earth radius (IUGG), metres.
EARTH_RADIUS_M = 6_371_008.8


def haversine_m(lon1: Degrees, lat1: Degrees, lon2: Degrees, lat2: Degrees) -> Metres:
    """Great-circle distance in metres between arrays of lon/lat points (vectorised)."""
    p1, p2 = np.radians(lat1), np.radians(lat2)
    dp = p2 - p1
    dl = np.radians(lon2 - lon1)
    h = np.sin(dp / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(dl / 2) ** 2
    return 2 * EARTH_RADIUS_M * np.arcsin(np.sqrt(np.clip(h, 0.0, 1.0)))


def near_m(lon1: Degrees, lat1: Degrees, lon2: Degrees, lat2: Degrees) -> Metres:
    """Equirectangular distance in metres: within 0.1 % of :func:`haversine_m` below ~100 km
    (consecutive fixes) and about 3x cheaper; cleaning thresholds need no more."""
    k = np.pi / 180.0
    x = (lon2 - lon1) * np.cos((lat1 + lat2) * (k / 2))
    return EARTH_RADIUS_M * k * np.hypot(x, lat2 - lat1)


_GCJ_A = 6378245.0
_GCJ_EE = 0.00669342162296594323


def _gcj_delta(
    lon: npt.NDArray[np.float64], lat: npt.NDArray[np.float64]
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    x, y = lon - 105.0, lat - 35.0
    dlat = (
        -100.0
        + 2.0 * x
        + 3.0 * y
        + 0.2 * y * y
        + 0.1 * x * y
        + 0.2 * np.sqrt(np.abs(x))
        + (20.0 * np.sin(6.0 * x * np.pi) + 20.0 * np.sin(2.0 * x * np.pi)) * 2.0 / 3.0
        + (20.0 * np.sin(y * np.pi) + 40.0 * np.sin(y / 3.0 * np.pi)) * 2.0 / 3.0
        + (160.0 * np.sin(y / 12.0 * np.pi) + 320.0 * np.sin(y * np.pi / 30.0)) * 2.0 / 3.0
    )
    dlon = (
        300.0
        + x
        + 2.0 * y
        + 0.1 * x * x
        + 0.1 * x * y
        + 0.1 * np.sqrt(np.abs(x))
        + (20.0 * np.sin(6.0 * x * np.pi) + 20.0 * np.sin(2.0 * x * np.pi)) * 2.0 / 3.0
        + (20.0 * np.sin(x * np.pi) + 40.0 * np.sin(x / 3.0 * np.pi)) * 2.0 / 3.0
        + (150.0 * np.sin(x / 12.0 * np.pi) + 300.0 * np.sin(x / 30.0 * np.pi)) * 2.0 / 3.0
    )
    rad = lat / 180.0 * np.pi
    magic = 1.0 - _GCJ_EE * np.sin(rad) ** 2
    sq = np.sqrt(magic)
    dlat = (dlat * 180.0) / ((_GCJ_A * (1.0 - _GCJ_EE)) / (magic * sq) * np.pi)
    dlon = (dlon * 180.0) / (_GCJ_A / sq * np.cos(rad) * np.pi)
    inside = (lon > 73.66) & (lon < 135.05) & (lat > 3.86) & (lat < 53.55)
    return np.where(inside, dlon, 0.0), np.where(inside, dlat, 0.0)


def wgs84_to_gcj02(
    lon: npt.ArrayLike, lat: npt.ArrayLike
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """WGS-84 -> GCJ-02 (the published "Mars coordinates" formula; identity outside China).

    Written here, vectorised in numpy, because the PyPI packages for it (``coord-convert``, last
    release 2019; ``eviltransform``, 2018) are unmaintained and convert one point per Python call,
    which is far too slow for millions of fixes; newer ones are not established enough to add a
    dependency for thirty lines of arithmetic.
    """
    lon = np.asarray(lon, dtype=np.float64)
    lat = np.asarray(lat, dtype=np.float64)
    dlon, dlat = _gcj_delta(lon, lat)
    return lon + dlon, lat + dlat


def gcj02_to_wgs84(
    lon: npt.ArrayLike, lat: npt.ArrayLike, *, iterations: int = 3
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """GCJ-02 -> WGS-84 by fixed-point inversion of :func:`wgs84_to_gcj02` (error < 1 mm).

    The one-step inverse usually quoted is off by up to ~2 m; a few iterations remove that.
    """
    glon = np.asarray(lon, dtype=np.float64)
    glat = np.asarray(lat, dtype=np.float64)
    wlon, wlat = glon.copy(), glat.copy()
    for _ in range(iterations + 1):
        flon, flat = wgs84_to_gcj02(wlon, wlat)
        wlon = wlon - (flon - glon)
        wlat = wlat - (flat - glat)
    return wlon, wlat
