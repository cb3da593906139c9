"""The gps and simulate commands end to end (thin wrappers: parse -> config -> library)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from roadpred import cli

ROADPRED = [sys.executable, "-m", "roadpred"]


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*ROADPRED, *args], capture_output=True, text=True, timeout=180)


def main(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, *args: str
) -> tuple[int, str]:
    """Run the CLI in this process; (exit code, stderr)."""
    monkeypatch.setattr(sys, "argv", ["roadpred", *args])
    code = 0
    try:
        cli.main()
    except SystemExit as e:
        code = int(e.code or 0)
    return code, capsys.readouterr().err


@pytest.mark.slow
def test_simulate_clean_and_reimport(tmp_path: Path) -> None:
    sim = tmp_path / "sim"
    r = run("simulate", "-o", str(sim), "--vehicles", "2", "--hours", "0.5", "--seed", "5")
    assert r.returncode == 0, r.stderr
    files = {p.name for p in sim.iterdir()}
    assert files == {"trips.parquet", "truth.parquet", "config.json", ".roadpred"}
    assert json.loads((sim / "config.json").read_text())["config"]["vehicles"] == 2
    r = run("gps", "clean", str(sim / "trips.parquet"), "-o", str(tmp_path / "clean.parquet"))
    assert r.returncode == 0, r.stderr
    assert "output_points" in r.stdout
    rep = json.loads((tmp_path / "clean.report.json").read_text())
    assert rep["counts"]["output_points"] == pq.read_metadata(tmp_path / "clean.parquet").num_rows
    # the generic Parquet reader with a column mapping reads the simulator's own output back
    r = run(
        "gps", "import", str(sim / "trips.parquet"), "-o", str(tmp_path / "again.parquet"),
        "--format", "parquet", "--id-col", "vehicle_id", "--time-col", "t", "--trip-col", "trip_id",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    a = pq.read_table(sim / "trips.parquet").to_pandas()
    b = pq.read_table(tmp_path / "again.parquet").to_pandas()
    assert (a.t.to_numpy() == b.t.to_numpy()).all() and (a.lon.to_numpy() == b.lon.to_numpy()).all()


def test_gps_import_errors_are_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    d = tmp_path / "taxi"
    d.mkdir()
    (d / "1.txt").write_text("1,2008-02-02 15:36:08,116.51172,39.92123\n1,bad,116.5,39.9\n")
    out = str(tmp_path / "t.parquet")
    code, err = main(capsys, monkeypatch, "gps", "import", str(d), "-o", out)
    assert code == 0 and "1.txt:2: time is not a date/time" in err
    code, err = main(capsys, monkeypatch, "gps", "import", str(d), "-o", out, "--strict")
    assert code == 1 and err.count("\n") == 1 and "1.txt:2" in err
    code, err = main(capsys, monkeypatch, "gps", "import", str(d), "-o", out, "--format", "kml")
    assert code == 1 and "--format 'kml' is invalid" in err
    code, err = main(
        capsys, monkeypatch, "simulate", "-o", str(tmp_path / "s"), "--interval-s", "500"
    )
    assert code == 1 and "--interval-s 500.0 is invalid" in err
