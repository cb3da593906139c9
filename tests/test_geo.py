"""Coordinate helpers: GCJ-02 conversion and distances."""

from __future__ import annotations

import numpy as np
import pytest

from roadpred._geo import gcj02_to_wgs84, haversine_m, wgs84_to_gcj02


def test_gcj02_conversion() -> None:
    # reference value of the published formula (as in the coordtransform implementations)
    lon, lat = wgs84_to_gcj02(116.404, 39.915)
    assert lon == pytest.approx(116.41024449916938, abs=1e-9)
    assert lat == pytest.approx(39.91640428150164, abs=1e-9)
    wlon, wlat = gcj02_to_wgs84(np.array([lon, 104.06]), np.array([lat, 30.67]))
    back_lon, back_lat = wgs84_to_gcj02(wlon, wlat)
    assert wlon[0] == pytest.approx(116.404, abs=1e-8) and wlat[0] == pytest.approx(
        39.915, abs=1e-8
    )
    assert (
        haversine_m(back_lon, back_lat, np.array([lon, 104.06]), np.array([lat, 30.67])).max()
        < 0.01
    )
    # outside China: unchanged
    assert gcj02_to_wgs84(np.array([-8.6]), np.array([41.1]))[0][0] == -8.6
