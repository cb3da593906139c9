"""GPS readers: hand-written small files for every format, property tests that no input line
crashes a reader, and the real T-Drive subset."""

from __future__ import annotations

import gzip
import io
import json
import tarfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from roadpred._errors import ConfigError, GPSError
from roadpred._geo import wgs84_to_gcj02
from roadpred.cleaning import CleanConfig, clean_trips
from roadpred.readers import (
    ImportConfig,
    _Converter,
    _DelimitedReader,
    _Problems,
    gps_import,
    read_gps,
)
from tests.conftest import shared


def utc(s: str) -> pd.Timestamp:
    return pd.Timestamp(s, tz="UTC")


# --------------------------------------------------------------------------- T-Drive

TDRIVE_1 = """1,2008-02-02 15:36:08,116.51172,39.92123
1,2008-02-02 15:46:08,116.51135,39.93883
1,2008-02-02 15:56:08,116.51627,39.91034
"""
TDRIVE_2 = """id,time,long,lat
2,2008-02-02 13:33:52,116.36422,39.88781
2,2008-02-02 13:37:16,116.37481,39.88782
"""
TDRIVE_BROKEN = """3,2008-02-02 13:39:08,116.35743,39.88957
3,2008-02-02 13:44:08,116.35732
3,2008-02-02 13:49:08,116.3x732,39.89726

3,2008-02-31 13:54:08,116.35732,39.89726
,2008-02-02 13:59:08,116.35732,39.89726
3,2008-02-02 14:04:08,116.35800,39.89800,extra
3,2008-02-02 14:09:08,116.35900,39.89900
"""


def write_tdrive(folder: Path, files: dict[str, str]) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for name, text in files.items():
        (folder / name).write_text(text)
    return folder


def test_tdrive_folder_with_and_without_header(tmp_path: Path) -> None:
    d = write_tdrive(tmp_path / "taxi", {"1.txt": TDRIVE_1, "2.txt": TDRIVE_2})
    df, rep = read_gps(d, config=ImportConfig(format="tdrive"))
    assert rep.files == 2 and rep.points == 5 and rep.vehicles == 2 and rep.malformed == 0
    assert list(df.columns) == ["trip_id", "vehicle_id", "t", "lon", "lat"]
    # Beijing local time -> UTC (UTC+8)
    first = df[df.vehicle_id == "1"].iloc[0]
    assert first.t == utc("2008-02-02 07:36:08")
    assert first.lon == pytest.approx(116.51172) and first.lat == pytest.approx(39.92123)
    assert df[df.vehicle_id == "2"].t.iloc[0] == utc("2008-02-02 05:33:52")
    assert df.groupby("vehicle_id").trip_id.nunique().eq(1).all()


def test_tdrive_broken_lines_counted_with_file_and_line(tmp_path: Path) -> None:
    d = write_tdrive(tmp_path / "taxi", {"1.txt": TDRIVE_1, "3.txt": TDRIVE_BROKEN})
    df, rep = read_gps(d, config=ImportConfig(format="tdrive"))
    assert rep.points == 3 + 2  # lines 1 and 8 of 3.txt are good
    assert rep.malformed == 5
    msgs = "\n".join(rep.malformed_examples)
    assert "3.txt:2: expected 4 fields, got 3" in msgs
    assert "3.txt:3: longitude is not a number" in msgs
    assert "3.txt:5: time" in msgs  # Feb 31
    assert "3.txt:6: empty vehicle id" in msgs
    assert "3.txt:7: expected 4 fields, got 5" in msgs
    assert sorted(df[df.vehicle_id == "3"].lon) == pytest.approx([116.35743, 116.359])


def test_tdrive_crlf_and_byte_order_mark(tmp_path: Path) -> None:
    d = tmp_path / "taxi"
    d.mkdir()
    (d / "1.txt").write_bytes(b"\xef\xbb\xbf" + TDRIVE_1.replace("\n", "\r\n").encode())
    (d / "2.txt").write_bytes(b"\xef\xbb\xbf" + TDRIVE_2.replace("\n", "\r\n").encode())
    df, rep = read_gps(d, config=ImportConfig(format="tdrive"))
    assert rep.points == 5 and rep.malformed == 0
    assert sorted(df.vehicle_id.unique()) == ["1", "2"]


def test_tdrive_strict_stops_at_first_bad_line(tmp_path: Path) -> None:
    d = write_tdrive(tmp_path / "taxi", {"3.txt": TDRIVE_BROKEN})
    with pytest.raises(GPSError, match=r"3\.txt:2: expected 4 fields"):
        read_gps(d, config=ImportConfig(format="tdrive", strict=True))


def test_tdrive_tar_gz_and_zip(tmp_path: Path) -> None:
    files = {"1.txt": TDRIVE_1, "2.txt": TDRIVE_2, "3.txt": TDRIVE_BROKEN}
    tgz = tmp_path / "t.tar.gz"
    with tarfile.open(tgz, "w:gz") as tf:
        for name, text in files.items():
            data = text.encode()
            info = tarfile.TarInfo(f"taxi_log_2008_by_id/{name}")
            info.size = len(data)
            tf.addfile(info, io.BytesIO(data))
    zp = tmp_path / "t.zip"
    with zipfile.ZipFile(zp, "w") as zf:
        for name, text in files.items():
            zf.writestr(f"taxi_log_2008_by_id/{name}", text)
        zf.writestr("taxi_log_2008_by_id/README.md", "not data")
    a, ra = read_gps(tgz, config=ImportConfig(format="tdrive"))
    b, rb = read_gps(zp, config=ImportConfig(format="tdrive"))
    assert ra.points == rb.points == 7 and ra.malformed == rb.malformed == 5
    assert ra.files == rb.files == 3
    assert "t.tar.gz!taxi_log_2008_by_id/3.txt:2" in ra.malformed_examples[0]
    key = ["vehicle_id", "t"]
    pd.testing.assert_frame_equal(
        a.sort_values(key).drop(columns="trip_id").reset_index(drop=True),
        b.sort_values(key).drop(columns="trip_id").reset_index(drop=True),
    )


def test_gps_import_writes_parquet_and_report(tmp_path: Path) -> None:
    d = write_tdrive(tmp_path / "taxi", {"1.txt": TDRIVE_1, "3.txt": TDRIVE_BROKEN})
    out = tmp_path / "out" / "trips.parquet"
    rep = gps_import(d, out, config=ImportConfig(format="tdrive", chunk_rows=1000))
    tab = pq.read_table(out)
    assert tab.num_rows == rep.points == 5
    assert tab.schema.field("t").type == pa.timestamp("ms", tz="UTC")
    saved = json.loads((tmp_path / "out" / "trips.report.json").read_text())
    assert saved["malformed"] == 5 and saved["points"] == 5
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]  # no temp left


def test_import_with_nothing_readable_is_an_error(tmp_path: Path) -> None:
    d = write_tdrive(tmp_path / "taxi", {"1.txt": "garbage\nmore garbage,1\n"})
    with pytest.raises(GPSError, match="no GPS points could be read"):
        gps_import(d, tmp_path / "x.parquet", config=ImportConfig(format="tdrive"))
    assert not (tmp_path / "x.parquet").exists()


def test_missing_input_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        read_gps(tmp_path / "nope", config=ImportConfig(format="tdrive"))


def test_fast_path_equals_exact_path(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    lines = [
        f"{rng.integers(1, 9)},2008-02-0{rng.integers(2, 8)} 1{rng.integers(0, 9)}:"
        f"{rng.integers(10, 59)}:{rng.integers(10, 59)},"
        f"{116 + rng.random():.5f},{39 + rng.random():.5f}"
        for _ in range(300)
    ]
    data = ("\n".join(lines) + "\n").encode()
    cfg = ImportConfig(format="tdrive")
    res = []
    for mode in ("exact", "fast_text", "fast_typed"):
        probs = _Problems(strict=False, keep=5)
        conv = _Converter(cfg, probs)
        reader = _DelimitedReader(cfg, conv, probs)
        (block,) = list(reader.member_blocks("f.txt", io.BytesIO(data)))
        if mode == "exact":
            tab = reader._exact(block)
        else:
            tab = reader._fast(block.data, block.layout, typed_time=mode == "fast_typed")
        assert tab is not None
        res.append(tab.to_pandas())
    pd.testing.assert_frame_equal(res[0], res[1])
    pd.testing.assert_frame_equal(res[0], res[2])


# Hypothesis with pytest's tmp_path_factory: each example makes its own folder.
_FUZZ: dict[str, Any] = {
    "deadline": None,
    "suppress_health_check": [HealthCheck.function_scoped_fixture],
}

_line = st.text(
    alphabet=st.characters(blacklist_categories=["Cs"], blacklist_characters="\n"), max_size=60
)
_fieldy = st.lists(
    st.sampled_from(["1", "", "x", "2008-02-02 16:00:00", "116.4", "39.9", "nan", "-", '"', " "]),
    max_size=6,
).map(",".join)


@settings(max_examples=60, **_FUZZ)
@given(junk=st.lists(st.one_of(_line, _fieldy), max_size=12))
def test_no_line_crashes_the_tdrive_reader(
    tmp_path_factory: pytest.TempPathFactory, junk: list[str]
) -> None:
    d = tmp_path_factory.mktemp("h")
    good = ["7,2008-02-02 16:00:00,116.40000,39.90000", "7,2008-02-02 16:01:00,116.41000,39.91000"]
    text = "\n".join([good[0], *junk, good[1]]) + "\n"
    (d / "7.txt").write_bytes(text.encode("utf-8", errors="surrogatepass"))
    df, rep = read_gps(d, config=ImportConfig(format="tdrive"))
    n_lines = len(text.split("\n"))
    assert rep.points >= 2 and rep.points + rep.malformed <= n_lines
    assert ((df.vehicle_id == "7") & (df.lon == 116.4)).any()


@settings(max_examples=40, **_FUZZ)
@given(junk=st.lists(st.one_of(_line, _fieldy), max_size=8))
def test_no_line_crashes_csv_porto_chengdu_deeptte(
    tmp_path_factory: pytest.TempPathFactory, junk: list[str]
) -> None:
    d = tmp_path_factory.mktemp("h")
    (d / "g.csv").write_text("id,lon,lat,time\n" + "\n".join(["a,1,2,1700000000", *junk]) + "\n")
    _, rep = read_gps(d / "g.csv", config=ImportConfig(format="csv"))
    assert rep.points >= 1
    porto_hdr = PORTO_HEADER
    good = '"1","C","","","20000589","1372636858","A","False","[[-8.61,41.14],[-8.62,41.15]]"'
    (d / "p.csv").write_text("\n".join([porto_hdr, good, *junk]) + "\n")
    _, rep = read_gps(d / "p.csv", config=ImportConfig(format="porto"))
    assert rep.points >= 2
    (d / "c.txt").write_text("\n".join(["1,30.6,104.0,1,2014/8/3 21:18:46", *junk]) + "\n")
    _, rep = read_gps(d / "c.txt", config=ImportConfig(format="chengdu"))
    assert rep.points >= 1
    rec = {
        "driverID": 1,
        "dateID": 24,
        "timeID": 10,
        "time_gap": [0],
        "lngs": [104.0],
        "lats": [30.6],
    }
    (d / "j.jsonl").write_text("\n".join([json.dumps(rec), *junk]) + "\n")
    _, rep = read_gps(d / "j.jsonl", config=ImportConfig(format="deeptte"))
    assert rep.points >= 1


# --------------------------------------------------------------------------- Chengdu


def test_chengdu_without_header_in_competition_order(tmp_path: Path) -> None:
    p = tmp_path / "20140803_train.txt"
    p.write_text(
        "1,30.624806,104.136604,1,2014/8/3 21:18:46\n"
        "1,30.624809,104.136612,1,2014/8/3 21:18:15\n"
        "2,30.602020,104.080100,0,2014-08-03 06:00:00\n"
        "2,30.602020,104.080100,x,2014-08-03 06:00:30\n"
    )
    df, rep = read_gps(p, config=ImportConfig(format="chengdu"))
    assert rep.points == 3 and rep.malformed == 1
    assert "20140803_train.txt:4: occupied flag is not an integer" in rep.malformed_examples[0]
    assert list(df.columns) == ["trip_id", "vehicle_id", "t", "lon", "lat", "occupied"]
    r = df.iloc[0]
    assert (r.lon, r.lat, r.occupied) == (pytest.approx(104.136604), pytest.approx(30.624806), 1)
    assert r.t == utc("2014-08-03 13:18:46")
    assert df.iloc[2].t == utc("2014-08-02 22:00:00")


def test_chengdu_with_header_in_any_order(tmp_path: Path) -> None:
    p = tmp_path / "c.csv"
    p.write_text(
        "ID,Time,Longitude,Latitude,Situation\n1,2014/08/04 15:24:08,104.002727,30.575682,0\n"
    )
    df, _ = read_gps(p, config=ImportConfig(format="chengdu", tz="UTC"))
    r = df.iloc[0]
    assert (r.lon, r.lat, r.occupied, r.t) == (
        pytest.approx(104.002727),
        pytest.approx(30.575682),
        0,
        utc("2014-08-04 15:24:08"),
    )


def test_chengdu_header_without_needed_columns_is_an_error(tmp_path: Path) -> None:
    p = tmp_path / "c.csv"
    p.write_text("car,when,x,y\n1,2014/08/04 15:24:08,104.0,30.5\n")
    with pytest.raises(GPSError, match=r"c\.csv:1: Chengdu header .* no column for"):
        read_gps(p, config=ImportConfig(format="chengdu"))


def test_import_applies_gcj02(tmp_path: Path) -> None:
    p = tmp_path / "c.txt"
    glon, glat = wgs84_to_gcj02(104.05, 30.65)
    p.write_text(f"9,{glat:.9f},{glon:.9f},0,2014-08-03 06:00:00\n")
    df, _ = read_gps(p, config=ImportConfig(format="chengdu", gcj02=True))
    assert df.lon.iloc[0] == pytest.approx(104.05, abs=1e-7)
    assert df.lat.iloc[0] == pytest.approx(30.65, abs=1e-7)


# --------------------------------------------------------------------------- DeepTTE


def test_deeptte_lines(tmp_path: Path) -> None:
    rec = {
        "driverID": 7361,
        "dateID": 24,
        "weekID": 6,
        "timeID": 548,
        "time_gap": [0.0, 20.0, 61.0],
        "lngs": [104.077277, 104.077181, 104.078327],
        "lats": [30.615296, 30.617827, 30.620279],
        "states": [1.0, 1.0, 0.0],
    }
    bad_len = dict(rec, lats=[30.6])
    p = tmp_path / "d.jsonl.gz"
    with gzip.open(p, "wt") as f:
        f.write(
            json.dumps(rec) + "\n{not json\n" + json.dumps(bad_len) + "\n" + json.dumps(rec) + "\n"
        )
    df, rep = read_gps(p, config=ImportConfig(format="deeptte"))
    assert rep.points == 6 and rep.trips == 2 and rep.vehicles == 1 and rep.malformed == 2
    assert rep.malformed_examples[0].startswith(f"{p}:2: bad DeepTTE record")
    assert "lengths differ" in rep.malformed_examples[1]
    # 2014-08-24 09:08 Chengdu time = 01:08 UTC, + 61 s
    assert df.t.iloc[2] == utc("2014-08-24 01:09:01")
    assert list(df.occupied[:3]) == [1, 1, 0]


def test_deeptte_real_sample() -> None:
    p = shared("chengdu_taxi_deeptte_sample", "deeptte_chengdu_test.jsonl.gz")
    df, rep = read_gps(p, config=ImportConfig(format="deeptte"))
    assert (rep.points, rep.trips, rep.vehicles, rep.malformed) == (50_037, 1_400, 396, 0)
    assert df.lon.between(103.808, 104.306).all() and df.lat.between(30.416, 30.950).all()
    # README: days 24-30 of August 2014 (local) -> UTC dates 23..30
    assert df.t.min() >= utc("2014-08-23 16:00") and df.t.max() < utc("2014-08-31")


# --------------------------------------------------------------------------- Porto

PORTO_HEADER = (
    '"TRIP_ID","CALL_TYPE","ORIGIN_CALL","ORIGIN_STAND","TAXI_ID","TIMESTAMP","DAY_TYPE",'
    '"MISSING_DATA","POLYLINE"'
)
PORTO = (
    PORTO_HEADER
    + """
"1372636858620000589","C","","","20000589","1372636858","A","False","[[-8.618643,41.141412],[-8.618499,41.141376],[-8.620326,41.14251]]"
"1372637303620000596","B","","7","20000596","1372637303","A","False","[]"
"1372636951620000320","C","","","20000320","1372636951","A","False","[[-8.612964,41.140359],[-8.613378]]"
"1372636854620000520","C","","","20000520","1372636854","A","False","[[-8.574678,41.151951],[-8.574705,41.151942]]"
"""
)


def test_porto_polyline_15s(tmp_path: Path) -> None:
    p = tmp_path / "train.csv"
    p.write_text(PORTO)
    df, rep = read_gps(p, config=ImportConfig(format="porto"))
    assert rep.points == 5 and rep.malformed == 1 and rep.vehicles == 2
    assert "train.csv:4: POLYLINE is not a list" in rep.malformed_examples[0]
    a = df[df.vehicle_id == "20000589"]
    assert list(a.t) == [
        utc("2013-07-01 00:00:58") + pd.Timedelta(seconds=15 * k) for k in range(3)
    ]
    assert a.lon.iloc[2] == pytest.approx(-8.620326) and a.lat.iloc[2] == pytest.approx(41.14251)
    assert df.trip_id.nunique() == 2


def test_porto_without_header_is_an_error(tmp_path: Path) -> None:
    p = tmp_path / "train.csv"
    p.write_text(PORTO.split("\n", 1)[1])
    with pytest.raises(GPSError, match="Porto header"):
        read_gps(p, config=ImportConfig(format="porto"))


# --------------------------------------------------------------------------- generic CSV / Parquet


def test_generic_csv_mixed_time_formats(tmp_path: Path) -> None:
    p = tmp_path / "g.csv"
    p.write_text(
        "car,x,y,when,trip\n"
        "a,10.0,50.0,1700000000,1\n"  # epoch s
        "a,10.1,50.1,1700000015000,1\n"  # epoch ms
        "a,10.2,50.2,2023-11-14T22:13:50Z,1\n"  # ISO with Z
        "a,10.3,50.3,2023-11-14 23:14:05+01:00,2\n"  # ISO with offset
        "a,10.4,50.4,2023/11/14 22:14:20,2\n"  # slashes, naive = UTC by default
        "a,10.5,50.5,2023-11-14T22:14:35.250,2\n"  # fraction
        "a,10.6,50.6,yesterday,2\n"
    )
    cfg = ImportConfig(
        format="csv", id_col="car", lon_col="x", lat_col="y", time_col="when", trip_col="trip"
    )
    df, rep = read_gps(p, config=cfg)
    assert rep.points == 6 and rep.malformed == 1 and rep.trips == 2
    assert "g.csv:8: time is not a date/time" in rep.malformed_examples[0]
    base = utc("2023-11-14 22:13:20")
    assert list(df.t) == [base + pd.Timedelta(seconds=s) for s in (0, 15, 30, 45, 60, 75.25)]
    assert df.trip_id.tolist() == [0, 0, 0, 1, 1, 1]


def test_generic_csv_time_zone_and_units(tmp_path: Path) -> None:
    p = tmp_path / "g.csv"
    p.write_text("id,lon,lat,time\nv,1,2,2020-06-01 12:00:00\nv,1,2,1590000000\n")
    df, _ = read_gps(p, config=ImportConfig(format="csv", tz="Europe/Helsinki"))
    assert df.t.iloc[0] == utc("2020-06-01 09:00:00")  # EEST = UTC+3
    assert df.t.iloc[1] == utc("2020-05-20 18:40:00")  # epoch is UTC whatever tz says
    df, _ = read_gps(p, config=ImportConfig(format="csv", time_unit="ms"))
    assert df.t.iloc[1] == pd.Timestamp(1590000000, unit="ms", tz="UTC")


def test_generic_csv_missing_header_or_column(tmp_path: Path) -> None:
    p = tmp_path / "g.csv"
    p.write_text("v,1,2,1590000000\n")
    with pytest.raises(GPSError, match=r"g\.csv:1: no column 'id'.*needs a header line"):
        read_gps(p, config=ImportConfig(format="csv"))
    p.write_text("id,lon,lat,stamp\nv,1,2,1590000000\n")
    with pytest.raises(GPSError, match="no column 'time'"):
        read_gps(p, config=ImportConfig(format="csv"))
    df, _ = read_gps(p, config=ImportConfig(format="csv", time_col="stamp"))
    assert len(df) == 1


def test_generic_csv_other_delimiter_blank_lines_and_a_mark_alone(tmp_path: Path) -> None:
    """A ';' or tab file read with the default ',' names the fix; --delimiter '\\t' is a tab;
    a file of blank lines or of a byte-order mark alone is an empty input, not a bad header."""
    p = tmp_path / "g.csv"
    p.write_bytes(b"\xef\xbb\xbfVEHICLE;LON;LAT;TIME\r\n\r\nv;1;2;1590000000000\r\n")
    with pytest.raises(GPSError, match=r"header is one field with ';' in it: pass --delimiter ';'"):
        read_gps(p, config=ImportConfig(format="csv"))
    df, rep = read_gps(p, config=ImportConfig(format="csv", delimiter=";", id_col="vehicle"))
    assert rep.points == 1 and df.t.iloc[0] == utc("2020-05-20 18:40:00")
    p.write_text("id\tlon\tlat\ttime\nv\t1\t2\t1590000000\n")
    with pytest.raises(GPSError, match=r"with '\\t' in it: pass --delimiter '\\t'"):
        read_gps(p, config=ImportConfig(format="csv"))
    df, _ = read_gps(p, config=ImportConfig(format="csv", delimiter="\\t"))
    assert df.lon.tolist() == [1.0] and df.lat.tolist() == [2.0]
    for empty in (b"\xef\xbb\xbf", b"\n  \n\r\n"):
        p.write_bytes(empty)
        with pytest.raises(GPSError, match="no GPS points could be read"):
            gps_import(p, tmp_path / "x.parquet", config=ImportConfig(format="csv"))
    assert not (tmp_path / "x.parquet").exists()


def test_generic_parquet(tmp_path: Path) -> None:
    p = tmp_path / "g.parquet"
    t = pd.to_datetime(["2020-01-01 00:00:00", "2020-01-01 00:00:15", None])
    pq.write_table(
        pa.table({"vid": [5, 5, 5], "lo": [1.0, 1.1, 1.2], "la": [2.0, 2.1, 2.2], "ts": t}), p
    )
    cfg = ImportConfig(format="parquet", id_col="vid", lon_col="lo", lat_col="la", time_col="ts")
    df, rep = read_gps(p, config=cfg)
    assert rep.points == 2 and rep.malformed == 1 and "row 3" in rep.malformed_examples[0]
    assert list(df.t) == [utc("2020-01-01 00:00:00"), utc("2020-01-01 00:00:15")]
    assert df.vehicle_id.tolist() == ["5", "5"]
    pq.write_table(pa.table({"vid": ["a"], "lo": [1.0], "la": [2.0], "ts": [1577836800123]}), p)
    df, _ = read_gps(p, config=cfg)
    assert df.t.iloc[0] == utc("2020-01-01 00:00:00.123")


def test_import_config_validation() -> None:
    with pytest.raises(ConfigError, match="format"):
        ImportConfig(format="kml").validate()
    with pytest.raises(ConfigError, match="tz"):
        ImportConfig(tz="Mars/Olympus").validate()
    with pytest.raises(ConfigError, match="delimiter"):
        ImportConfig(delimiter=";;").validate()


# --------------------------------------------------------------------------- real T-Drive


def test_tdrive_subset_counts_and_cleaning(tmp_path: Path) -> None:
    tgz = shared("tdrive_beijing_taxi_1hour_subset", "taxi_log_2008_by_id_subset.tar.gz")
    out = tmp_path / "trips.parquet"
    rep = gps_import(tgz, out, config=ImportConfig(format="tdrive", chunk_rows=50_000))
    assert (rep.points, rep.vehicles, rep.files, rep.malformed) == (151_007, 8_643, 8_643, 0)
    # README: 144,397 points inside the paper's box
    df = pq.read_table(out).to_pandas()
    assert df.lon.between(116.14, 116.80).mul(df.lat.between(39.74, 40.10)).sum() == 144_397
    # NOTES.md: the obvious cleaning gives about 9,300 trips and 138,000 points
    obvious = CleanConfig(bbox="tdrive", jump_m=0, stationary_m=0, min_duration_s=0)
    _, crep = clean_trips(df, obvious)
    assert crep.counts["invalid_coords"] == 219
    assert 8_800 <= crep.counts["output_trips"] <= 9_800
    assert 133_000 <= crep.counts["output_points"] <= 143_000


def test_tdrive_subset_merged_csv_equals_the_per_taxi_files() -> None:
    merged = shared("tdrive_beijing_taxi_1hour_subset", "tdrive_subset_all_points.csv.gz")
    tgz = shared("tdrive_beijing_taxi_1hour_subset", "taxi_log_2008_by_id_subset.tar.gz")
    cfg = ImportConfig(
        format="csv",
        id_col="taxi_id",
        time_col="datetime",
        lon_col="longitude",
        lat_col="latitude",
        tz="Asia/Shanghai",
    )
    a, ra = read_gps(merged, config=cfg)
    b, _ = read_gps(tgz, config=ImportConfig(format="tdrive"))
    assert (ra.points, ra.vehicles, ra.malformed) == (151_007, 8_643, 0)
    k = ["vehicle_id", "t", "lon", "lat"]
    pd.testing.assert_frame_equal(
        a[k].sort_values(k).reset_index(drop=True), b[k].sort_values(k).reset_index(drop=True)
    )


GPX = """<?xml version="1.0" encoding="UTF-8"?>
<gpx version="1.1" creator="hand" xmlns="http://www.topografix.com/GPX/1/1">
 <trk><name>a</name>
  <trkseg>
   <trkpt lat="60.1700" lon="24.9400"><time>2024-05-06T07:00:00Z</time></trkpt>
   <trkpt lat="60.1701" lon="24.9410"><time>2024-05-06T07:00:10Z</time></trkpt>
   <trkpt lat="60.1702" lon="24.9420"></trkpt>
  </trkseg>
  <trkseg>
   <trkpt lat="60.1710" lon="24.9430"><time>2024-05-06T09:00:00+02:00</time></trkpt>
  </trkseg>
 </trk>
 <trk><name>b</name><trkseg>
   <trkpt lat="60.1720" lon="24.9440"><time>2024-05-06T07:05:00Z</time></trkpt>
 </trkseg></trk>
</gpx>
"""


def test_gpx_track_points(tmp_path: Path) -> None:
    """GPX (audit7: a new user's traces are GPX): one vehicle per file, a trip per track
    segment, times in UTC, a point without a time counted as malformed with its number."""
    d = tmp_path / "gpx"
    d.mkdir()
    (d / "car-1.gpx").write_text(GPX)
    (d / "notes.txt").write_text("not a track")
    df, rep = read_gps(d, config=ImportConfig(format="gpx"))
    assert rep.files == 1 and rep.malformed == 1 and len(df) == 4
    assert rep.malformed_examples[0].endswith(
        "car-1.gpx:point 3: time is not a date/time or epoch number"
    )
    assert set(df["vehicle_id"]) == {"car-1"}
    assert df.groupby("trip_id").size().tolist() == [2, 1, 1]  # 3 track segments
    assert df["t"].dt.strftime("%H:%M:%S").tolist() == [
        "07:00:00",
        "07:00:10",
        "07:00:00",
        "07:05:00",
    ]
    assert np.allclose(df["lon"], [24.94, 24.941, 24.943, 24.944])
    assert np.allclose(df["lat"], [60.17, 60.1701, 60.171, 60.172])
    (tmp_path / "bad.gpx").write_text("<gpx><trk><trkseg><trkpt lat=")
    with pytest.raises(GPSError, match=r"bad\.gpx: not a readable GPX file"):
        read_gps(tmp_path / "bad.gpx", config=ImportConfig(format="gpx"))
