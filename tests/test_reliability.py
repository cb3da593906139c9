"""Reliability (issue 15): bad input, misuse and leftovers end in one line, never in lost files.

Each case runs through the real CLI (``roadpred.cli.main`` in this process, or a subprocess
where another process matters) and checks: exit code 1, one line on stderr, no traceback,
nothing written and nothing destroyed.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from roadpred import cli

#: A planar lon/lat square around Helsinki (4 two-way streets), as a WKT edge table.
EDGES = (
    "id,source,target,wkt\n"
    '1,1,2,"LINESTRING(24.940 60.170, 24.945 60.170)"\n'
    '2,2,1,"LINESTRING(24.945 60.170, 24.940 60.170)"\n'
    '3,2,3,"LINESTRING(24.945 60.170, 24.945 60.173)"\n'
    '4,3,2,"LINESTRING(24.945 60.173, 24.945 60.170)"\n'
    '5,3,4,"LINESTRING(24.945 60.173, 24.940 60.173)"\n'
    '6,4,3,"LINESTRING(24.940 60.173, 24.945 60.173)"\n'
    '7,4,1,"LINESTRING(24.940 60.173, 24.940 60.170)"\n'
    '8,1,4,"LINESTRING(24.940 60.170, 24.940 60.173)"\n'
)

TRIPS = (
    "id,trip_id,lon,lat,t\n"
    "7,1,24.9405,60.1701,0\n7,1,24.9420,60.1701,10\n7,1,24.9440,60.1701,20\n"
    "7,1,24.9449,60.1710,30\n7,1,24.9449,60.1725,40\n"
)


class Result:
    def __init__(self, code: int, out: str, err: str, exc: BaseException | None) -> None:
        self.code, self.out, self.err, self.exc = code, out, err, exc

    @property
    def lines(self) -> list[str]:
        return [ln for ln in self.err.strip().splitlines() if ln.strip()]

    def one_line_error(self, *needles: str) -> str:
        """Assert exit 1 with exactly one stderr line (no traceback) holding ``needles``."""
        assert self.exc is None, f"uncaught {type(self.exc).__name__}: {self.exc}"
        assert self.code == 1, (self.code, self.err)
        assert len(self.lines) == 1 and "Traceback" not in self.err, self.err
        for n in needles:
            assert n in self.lines[0], (n, self.lines[0])
        return self.lines[0]


@pytest.fixture
def roadpred(capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch):  # type: ignore[no-untyped-def]
    """Run the CLI in this process: ``roadpred("gps", "clean", ...)`` -> :class:`Result`."""

    def run(*args: str | Path) -> Result:
        monkeypatch.setattr(sys, "argv", ["roadpred", *map(str, args)])
        code, exc = 0, None
        try:
            cli.main()
        except SystemExit as e:
            code = int(e.code or 0)
        except Exception as e:  # a traceback in the real CLI
            exc = e
        c = capsys.readouterr()
        return Result(code, c.out, c.err, exc)

    return run


@pytest.fixture(scope="module")
def net_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A saved 8-segment network (built once per module through the CLI code)."""
    from roadpred.network import NetworkConfig, TableConfig, network_from_table

    d = tmp_path_factory.mktemp("net")
    (d / "edges.csv").write_text(EDGES)
    net = network_from_table(
        d / "edges.csv", table=TableConfig(), config=NetworkConfig(keep_largest_scc=False)
    )
    net.save(d / "net")
    return d / "net"


def tree(p: Path) -> dict[str, bytes]:
    """Every file under ``p`` with its bytes (to check nothing changed)."""
    return {str(f.relative_to(p)): f.read_bytes() for f in sorted(p.rglob("*")) if f.is_file()}


# ------------------------------------------------------------------------- 1. -o never destroys


def _foreign_dir(tmp_path: Path) -> Path:
    d = tmp_path / "d"
    d.mkdir()
    (d / "keep.txt").write_text("x")
    return d


def test_output_onto_foreign_directory_is_refused(roadpred, tmp_path: Path, net_dir: Path) -> None:
    (tmp_path / "trips.csv").write_text(TRIPS)
    d = _foreign_dir(tmp_path)
    cases = [
        ("gps", "import", tmp_path / "trips.csv", "-o", d, "--format", "csv"),
        ("match", net_dir, tmp_path / "trips.csv", "-o", d),
        ("network", "export", net_dir, "--geojson", d),
        ("network", "build", net_dir.parent / "edges.csv", "-o", d),
        ("simulate", net_dir, "-o", d, "--vehicles", "1", "--hours", "0.1"),
    ]
    for args in cases:
        r = roadpred(*args)
        r.one_line_error(str(d), "--force")
        assert (d / "keep.txt").read_text() == "x" and [p.name for p in d.iterdir()] == ["keep.txt"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no tmp left


def test_output_onto_an_input_is_refused(roadpred, tmp_path: Path, net_dir: Path) -> None:
    before = tree(net_dir)
    (tmp_path / "trips.csv").write_text(TRIPS)
    r = roadpred("match", net_dir, tmp_path / "trips.csv", "-o", net_dir)
    r.one_line_error(str(net_dir), "input")
    r = roadpred("match", net_dir, tmp_path / "trips.csv", "-o", tmp_path / "trips.csv")
    r.one_line_error("is the input")
    inp = tmp_path / "in"
    inp.mkdir()
    (inp / "edges.csv").write_text(EDGES)
    r = roadpred("network", "build", inp / "edges.csv", "-o", inp, "--no-keep-largest-scc")
    r.one_line_error("contains the input")
    assert (inp / "edges.csv").read_text() == EDGES
    r = roadpred("network", "export", net_dir, "--geojson", net_dir / "network.json")
    r.one_line_error("input")
    assert tree(net_dir) == before


def test_predict_output_onto_its_inputs_is_refused(
    pipeline: Path, roadpred, tmp_path: Path
) -> None:
    """``roadpred predict -o`` replaced its own trips file, or a network file (audit7)."""
    trips = tmp_path / "trips.csv"
    trips.write_text(TRIPS)
    before = tree(pipeline / "net"), tree(pipeline / "run")
    run, net = pipeline / "run", pipeline / "net"
    r = roadpred("predict", run, trips, "--network", net, "-o", trips)
    r.one_line_error("is the input")
    assert trips.read_text() == TRIPS
    r = roadpred("predict", run, trips, "--network", net, "-o", net / "network.json")
    r.one_line_error("input", "--force")
    r = roadpred("predict", run, trips, "--network", net, "-o", run / "config.json")
    r.one_line_error("input", "--force")
    r = roadpred("predict", run, trips, "--network", net, "-o", _foreign_dir(tmp_path))
    r.one_line_error("is a directory", "--force")
    assert (tree(net), tree(run)) == before


def test_evaluate_and_predict_never_replace_what_the_run_was_made_from(
    pipeline: Path, roadpred, tmp_path: Path
) -> None:
    """``evaluate --predictions m.parquet`` replaced the matched file the run's windows were cut
    from (a typo in a new user's audit9 session; ``--force`` did not matter)."""
    (tmp_path / "trips.csv").write_text(TRIPS)
    run, matched, data = pipeline / "run", pipeline / "m.parquet", pipeline / "data"
    before = matched.read_bytes(), tree(data)
    for force in ((), ("--force",)):
        r = roadpred("evaluate", run, "--predictions", matched, *force)
        r.one_line_error("is the input", "m.parquet")
        r = roadpred("predict", run, tmp_path / "trips.csv", "--network", pipeline / "net",
                     "-o", matched, *force)  # fmt: skip
        r.one_line_error("is the input", "m.parquet")
    r = roadpred("evaluate", run, "--predictions", data / "windows.npz")
    r.one_line_error("would overwrite a file of the input", "--force")
    assert (matched.read_bytes(), tree(data)) == before


def test_predict_with_another_network_names_it(
    pipeline: Path, roadpred, tmp_path: Path, net_dir: Path
) -> None:
    """The refusal said ``network = None`` / ``network = PosixPath(...)`` (audit7)."""
    (tmp_path / "trips.csv").write_text(TRIPS)
    out = tmp_path / "p.parquet"
    r = roadpred("predict", pipeline / "run", tmp_path / "trips.csv", "-o", out)
    r.one_line_error("the built-in Helsinki network (no --network) is not the network the run")
    r = roadpred(
        "predict", pipeline / "run", tmp_path / "trips.csv", "--network", net_dir, "-o", out
    )
    r.one_line_error(f"network {net_dir} is not the network the run", "pass --network")
    assert "PosixPath" not in r.err and not out.exists()


def test_output_replaces_only_what_the_tool_wrote(roadpred, tmp_path: Path, net_dir: Path) -> None:
    src = net_dir.parent / "edges.csv"
    out = tmp_path / "net"
    assert roadpred("network", "build", src, "-o", out, "--no-keep-largest-scc").code == 0
    assert (out / ".roadpred").is_file()
    # a second build replaces the tool's own directory
    assert roadpred("network", "build", src, "-o", out, "--no-keep-largest-scc").code == 0
    # a file over a directory (even the tool's) is refused: it is almost always a typo
    r = roadpred("network", "export", net_dir, "--geojson", out)
    r.one_line_error("is a directory")
    # a directory over a regular file is refused too
    f = tmp_path / "notes.txt"
    f.write_text("mine")
    roadpred("network", "build", src, "-o", f, "--no-keep-largest-scc").one_line_error("is a file")
    assert f.read_text() == "mine"
    # --force replaces a foreign directory on purpose
    d = _foreign_dir(tmp_path)
    r = roadpred("network", "build", src, "-o", d, "--no-keep-largest-scc", "--force")
    assert r.code == 0, r.err
    assert not (d / "keep.txt").exists() and (d / "network.json").is_file()
    # an empty directory is fine without --force
    e = tmp_path / "empty"
    e.mkdir()
    assert roadpred("network", "export", out, "--geojson", e).code == 0 and e.is_file()


def test_output_onto_a_special_file_is_refused(roadpred, tmp_path: Path, net_dir: Path) -> None:
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    r = roadpred("network", "export", net_dir, "--geojson", fifo, "--force")
    r.one_line_error("special file")
    assert fifo.exists() and not fifo.is_file()


def test_stale_tmp_folders_are_cleaned(tmp_path: Path) -> None:
    from roadpred._io import atomic_path

    dead = tmp_path / ".x.json.999999999.abc.tmp"  # a pid that cannot exist
    dead.mkdir()
    (dead / "x.json").write_text("half")
    old = tmp_path / ".x.json.abc.tmp"  # the old naming, no pid: removed once old enough
    old.mkdir()
    os.utime(old, (0, 0))
    alive = tmp_path / f".x.json.{os.getppid()}.abc.tmp"  # a live process: kept
    alive.mkdir()
    other = tmp_path / ".y.json.999999999.abc.tmp"  # another output: not ours to judge
    other.mkdir()
    with atomic_path(tmp_path / "x.json") as tmp:
        tmp.write_text("{}")
    assert not dead.exists() and not old.exists() and alive.exists() and other.exists()


# ------------------------------------------------------------------ 2. strict JSON, 3. stale runs


def strict_loads(text: str) -> object:
    """``json.loads`` that rejects ``NaN`` / ``Infinity`` (what a strict JSON parser does)."""

    def bad(name: str) -> object:
        raise ValueError(f"not JSON: {name}")

    return json.loads(text, parse_constant=bad)


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """network -> matched paths -> dataset -> Markov run (+ an evaluation), all through the CLI."""
    from synth import random_walks, write_matched

    sys.path.insert(0, str(Path(__file__).parent))
    from _matchnet import lattice

    d = tmp_path_factory.mktemp("pipe")
    net = lattice(6, 6, 100.0)
    net.save(d / "net")
    write_matched(random_walks(net, n_trips=30, length=14, seed=0), d / "m.parquet")
    code = _cli("dataset", "build", d / "m.parquet", "--network", d / "net", "-o", d / "data",
                "--l-in", "4", "--l-out", "2", "--split", "trip")  # fmt: skip
    assert code == 0
    assert _cli("train", d / "data", "-o", d / "run", "--model", "markov", "--no-progress") == 0
    assert _cli("evaluate", d / "run", "--split", "test") == 0
    return d


def _cli(*args: str | Path) -> int:
    old = sys.argv
    sys.argv = ["roadpred", *map(str, args)]
    try:
        cli.main()
    except SystemExit as e:
        return int(e.code or 0)
    finally:
        sys.argv = old
    return 0


def test_every_json_written_is_strict(pipeline: Path, roadpred, tmp_path: Path) -> None:
    (tmp_path / "trips.csv").write_text(TRIPS)
    r = roadpred("gps", "import", tmp_path / "trips.csv", "-o", tmp_path / "i.parquet",
                 "--format", "csv", "--time-col", "t")  # fmt: skip
    assert r.code == 0, r.err
    assert roadpred("gps", "clean", tmp_path / "i.parquet", "-o", tmp_path / "c.parquet").code == 0
    r = roadpred("simulate", pipeline / "net", "-o", tmp_path / "sim", "--vehicles", "1",
                 "--hours", "0.1")  # fmt: skip
    assert r.code == 0, r.err
    files = [*pipeline.rglob("*.json"), *tmp_path.rglob("*.json")]
    names = {f.name for f in files}
    for n in ("manifest.json", "log.json", "config.json", "eval_test.json", "network.json"):
        assert n in names, n
    assert {"i.report.json", "c.report.json"} <= names
    for f in files:
        strict_loads(f.read_text())
    # the Markov chain has no loss: null, not NaN
    log = strict_loads((pipeline / "run" / "log.json").read_text())
    assert isinstance(log, list) and log[0]["loss"] is None
    for args in (
        ("network", "info", pipeline / "net", "--json"),
        ("evaluate", pipeline / "run", "--json", "--split", "val"),
        ("dataset", "build", pipeline / "m.parquet", "--network", pipeline / "net", "-o",
         pipeline / "data", "--l-in", "4", "--l-out", "2", "--split", "trip", "--json"),
    ):  # fmt: skip
        r = roadpred(*args)
        assert r.code == 0, r.err
        strict_loads(r.out)


def test_write_json_turns_nan_into_null(tmp_path: Path) -> None:
    import numpy as np

    from roadpred._io import write_json

    write_json(tmp_path / "x.json", {"a": math.nan, "b": [math.inf, np.float32("nan"), 1.5]})
    assert strict_loads((tmp_path / "x.json").read_text()) == {"a": None, "b": [None, None, 1.5]}


def test_empty_val_split_is_a_warning(pipeline: Path, roadpred, tmp_path: Path) -> None:
    data = tmp_path / "data"
    r = roadpred("dataset", "build", pipeline / "m.parquet", "--network", pipeline / "net",
                 "-o", data, "--l-in", "4", "--l-out", "2", "--train-frac", "0.9",
                 "--val-frac", "0", "--test-frac", "0.1")  # fmt: skip
    assert r.code == 0, r.err
    r = roadpred("train", data, "-o", tmp_path / "run", "--model", "markov", "--no-progress")
    assert r.code == 0, r.err
    assert "-1.00" not in r.err and "val split" in r.err and "no windows" in r.err


def test_evaluate_refuses_a_run_whose_dataset_was_rebuilt(
    pipeline: Path, roadpred, tmp_path: Path
) -> None:
    import shutil

    data, run = tmp_path / "data", tmp_path / "run"
    shutil.copytree(pipeline / "data", data)
    assert roadpred("train", data, "-o", run, "--model", "markov", "--no-progress").code == 0
    assert roadpred("evaluate", run).code == 0
    # rebuild the dataset directory in place with other windows
    r = roadpred("dataset", "build", pipeline / "m.parquet", "--network", pipeline / "net",
                 "-o", data, "--l-in", "3", "--l-out", "2")  # fmt: skip
    assert r.code == 0, r.err
    before = tree(run)
    roadpred("evaluate", run).one_line_error(str(run), "another dataset", "rebuild")
    r = roadpred("train", data, "-o", run, "--model", "markov", "--no-progress", "--resume")
    r.one_line_error("dataset_key")
    assert tree(run) == before


def test_two_trains_into_one_directory(pipeline: Path, tmp_path: Path) -> None:
    """While one process holds the run directory, a second `train` into it fails at once."""
    from roadpred._io import dir_lock

    run = tmp_path / "run"
    with dir_lock(run):
        r = subprocess_run("train", pipeline / "data", "-o", run, "--model", "markov")
        assert r.returncode == 1 and "in use by another" in r.stderr
        assert f"pid {os.getpid()}" in r.stderr
        assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
        assert sorted(p.name for p in run.iterdir()) == [".lock"]
    # the holder is gone (a killed run's lock goes with it): the next train proceeds
    r = subprocess_run("train", pipeline / "data", "-o", run, "--model", "markov", "--no-progress")
    assert r.returncode == 0, r.stderr


def test_train_demo_experiments_refuse_a_foreign_directory(
    pipeline: Path, roadpred, tmp_path: Path
) -> None:
    """Commands that add files to a directory of their own refuse a non-empty one roadpred did
    not write (nothing written, nothing deleted); --force adds to it and keeps the user's
    files; the directory is then marked, so a second run needs no --force."""
    d = _foreign_dir(tmp_path)
    cfg = tmp_path / "exp.toml"
    cfg.write_text(f'kind = "methods"\ndataset_dir = "{pipeline / "data"}"\n')
    for args in (
        ("dataset", "build", pipeline / "m.parquet", "--network", pipeline / "net", "-o", d),
        ("train", pipeline / "data", "-o", d, "--model", "markov", "--no-progress"),
        ("demo", "--out", d, "--quick"),
        ("experiments", cfg, "-o", d),
    ):
        roadpred(*args).one_line_error(str(d), "did not write", "--force")
        assert [p.name for p in d.iterdir()] == ["keep.txt"]
    args = ("train", pipeline / "data", "-o", d, "--model", "markov", "--no-progress")
    r = roadpred(*args, "--force")
    assert r.code == 0, r.err
    assert (d / "keep.txt").read_text() == "x" and (d / "best.pt").is_file()
    assert (d / ".roadpred").is_file()
    # a dataset directory is marked; one written before the marker is still the tool's own
    data = tmp_path / "data"
    build = ("dataset", "build", pipeline / "m.parquet", "--network", pipeline / "net", "-o", data)
    assert roadpred(*build).code == 0 and (data / ".roadpred").is_file()
    (data / ".roadpred").unlink()
    r = roadpred(*build, "--l-in", "3")  # another key: rebuilt in place, no --force needed
    assert r.code == 0, r.err
    # a fresh run directory is marked too: its next use needs no --force
    run = tmp_path / "own"
    assert roadpred("train", pipeline / "data", "-o", run, "--model", "markov").code == 0
    assert (run / ".roadpred").is_file()
    r = roadpred("train", pipeline / "data", "-o", run, "--model", "markov", "--resume")
    assert r.code == 0, r.err


def test_count_models_show_no_loss(pipeline: Path, roadpred, tmp_path: Path) -> None:
    """A model fitted without gradient steps has no loss: its progress line shows none (it
    showed `loss nan`)."""
    from roadpred.train import epoch_summary

    r = roadpred("train", pipeline / "data", "-o", tmp_path / "run", "--model", "markov")
    assert r.code == 0, r.err
    line = next(ln for ln in r.out.splitlines() if ln.startswith("epoch 1:"))
    assert "nan" not in line and "loss" not in line and "val AMR" in line
    row = {"loss": 1.5, "val_amr": 60.0, "val_de": 40.0}
    assert epoch_summary(row) == "loss 1.5000  val AMR 60.00 %  DE 40.00 %"


def subprocess_run(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "roadpred", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=120,
    )


# -------------------------------------------------------------------------------- 4. bounds


def test_evaluate_beam_beyond_the_memory_limit_is_refused(pipeline: Path, roadpred) -> None:
    before = tree(pipeline / "run")
    line = roadpred("evaluate", pipeline / "run", "--beam", "100000").one_line_error(
        "--beam 100000", "GB", "--max-decode-gb"
    )
    assert "use --beam" in line
    assert tree(pipeline / "run") == before
    # under the limit the batch shrinks instead: same result as with the default batch
    a = roadpred("evaluate", pipeline / "run", "--beam", "3", "--json")
    b = roadpred("evaluate", pipeline / "run", "--beam", "3", "--json", "--max-decode-gb", "0.01")
    assert a.code == b.code == 0, (a.err, b.err)
    assert json.loads(a.out)["amr"] == json.loads(b.out)["amr"]


def test_match_lattice_beyond_the_limit_is_refused(roadpred, tmp_path: Path, net_dir: Path) -> None:
    (tmp_path / "trips.csv").write_text(TRIPS)
    before = tree(net_dir)
    r = roadpred("match", net_dir, tmp_path / "trips.csv", "-o", tmp_path / "m.parquet",
                 "--k", "1024", "--max-lattice-gb", "0.0001")  # fmt: skip
    r.one_line_error("5 points", "k 1024", "--max-lattice-gb")
    assert not (tmp_path / "m.parquet").exists() and tree(net_dir) == before  # no UBODT built


# ------------------------------------------------------------------- 5./6. matching input


def test_match_bad_time_and_crs_are_one_line(roadpred, tmp_path: Path, net_dir: Path) -> None:
    out = tmp_path / "m.parquet"
    bad_t = tmp_path / "bad_t.csv"
    words = "\n".join(ln.rsplit(",", 1)[0] + ",noon" for ln in TRIPS.strip().split("\n")[1:])
    bad_t.write_text(TRIPS.split("\n")[0] + "\n" + words + "\n")  # no time at all: an error
    roadpred("match", net_dir, bad_t, "-o", out).one_line_error("time column 't'", "'noon'")
    (tmp_path / "trips.csv").write_text(TRIPS)
    r = roadpred("match", net_dir, tmp_path / "trips.csv", "-o", out, "--crs", "nonsense")
    r.one_line_error("unknown CRS 'nonsense'")
    r = roadpred("match", net_dir, tmp_path / "trips.csv", "-o", out, "--crs", "EPSG:3006")
    r.one_line_error("--crs EPSG:3006 applies to x/y")
    xy = tmp_path / "xy.csv"
    xy.write_text(TRIPS.replace("lon,lat", "x,y"))
    r = roadpred("match", net_dir, xy, "-o", out, "--crs", "nonsense")
    r.one_line_error("unknown CRS 'nonsense'")
    assert not out.exists()


def test_match_skips_and_counts_one_malformed_cell(
    roadpred, tmp_path: Path, net_dir: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """One cell that is not a number or a time among good ones skips that fix, counted and
    named; it stopped the whole run (audit7)."""
    rows = TRIPS.strip().split("\n")
    rows[2] = rows[2].replace("24.9420", "abc")
    rows[4] = rows[4].replace(",30", ",noon")
    (tmp_path / "bad.csv").write_text("\n".join(rows) + "\n")
    r = roadpred("match", net_dir, tmp_path / "bad.csv", "-o", tmp_path / "m.parquet")
    assert r.exc is None and r.code == 0, (r.code, r.err)
    assert "points 5, matched 3, skipped 2 (bad_coordinate 1, bad_time 1)" in r.out
    # a logged warning (stderr in the CLI: the first bad cell of each column)
    assert "column 'lon': 1 value(s) are not a number (first: 'abc', row 2)" in caplog.text
    assert "column 't': 1 value(s) are not a time (first: 'noon', row 4)" in caplog.text
    assert (tmp_path / "m.parquet").is_file()
    rows = TRIPS.strip().split("\n")  # 3 of 5 unreadable: a wrong column, not a bad row
    rows[1:4] = [r.replace(",60.17", ",north60.17") for r in rows[1:4]]
    (tmp_path / "worse.csv").write_text("\n".join(rows) + "\n")
    r = roadpred("match", net_dir, tmp_path / "worse.csv", "-o", tmp_path / "w.parquet")
    r.one_line_error("column 'lat': 3 value(s) are not numbers", "check the column names")


def test_match_says_where_the_fixes_are_when_none_matches(
    roadpred, tmp_path: Path, net_dir: Path
) -> None:
    """lon/lat swapped (or x/y in another CRS): not one fix matches; the run names both spans
    and the likely causes instead of a silent empty output (audit7)."""
    lines = TRIPS.strip().split("\n")
    swapped = [lines[0]] + [",".join(r.split(",")[:2] + r.split(",")[2:4][::-1] + r.split(",")[4:])
                            for r in lines[1:]]  # fmt: skip
    (tmp_path / "sw.csv").write_text("\n".join(swapped) + "\n")
    r = roadpred("match", net_dir, tmp_path / "sw.csv", "-o", tmp_path / "sw.parquet")
    assert r.code == 0 and "matched 0" in r.out, (r.code, r.err)
    (warn,) = [ln for ln in r.lines if ln.startswith("warning:")]
    assert "lon/lat 24.94..24.945, 60.17..60.173" in warn  # the network
    assert "the fixes span lon/lat 60.1701..60.1725, 24.9405..24.9449" in warn
    assert "swapped" in warn and "--crs" in warn
    r = roadpred("dataset", "build", tmp_path / "sw.parquet", "--network", net_dir,
                 "-o", tmp_path / "data", "--l-in", "2", "--l-out", "1")  # fmt: skip
    r.one_line_error("no matched path in it", "skipped counts")  # not "lower --l-in / --l-out"
    (tmp_path / "ok.csv").write_text(TRIPS)
    r = roadpred("match", net_dir, tmp_path / "ok.csv", "-o", tmp_path / "ok.parquet")
    assert r.code == 0 and "warning" not in r.err


def test_match_names_the_column_mapping_fix(roadpred, tmp_path: Path, net_dir: Path) -> None:
    """Other column names: the error named the accepted ones but not how to map them (audit7)."""
    (tmp_path / "car.csv").write_text(TRIPS.replace("id,trip_id,", "car,trip,"))
    r = roadpred("match", net_dir, tmp_path / "car.csv", "-o", tmp_path / "m.parquet")
    r.one_line_error("trips need a trip id column", "roadpred gps import", "--id-col")
    (tmp_path / "ll.csv").write_text(TRIPS.replace("lon,lat", "lng_deg,lat_deg"))
    r = roadpred("match", net_dir, tmp_path / "ll.csv", "-o", tmp_path / "m.parquet")
    r.one_line_error("trips need lon/lat or x/y columns", "--lon-col")
    assert not (tmp_path / "m.parquet").exists()


def test_match_sorts_shuffled_rows_by_time(roadpred, tmp_path: Path, net_dir: Path) -> None:
    lines = TRIPS.strip().split("\n")
    (tmp_path / "a.csv").write_text(TRIPS)
    (tmp_path / "b.csv").write_text("\n".join([lines[0], *reversed(lines[1:])]) + "\n")
    a = roadpred("match", net_dir, tmp_path / "a.csv", "-o", tmp_path / "a.parquet")
    b = roadpred("match", net_dir, tmp_path / "b.csv", "-o", tmp_path / "b.parquet")
    assert a.code == b.code == 0, (a.err, b.err)
    assert "bad_time" not in b.out and "1 trip(s) had rows out of time order" in b.err
    assert "out of time order" not in a.err
    assert a.out.split("->")[0].split(";")[0] == b.out.split("->")[0].split(";")[0]


def test_ctrl_c_in_match_exits_130_and_writes_nothing(
    roadpred, tmp_path: Path, net_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Ctrl-C in the middle of a command is exit status 130 and no output (typer >= 0.29 turns
    KeyboardInterrupt into a *returned* 130, which was exit status 0: audit7)."""
    from roadpred import matching

    def interrupted(*_a: object, **_k: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(matching, "match_trips", interrupted)
    (tmp_path / "trips.csv").write_text(TRIPS)
    out = tmp_path / "m.parquet"
    r = roadpred("match", net_dir, tmp_path / "trips.csv", "-o", out)
    assert r.exc is None and r.code == 130, (r.code, r.err)
    assert r.lines == ["interrupted"] and not out.exists()
    assert roadpred("--version").code == 0  # a plain Exit() is still status 0


# ------------------------------------------------------------- 5. one line, not a traceback


def test_edge_table_with_an_empty_geometry_cell(roadpred, tmp_path: Path) -> None:
    e = tmp_path / "edges.csv"
    e.write_text(EDGES.replace('"LINESTRING(24.945 60.170, 24.945 60.173)"', ""))
    r = roadpred("network", "build", e, "-o", tmp_path / "net")
    r.one_line_error("row 3 (id 3)", "empty")
    assert not (tmp_path / "net").exists()


def _copy_net(net_dir: Path, tmp_path: Path) -> Path:
    import shutil

    return Path(shutil.copytree(net_dir, tmp_path / "net"))


def test_corrupt_saved_network(roadpred, tmp_path: Path, net_dir: Path) -> None:
    net = _copy_net(net_dir, tmp_path)
    (net / "network.json").write_text('{"format": "roadpred-network", "vers')
    roadpred("network", "info", net).one_line_error("network.json", "corrupt", "rebuild")
    net = _copy_net(net_dir, tmp_path / "b")
    data = (net / "arrays.npz").read_bytes()
    (net / "arrays.npz").write_bytes(data[: len(data) // 2])
    roadpred("network", "info", net).one_line_error("cannot read the saved network", "rebuild")


def test_truncated_checkpoint_on_resume(pipeline: Path, roadpred, tmp_path: Path) -> None:
    import shutil

    run = Path(shutil.copytree(pipeline / "run", tmp_path / "run"))
    data = (run / "last.pt").read_bytes()
    (run / "last.pt").write_bytes(data[: len(data) // 3])
    r = roadpred("train", pipeline / "data", "-o", run, "--model", "markov", "--resume")
    r.one_line_error("last.pt", "corrupt")
    roadpred("evaluate", run, "--checkpoint", "last").one_line_error("last.pt", "corrupt")


def test_corrupt_windows_cache_is_rebuilt(pipeline: Path, roadpred, tmp_path: Path) -> None:
    import shutil

    data = Path(shutil.copytree(pipeline / "data", tmp_path / "data"))
    (data / "windows.npz").write_bytes(b"PK\x03\x04 not a zip")
    roadpred("train", data, "-o", tmp_path / "run").one_line_error("damaged", "--force")
    args = ("dataset", "build", pipeline / "m.parquet", "--network", pipeline / "net", "-o", data,
            "--l-in", "4", "--l-out", "2", "--split", "trip", "--json")  # fmt: skip
    r = roadpred(*args)
    assert r.code == 0, r.err
    assert (
        json.loads(r.out)["sizes"]
        == json.loads((pipeline / "data" / "manifest.json").read_text())["sizes"]
    )
    from roadpred.dataset import dataset_load

    assert len(dataset_load(data).windows) == len(dataset_load(pipeline / "data").windows)


# --------------------------------------------------------------------- 6. silent surprises


def test_network_crs_outside_its_area_of_use(roadpred, tmp_path: Path, net_dir: Path) -> None:
    src = net_dir.parent / "edges.csv"
    r = roadpred("network", "build", src, "-o", tmp_path / "n", "--crs", "EPSG:3006")
    r.one_line_error("EPSG:3006", "area of use", "drop --crs")
    r = roadpred("network", "build", src, "-o", tmp_path / "n", "--crs", "nonsense")
    r.one_line_error("unknown CRS 'nonsense'")
    assert not (tmp_path / "n").exists()


# ------------------------------------------------------------- property: every reader, any input

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

#: Nasty cells: empty, non-numbers, out-of-range and non-finite numbers, quotes, separators.
_CELLS = st.sampled_from(
    ["", "nan", "NaN", "inf", "-inf", "1e999", "95", "-200", "abc", '"', "'", ";", ",", "0",
     "1", "24.94", "60.17", "2008-02-02 15:36:08", "1201930244", "[[", "[[1,2]]", "null",
     "\\", "\t", "é", "LINESTRING(0 0, 1 1)", "LINESTRING(", "{"]
)  # fmt: skip
_ROWS = st.lists(st.lists(_CELLS, min_size=0, max_size=9), min_size=0, max_size=12)

#: (CLI arguments with IN / OUT placeholders, input file name) for every reader.
READERS = [
    (["gps", "import", "IN", "-o", "OUT", "--format", "tdrive"], "in.txt"),
    (["gps", "import", "IN", "-o", "OUT", "--format", "chengdu"], "in.txt"),
    (["gps", "import", "IN", "-o", "OUT", "--format", "deeptte"], "in.json"),
    (["gps", "import", "IN", "-o", "OUT", "--format", "porto"], "in.csv"),
    (["gps", "import", "IN", "-o", "OUT", "--format", "csv"], "in.csv"),
    (["gps", "import", "IN", "-o", "OUT", "--format", "parquet"], "in.parquet"),
    (["gps", "import", "IN", "-o", "OUT", "--format", "csv"], "in.csv.gz"),
    (["gps", "import", "IN", "-o", "OUT", "--format", "csv"], "in.tar.gz"),
    (["gps", "clean", "IN", "-o", "OUT"], "in.parquet"),
    (["network", "build", "IN", "-o", "OUT"], "edges.csv"),
    (["match", "NET", "IN", "-o", "OUT"], "trips.csv"),
]


def _inproc(args: list[str]) -> Result:
    import contextlib
    import io

    out, err = io.StringIO(), io.StringIO()
    old, code, exc = sys.argv, 0, None
    sys.argv = ["roadpred", *args]
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            cli.main()
    except SystemExit as e:
        code = int(e.code or 0)
    except Exception as e:
        exc = e
    finally:
        sys.argv = old
    return Result(code, out.getvalue(), err.getvalue(), exc)


def _check_reader(args: list[str], name: str, data: bytes, net_dir: Path) -> None:
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        inp, out = Path(d) / name, Path(d) / "out"
        inp.write_bytes(data)
        sub = {"IN": str(inp), "OUT": str(out), "NET": str(net_dir)}
        r = _inproc([sub.get(a, a) for a in args])
        assert r.exc is None, (
            f"{args[:2]} on {data[:80]!r}: uncaught {type(r.exc).__name__}: {r.exc}"
        )
        assert "Traceback" not in r.err
        if r.code != 0:
            assert r.code == 1 and len(r.lines) == 1, (data[:80], r.err)
            left = sorted(p.name for p in Path(d).iterdir())
            assert left == [name], left  # nothing written, no tmp left


def _gz(data: bytes) -> bytes:
    import gzip

    return gzip.compress(data)


def _tgz(data: bytes) -> bytes:
    import io
    import tarfile

    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        info = tarfile.TarInfo("a.csv")
        info.size = len(data)
        tf.addfile(info, io.BytesIO(data))
    return buf.getvalue()


PROPS = settings(
    max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


@pytest.mark.parametrize(("args", "name"), READERS, ids=[f"{a[0]}-{a[-1]}-{n}" for a, n in READERS])
@PROPS
@given(data=st.binary(max_size=400), cut=st.integers(0, 400))
def test_readers_on_random_bytes(
    args: list[str], name: str, data: bytes, cut: int, net_dir: Path
) -> None:
    if name.endswith(".tar.gz"):
        data = _tgz(data)[: cut + 10]  # a truncated or whole archive of random bytes
    elif name.endswith(".gz"):
        data = _gz(data)[: cut + 10]
    _check_reader(args, name, data, net_dir)


@pytest.mark.parametrize(("args", "name"), READERS, ids=[f"{a[0]}-{a[-1]}-{n}" for a, n in READERS])
@PROPS
@given(rows=_ROWS, sep=st.sampled_from([",", ";"]), header=st.booleans())
def test_readers_on_malformed_rows(
    args: list[str], name: str, rows: list[list[str]], sep: str, header: bool, net_dir: Path
) -> None:
    head = {
        "in.csv": "id,trip_id,lon,lat,time",
        "in.csv.gz": "id,trip_id,lon,lat,time",
        "in.tar.gz": "id,trip_id,lon,lat,time",
        "edges.csv": "id,source,target,wkt",
        "trips.csv": "id,lon,lat,t",
    }.get(name, "")
    text = "\n".join(([head] if header and head else []) + [sep.join(r) for r in rows]) + "\n"
    data = text.encode()
    if name.endswith(".parquet"):
        import io

        import pandas as pd

        width = max([len(r) for r in rows] + [1])
        cols = ["id", "trip_id", "lon", "lat", "t", "vehicle_id", "x", "y", "occupied"][:width]
        df = pd.DataFrame(
            [r + [""] * (width - len(r)) for r in rows] or [[""] * width], columns=cols
        )
        buf = io.BytesIO()
        df.to_parquet(buf)
        data = buf.getvalue()
    elif name.endswith(".tar.gz"):
        data = _tgz(data)
    elif name.endswith(".gz"):
        data = _gz(data)
    _check_reader(args, name, data, net_dir)


# ------------------------------------------------------------------------ 5./6. GPS readers


def _big_csv(tmp_path: Path) -> Path:
    rows = "".join(f"7,1,24.94,60.17,{i}\n" for i in range(5000))
    p = tmp_path / "a.csv"
    p.write_text("id,trip_id,lon,lat,time\n" + rows)
    return p


def test_truncated_tar_gz_and_jsonl_gz(roadpred, tmp_path: Path) -> None:
    import gzip
    import tarfile

    src = _big_csv(tmp_path)
    with tarfile.open(tmp_path / "a.tar.gz", "w:gz") as tf:
        tf.add(src, arcname="a.csv")
    data = (tmp_path / "a.tar.gz").read_bytes()
    (tmp_path / "t.tar.gz").write_bytes(data[: len(data) // 2])
    out = tmp_path / "o.parquet"
    r = roadpred("gps", "import", tmp_path / "t.tar.gz", "-o", out, "--format", "csv")
    r.one_line_error("t.tar.gz", "truncated or corrupt")
    lines = "".join(
        json.dumps({"driverID": 1, "dateID": 1, "timeID": 1, "lngs": [104.0] * 50,
                    "lats": [30.6] * 50, "time_gap": list(range(50))}) + "\n"
        for _ in range(200)
    )  # fmt: skip
    data = gzip.compress(lines.encode())
    (tmp_path / "t.jsonl.gz").write_bytes(data[: len(data) // 2])
    r = roadpred("gps", "import", tmp_path / "t.jsonl.gz", "-o", out, "--format", "deeptte")
    assert r.code == 1 and "aborted" not in r.err
    r.one_line_error("t.jsonl.gz", "truncated or corrupt")
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_gps_clean_on_a_file_that_is_not_parquet(roadpred, tmp_path: Path) -> None:
    src = _big_csv(tmp_path)
    r = roadpred("gps", "clean", src, "-o", tmp_path / "c.parquet")
    r.one_line_error("a.csv", "not a trips Parquet file")
    assert not (tmp_path / "c.parquet").exists()


def test_gps_import_counts_non_finite_and_out_of_range_fixes(roadpred, tmp_path: Path) -> None:
    p = tmp_path / "a.csv"
    p.write_text(
        "id,trip_id,lon,lat,time\n7,1,24.94,60.17,0\n7,1,nan,60.17,1\n7,1,24.94,inf,2\n"
        "7,1,24.94,95,3\n7,1,-200,60.17,4\n7,1,,60.17,5\n7,1,24.95,60.17,6\n"
    )
    out = tmp_path / "o.parquet"
    r = roadpred("gps", "import", p, "-o", out, "--format", "csv")
    assert r.code == 0, r.err
    rep = strict_loads((tmp_path / "o.report.json").read_text())
    assert isinstance(rep, dict) and rep["points"] == 2 and rep["malformed"] == 5
    import pyarrow.parquet as pq

    assert pq.read_table(out).num_rows == 2


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("dataset", "build", "m.parquet", "--network", "n", "-o", "d", "--l-in", "0"),
         "--l-in 0 is invalid"),
        (("gps", "clean", "t.parquet", "-o", "c.parquet", "--bbox", "10,10,0,0"),
         "--bbox '10,10,0,0' is invalid"),
        (("gps", "import", "t.csv", "-o", "i.parquet", "--tz", "Mars/Phobos"),
         "--tz 'Mars/Phobos' is invalid"),
        (("match", "net", "t.parquet", "-o", "m.parquet", "--k", "0"), "--k 0 is invalid"),
        (("train", "data", "-o", "run", "--model", "nope"), "--model 'nope' is invalid"),
        (("train", "data", "-o", "run", "--kind", "nope"), "--kind 'nope' is invalid"),
        (("train", "data", "-o", "run", "--kind", "successor", "--succ-decoder", "nope"),
         "--succ-decoder 'nope' is invalid"),
        (("demo", "--out", "d", "--train-epochs", "0"), "--train-epochs 0 is invalid"),
        (("match", "net", "t.parquet", "-o", "m.parquet", "--dask", "local:0"),
         "--dask 'local:0' is invalid"),
    ],
)  # fmt: skip
def test_bad_option_values_name_the_flag(
    roadpred, args: tuple[str, ...], needle: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A bad option value is named by the flag the user typed, not the config field (audit7's
    left-over, fixed by audit8): ``--l-in 0 is invalid``, not ``l_in = 0 is invalid``."""
    monkeypatch.chdir(tmp_path)  # the paths are never reached, but stay out of the checkout
    roadpred(*args).one_line_error(needle)
    assert list(tmp_path.iterdir()) == []


def test_gps_import_of_projected_xy_names_crs(roadpred, tmp_path: Path) -> None:
    """x/y in metres mapped as lon/lat: every fix is out of range; the error names --crs
    (audit7), and ``--crs EPSG:3857`` reads them as lon/lat where they are (audit8)."""
    import numpy as np
    import pyarrow.parquet as pq
    import pyproj

    lon, lat = [24.9384, 24.9401, 24.9420], [60.1699, 60.1702, 60.1710]
    x, y = pyproj.Transformer.from_crs("EPSG:4326", "EPSG:3857", always_xy=True).transform(lon, lat)
    f = tmp_path / "merc.csv"
    f.write_text(
        "id,x,y,t\n"
        + "".join(f"7,{a!r},{b!r},{10 * i}\n" for i, (a, b) in enumerate(zip(x, y, strict=True)))
    )
    args = ("--format", "csv", "--lon-col", "x", "--lat-col", "y", "--time-col", "t")
    out = tmp_path / "o.parquet"
    r = roadpred("gps", "import", f, *args, "-o", out)
    r.one_line_error("out of range", "need --crs EPSG:XXXX")
    assert not out.exists()
    r = roadpred("gps", "import", f, *args, "--crs", "EPSG:3857", "-o", out)
    assert r.code == 0, r.err
    got = pq.read_table(out).to_pandas()
    assert np.allclose(got.lon, lon, atol=1e-9) and np.allclose(got.lat, lat, atol=1e-9)
    r = roadpred("gps", "import", f, *args, "--crs", "nonsense", "-o", tmp_path / "n.parquet")
    r.one_line_error("unknown CRS 'nonsense'")
    r = roadpred("gps", "import", f, "--crs", "EPSG:3857", "-o", tmp_path / "n.parquet")
    r.one_line_error("--crs 'EPSG:3857' is invalid: only for --format csv or parquet")
    assert not (tmp_path / "n.parquet").exists()


def test_porto_keeps_the_source_trip_id(roadpred, tmp_path: Path) -> None:
    from tests.test_readers import PORTO

    p = tmp_path / "train.csv"
    p.write_text(PORTO)
    out = tmp_path / "o.parquet"
    r = roadpred("gps", "import", p, "-o", out, "--format", "porto")
    assert r.code == 0, r.err
    import pyarrow.parquet as pq

    df = pq.read_table(out).to_pandas()
    a = df[df.vehicle_id == "20000589"]
    assert set(a.source_trip_id) == {"1372636858620000589"} and len(a) == 3
    assert df.groupby("trip_id").source_trip_id.nunique().eq(1).all()


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_demo_writes_strict_json(tmp_path: Path) -> None:
    """Every JSON file of a quick demo run parses with a parser that rejects NaN."""
    r = subprocess.run(
        [sys.executable, "-m", "roadpred", "demo", "--quick", "--out", str(tmp_path / "d")],
        capture_output=True,
        text=True,
        timeout=200,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    files = list((tmp_path / "d").rglob("*.json"))
    assert "metrics.json" in {f.name for f in files} and len(files) > 5
    for f in files:
        strict_loads(f.read_text())


@pytest.mark.parametrize("memory_rows", [20_000_000, 1000])  # one part; two parts
def test_gps_clean_keeps_the_source_trip_id(roadpred, tmp_path: Path, memory_rows: int) -> None:
    """`gps clean` keeps a source key the import kept (Porto's TRIP_ID) instead of replacing it
    with the imported trip number, in one part and in several."""
    from tests.test_readers import PORTO_HEADER

    rows = [
        f'"{1372636858620000000 + k}","C","","","{20000000 + k % 50}","{1372636858 + 60 * k}",'
        f'"A","False","[[-8.6186,41.1414],[-8.6185,41.1413],[-8.6203,41.1425]]"'
        for k in range(600)
    ]  # 1,800 fixes of 600 trips
    p = tmp_path / "train.csv"
    p.write_text("\n".join([PORTO_HEADER, *rows]) + "\n")
    raw, out = tmp_path / "raw.parquet", tmp_path / "clean.parquet"
    assert roadpred("gps", "import", p, "-o", raw, "--format", "porto").code == 0
    r = roadpred(
        "gps", "clean", raw, "-o", out, "--min-duration-s", "0", "--min-points", "2",
        "--memory-rows", str(memory_rows),
    )  # fmt: skip
    assert r.code == 0, r.err
    import pyarrow as pa
    import pyarrow.parquet as pq

    t = pq.read_table(out)
    assert t.schema.field("source_trip_id").type == pa.string()
    df = t.to_pandas()
    assert df.trip_id.nunique() == 600 and len(df) == 1800
    # each cleaned trip still names its own Porto trip, whichever part it was cleaned in
    assert df.groupby("trip_id").source_trip_id.nunique().eq(1).all()
    assert set(df.source_trip_id) == {str(1372636858620000000 + k) for k in range(600)}
