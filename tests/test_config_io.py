"""The typed-config helpers and atomic writes shared by every stage."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import ClassVar

import pytest
import typer
from typer.testing import CliRunner

from roadpred._errors import ConfigError
from roadpred._io import atomic_path, read_json, write_json
from roadpred.config import check, cli_options, from_dict, option, share_fields, stage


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


@dataclasses.dataclass
class StageA:
    k: int = option(8, "Candidates.")
    seed: int = option(0, "Seed of A.")
    size: int = option(0, "Filled in by the code.", cli=False)


@dataclasses.dataclass
class StageB:
    k: int = option(1, "Another k.")
    lr: float = option(1e-3, "Rate.")
    seed: int = option(0, "Seed of B.")
    kind: str = option("x", "Set by the preset.", aliases=("--model",))

    def validate(self) -> None:
        check(self.lr > 0, "lr", self.lr, "must be > 0")


@dataclasses.dataclass
class Preset:
    fixed: ClassVar[tuple[str, ...]] = ("b.kind",)

    seed: int = option(0, "Seed of every stage.")
    a: StageA = stage(lambda: StageA(k=4), "stage a")
    b: StageB = stage(StageB, "stage b")

    def __post_init__(self) -> None:
        share_fields(self)

    def validate(self) -> None:
        self.b.validate()


def test_cli_options_of_a_preset_flatten_its_stages() -> None:
    seen: list[Preset] = []
    app = typer.Typer()

    @app.command()
    @cli_options(Preset)
    def cmd(config: Preset) -> None:
        seen.append(config)

    runner = CliRunner()
    # --lr is unique, so it has its short name; k is in both stages: only --a-k / --b-k
    r = runner.invoke(app, ["--lr", "0.5", "--a-k", "2", "--b-k", "3", "--seed", "9"])
    assert r.exit_code == 0, r.output
    assert seen[-1].a == StageA(k=2, seed=9) and seen[-1].b == StageB(k=3, lr=0.5, seed=9)
    assert runner.invoke(app, []).exit_code == 0 and seen[-1] == Preset()
    assert seen[-1].a.k == 4  # the preset's value, written once in the preset
    r = runner.invoke(app, ["--help"], env={"COLUMNS": "200"})
    assert "--b-lr" in r.output and "--a-k" in r.output and " --k " not in r.output
    for hidden in ("--a-seed", "--a-size", "--b-kind", "--model"):
        assert hidden not in r.output, hidden
    r = runner.invoke(app, ["--k", "1"])
    assert r.exit_code != 0
    r = runner.invoke(app, ["--lr", "-1"])
    assert isinstance(r.exception, ConfigError) and "lr = -1.0" in str(r.exception)


def test_from_dict_reads_stage_tables() -> None:
    cfg = from_dict(Preset, {"seed": 3, "b": {"lr": 0.1}})
    assert cfg.b == StageB(lr=0.1, seed=3) and cfg.a == StageA(k=4, seed=3)
    with pytest.raises(ConfigError, match=r"\['lr'\].*\[b\] lr"):
        from_dict(Preset, {"lr": 0.1})
    with pytest.raises(ConfigError, match=r"\['seed'\] in \[a\]"):
        from_dict(Preset, {"a": {"seed": 1}})  # the preset's seed, not the stage's
    with pytest.raises(ConfigError, match=r"\[a\] must be a table"):
        from_dict(Preset, {"a": 3})
