"""The command line: version, help, errors in one line with a non-zero exit code."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from tests.conftest import shared

ROADPRED = [sys.executable, "-m", "roadpred"]


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*ROADPRED, *args], capture_output=True, text=True, timeout=120)


def test_version_and_help() -> None:
    r = run("--version")
    assert r.returncode == 0 and r.stdout.startswith("roadpred ")
    r = run("--help")
    assert r.returncode == 0 and "network" in r.stdout


def test_help_names_every_option_whole_at_80_columns() -> None:
    """A new user's terminal (or `--help | less`) is 80 columns: every option name of every
    verb is printed whole (rich's table cut them: `--transition-beta-m…` for three options)."""
    from typing import Any

    import typer
    from typer.testing import CliRunner

    from roadpred.cli import app

    def leaves(cmd: Any, path: list[str]) -> list[tuple[list[str], Any]]:
        if hasattr(cmd, "commands"):
            return [x for n, sub in cmd.commands.items() for x in leaves(sub, [*path, n])]
        return [(path, cmd)]

    runner = CliRunner()
    checked = 0
    for path, cmd in leaves(typer.main.get_command(app), []):
        r = runner.invoke(app, [*path, "--help"], env={"COLUMNS": "80"})
        assert r.exit_code == 0, (path, r.output)
        assert "…" not in r.output, (path, [x for x in r.output.splitlines() if "…" in x])
        words = set(r.output.replace(",", " ").replace("/", " ").split())
        for p in cmd.params:
            if getattr(p, "param_type_name", "") != "option":
                continue
            for name in [*p.opts, *p.secondary_opts]:
                assert name in words, (path, name)
                checked += 1
    assert checked > 300


def test_network_build_info_export(tmp_path: Path) -> None:
    edges = shared("fmm_example_data", "toy_network", "edges.shp")
    r = run(
        "network",
        "build",
        str(edges),
        "-o",
        str(tmp_path / "toy"),
        "--planar",
        "--no-keep-largest-scc",
    )
    assert r.returncode == 0, r.stderr
    r = run("network", "info", str(tmp_path / "toy"), "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["n_segments"] == 30 and info["n_successor_pairs"] == 65
    assert info["crs_metric"] == "planar" and info["largest_scc_fraction"] == 26 / 30
    for key in ("n_nodes", "total_length_km", "bbox"):
        assert key in info
    r = run("network", "export", str(tmp_path / "toy"), "--geojson", str(tmp_path / "t.geojson"))
    assert r.returncode == 0 and (tmp_path / "t.geojson").is_file()


def test_errors_are_one_line_and_nonzero(tmp_path: Path) -> None:
    r = run("network", "build", str(tmp_path / "missing.csv"), "-o", str(tmp_path / "x"))
    assert r.returncode == 1
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "missing.csv" in lines[0] and "Traceback" not in r.stderr
    assert not (tmp_path / "x").exists()
    r = run("network", "info", str(tmp_path))
    assert r.returncode == 1 and "not a saved roadpred network" in r.stderr


def test_ctrl_c_while_the_cli_loads_is_one_line(monkeypatch, capsys) -> None:  # type: ignore[no-untyped-def]
    """Ctrl-C in the first seconds, while ``roadpred.cli`` imports torch & co, printed a
    traceback through the imports (audit7); it is exit status 130 and one line."""
    import importlib.abc

    import pytest

    from roadpred.__main__ import run as entry

    class Interrupted(importlib.abc.MetaPathFinder):
        def find_spec(self, name: str, *_a: object) -> None:
            if name == "roadpred.cli":
                raise KeyboardInterrupt

    monkeypatch.delitem(sys.modules, "roadpred.cli", raising=False)
    monkeypatch.setattr(sys, "meta_path", [Interrupted(), *sys.meta_path])
    with pytest.raises(SystemExit) as e:
        entry()
    assert e.value.code == 130 and capsys.readouterr().err == "interrupted\n"


def test_the_script_runs_the_guarded_entry() -> None:
    import tomllib

    meta = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())
    assert meta["project"]["scripts"]["roadpred"] == "roadpred.__main__:run"
