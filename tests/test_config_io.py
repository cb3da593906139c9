"""The typed-config helpers and atomic writes shared by every stage."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from roadpred._errors import ConfigError
from roadpred._io import atomic_path, read_json, write_json
from roadpred.config import check, cli_options, from_dict, option


@dataclasses.dataclass
class DemoConfig:
    radius_m: float = option(300.0, "Search radius.")
    k: int = option(8, "Candidates per point.")
    classes: list[str] = option(["a", "b"], "Classes.")
    label: str | None = option(None, "A label.")
    fast: bool = option(False, "Go fast.")

    def validate(self) -> None:
        check(self.radius_m > 0, "radius_m", self.radius_m, "must be positive")


def test_cli_options_build_and_validate_config() -> None:
    seen: list[DemoConfig] = []
    app = typer.Typer()

    @app.command()
    @cli_options(DemoConfig)
    def cmd(name: str, config: DemoConfig) -> None:
        seen.append(config)
        print(name)

    runner = CliRunner()
    r = runner.invoke(app, ["x", "--radius-m", "50", "--classes", "c,d", "--fast"])
    assert r.exit_code == 0, r.output
    assert seen[-1] == DemoConfig(radius_m=50.0, k=8, classes=["c", "d"], label=None, fast=True)
    r = runner.invoke(app, ["y"])
    assert seen[-1] == DemoConfig()
    r = runner.invoke(app, ["z", "--radius-m", "-1"])
    assert r.exit_code != 0 and isinstance(r.exception, ConfigError)
    assert "radius_m = -1.0 is invalid: must be positive" in str(r.exception)
    r = runner.invoke(app, ["--help"])
    assert "Search radius." in r.output and "--no-fast" in r.output


def test_from_dict_rejects_unknown_keys() -> None:
    assert from_dict(DemoConfig, {"k": 3}).k == 3
    with pytest.raises(ConfigError, match=r"unknown option\(s\) \['kk'\]"):
        from_dict(DemoConfig, {"kk": 3})


def test_atomic_path_leaves_nothing_on_failure(tmp_path: Path) -> None:
    target = tmp_path / "out.json"
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("crash")
    assert list(tmp_path.iterdir()) == []
    write_json(target, {"a": 1})
    assert read_json(target) == {"a": 1}
    # Directories are replaced whole.
    d = tmp_path / "dir"
    for content in ("one", "two"):
        with atomic_path(d) as tmp:
            tmp.mkdir()
            (tmp / "f").write_text(content)
    assert (d / "f").read_text() == "two"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dir", "out.json"]
