"""The one trips reader: Parquet and sniffed CSV, FMM's WKT trips, and required columns."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from roadpred._errors import GPSError
from roadpred.trips import TRIPS_COLUMNS, read_trips, report_path


@pytest.mark.parametrize("sep", [",", ";", "\t", "|"])
def test_csv_separator_is_sniffed(tmp_path: Path, sep: str) -> None:
    p = tmp_path / "fixes.csv"
    p.write_text(sep.join(["id", "x", "y"]) + "\n" + sep.join(["7", "1.5", "2.5"]) + "\n")
    df = read_trips(p)
    assert list(df.columns) == ["id", "x", "y"] and df.x.iloc[0] == 1.5


def test_fmm_wkt_trips_become_one_row_per_vertex(tmp_path: Path) -> None:
    p = tmp_path / "trips.csv"
    p.write_text('id;geom\n1;"LINESTRING(0 0,1 0,2 1)"\n2;"LINESTRING(5 5,6 6)"\n')
    df = read_trips(p)
    assert df.trip_id.tolist() == [1, 1, 1, 2, 2] and df.x.tolist() == [0, 1, 2, 5, 6]
    p.write_text('id;geom\n1;"LINESTRING(0 0,"\n')
    with pytest.raises(GPSError, match="invalid WKT"):
        read_trips(p)


def test_required_columns_and_missing_file(tmp_path: Path) -> None:
    p = tmp_path / "t.parquet"
    pd.DataFrame({"trip_id": [0], "lon": [1.0], "lat": [2.0]}).to_parquet(p)
    assert len(read_trips(p)) == 1
    with pytest.raises(GPSError, match=r"not a trips table: columns \['vehicle_id', 't'\]"):
        read_trips(p, require=TRIPS_COLUMNS)
    with pytest.raises(FileNotFoundError):
        read_trips(tmp_path / "none.parquet")


def test_report_path_beside_the_table() -> None:
    assert report_path("out/trips.parquet") == Path("out/trips.report.json")
