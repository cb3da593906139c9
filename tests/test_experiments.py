"""roadpred experiments: configs, the shared train/evaluate function, tables and plots."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from roadpred._errors import ConfigError
from roadpred.cli import app
from roadpred.dataset import DatasetConfig, dataset_build
from roadpred.experiments import PAPER, ExperimentConfig, load_experiment_config
from roadpred.models.config import ModelConfig
from roadpred.report import label, markdown_table
from roadpred.train import TrainConfig
from synth import grid_network, random_walks, write_matched

PNG = b"\x89PNG\r\n\x1a\n"
TINY = (
    "[model]\nd_model = 16\nn_heads = 2\nd_ff = 32\n"
    "[train]\nepochs = 1\nbatch_size = 32\nthreads = 1\n"
)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("exp")
    net = grid_network(5, 5)
    write_matched(random_walks(net, n_trips=30, length=14, seed=1), d / "m.parquet")
    # a dataset directory doubles as the network (its graph.npz)
    dataset_build(d / "m.parquet", net, out_dir=d / "data", config=DatasetConfig(l_in=4, l_out=2))
    return d


def test_labels_follow_the_paper() -> None:
    assert label("lstm", True) == "LSTM-ED+Filter" and label("lstm", False) == "LSTM-ED"
    assert label("statvtpred", True) == "STATVTPred"
    assert label("statvtpred", False) == "STATVTPred-Filter"
    # connected by construction: one name whatever the Filter setting
    assert label("successor", True) == label("successor", False) == "Successor"
    assert {r["method"] for r in PAPER["tab:duibi"]["rows"]} == {
        "LSTM-ED",
        "LSTM-ED+Filter",
        "Transformer",
        "STATVTPred-Filter",
        "STATVTPred",
    }
    # Table VI as in the .tex: 16 cells, DE + AMR = 100 except where the paper's do not add up
    cells = PAPER["tab:tab22"]["rows"]
    assert len(cells) == 16 and cells[-1] == {"l_in": 8, "l_out": 4, "de": 26.93, "amr": 73.07}
    table = markdown_table([{"a": 1.0, "b": None}], [("a", "A"), ("b", "B")])
    assert table.splitlines()[2] == "| 1.00 | – |"


def test_config_errors_name_the_field(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('kind = "compare"\ndataset_dir = "x"\nepoch = 3\n')
    with pytest.raises(ConfigError, match=r"unknown option.*epoch"):
        load_experiment_config(bad)
    # a stage option outside its table: rejected by name, with the table it belongs in
    bad.write_text('kind = "compare"\ndataset_dir = "x"\nepochs = 3\n')
    with pytest.raises(ConfigError, match=r"\['epochs'\].*\[train\] epochs"):
        load_experiment_config(bad)
    bad.write_text('kind = "compare"\ndataset_dir = "x"\n[model]\nd_modell = 3\n')
    with pytest.raises(ConfigError, match=r"\['d_modell'\] in \[model\]"):
        load_experiment_config(bad)
    bad.write_text('kind = "compare"\ndataset_dir = "x"\n[model]\nd_model = 32\n')
    assert load_experiment_config(bad).model.d_model == 32
    bad.write_text('kind = "tables"\ndataset_dir = "x"\n')
    with pytest.raises(ConfigError, match="kind = 'tables'"):
        load_experiment_config(bad)
    with pytest.raises(ConfigError, match="matched"):
        ExperimentConfig(kind="compare").validate()
    with pytest.raises(ConfigError, match="lengths"):
        ExperimentConfig(kind="lengths", dataset_dir="d").validate()
    # the preset's seed goes to every stage with a seed
    cfg = ExperimentConfig(seed=7)
    assert cfg.dataset.seed == cfg.train.seed == 7


def test_ablation_experiment_end_to_end(inputs: Path, tmp_path: Path) -> None:
    cfg = inputs / "ablation.toml"  # relative paths are taken from the config's folder
    cfg.write_text('kind = "ablation"\ndataset_dir = "data"\n' + TINY)
    out = tmp_path / "out"
    r = CliRunner().invoke(app, ["experiments", str(cfg), "-o", str(out)])
    assert r.exit_code == 0, r.output
    res = json.loads((out / "results.json").read_text())
    labels = [row["label"] for row in res["rows"]]
    assert labels == [
        "LSTM-ED",
        "LSTM-ED+Filter",
        "Transformer",
        "STATVTPred-Filter",
        "STATVTPred",
    ]
    for row in res["rows"]:
        assert 0.0 <= row["amr"] <= 100.0 and 0.0 <= row["de"] <= 100.0
        assert row["split"] == "random" and row["epochs"] == 1
        # the seen / unseen-input parts recombine into the whole (an empty part is None)
        w = row["seen_input_pct"] / 100
        parts = [(w, row["amr_seen_input"]), (1 - w, row["amr_unseen_input"])]
        assert sum(f * a for f, a in parts if a is not None) == pytest.approx(row["amr"])
    # the Filter is decoding only: one training, two evaluations with the same training time
    assert res["rows"][0]["train_s"] == res["rows"][1]["train_s"]
    assert res["rows"][1]["connected_pct"] == 100.0
    md = (out / "results.md").read_text()
    assert "The paper's numbers" in md and "35.84" in md and "random" in md
    assert (out / "paper.csv").read_text().startswith("method,de,amr")
    assert (out / "results.csv").read_text().count("\n") == 6
    assert (out / "convergence.png").read_bytes().startswith(PNG)


def test_a_rerun_with_other_options_or_inputs_says_what_to_do(inputs: Path, tmp_path: Path) -> None:
    """The runs of an earlier experiment in the output directory are resumed only when they
    match; otherwise the error names the config's table and key (not a `train` flag) and the
    fix. A missing input is an error before the output directory is made."""
    cfg, out = inputs / "methods.toml", tmp_path / "out"
    head = 'kind = "methods"\nmodels = ["markov"]\nmatched = "m.parquet"\nnetwork = "data"\n'
    cfg.write_text(head + TINY)
    r = CliRunner().invoke(app, ["experiments", str(cfg), "-o", str(out)])
    assert r.exit_code == 0, r.output
    assert "markov epoch 1/1: val AMR" in r.output and "nan" not in r.output
    cfg.write_text(head + TINY.replace("epochs = 1", "epochs = 2"))
    r = CliRunner().invoke(app, ["experiments", str(cfg), "-o", str(out)])
    assert isinstance(r.exception, ConfigError), r.output
    msg = str(r.exception)
    assert "[train] epochs = 2 (the run's: 1)" in msg and "--epochs" not in msg
    assert f"delete {out / 'run_markov'} to train it again" in msg
    cfg.write_text(head.replace("m.parquet", "gone.parquet") + TINY)
    r = CliRunner().invoke(app, ["experiments", str(cfg), "-o", str(tmp_path / "new")])
    assert isinstance(r.exception, ConfigError) and "gone.parquet': no such file" in str(
        r.exception
    )
    assert not (tmp_path / "new").exists()
    # the config's inputs are inputs: no results or runs written into the network or a dataset
    cfg.write_text(head + TINY)
    for target in (inputs / "data", inputs / "m.parquet"):
        before = sorted(p.name for p in inputs.joinpath("data").iterdir())
        r = CliRunner().invoke(app, ["experiments", str(cfg), "-o", str(target)])
        assert r.exit_code != 0 and "of this command; choose another output path" in str(
            r.exception
        ), r.output
        assert sorted(p.name for p in inputs.joinpath("data").iterdir()) == before


def test_lengths_grid_cuts_windows_per_cell(inputs: Path, tmp_path: Path) -> None:
    cfg = tmp_path / "lengths.json"
    cfg.write_text(
        json.dumps(
            {
                "kind": "lengths",
                "matched": str(inputs / "m.parquet"),
                "network": str(inputs / "data"),
                "grid_l_in": [2, 3],
                "grid_l_out": [1],
                "dataset": {"split": "trip"},
                "model": {"d_model": 16, "n_heads": 2, "d_ff": 32},
                "train": {"epochs": 1, "threads": 1},
            }
        )
    )
    out = tmp_path / "out"
    r = CliRunner().invoke(app, ["experiments", str(cfg), "-o", str(out)])
    assert r.exit_code == 0, r.output
    res = json.loads((out / "results.json").read_text())
    assert [(row["l_in"], row["l_out"]) for row in res["rows"]] == [(2, 1), (3, 1)]
    assert res["split"] == "trip" and res["overlap_with_train_pct"] is not None
    assert (out / "lengths.png").read_bytes().startswith(PNG)
    assert "87.44" in (out / "results.md").read_text()  # the paper's Table VI beside ours


def test_dimension_sweep_reports_seconds_per_epoch(inputs: Path, tmp_path: Path) -> None:
    from roadpred.experiments import run_experiment

    cfg = ExperimentConfig(
        kind="dimension",
        dataset_dir=str(inputs / "data"),
        dims=[8, 16],
        model=ModelConfig(n_heads=2),
        train=TrainConfig(epochs=1, batch_size=32, threads=1, progress=False),
    )
    res = run_experiment(cfg, tmp_path, log=lambda s: None)
    assert [r["d_model"] for r in res["rows"]] == [8, 16]
    assert all(r["seconds_per_epoch"] > 0 and r["label"] == "STATVTPred" for r in res["rows"])
    assert (tmp_path / "dimension.png").read_bytes().startswith(PNG)
    assert "s / epoch" in (tmp_path / "results.md").read_text()


def test_example_configs_parse() -> None:
    from roadpred.experiments import KINDS

    folder = Path(__file__).resolve().parents[1] / "experiments"
    kinds = {load_experiment_config(p).kind for p in sorted(folder.glob("*.toml"))}
    assert kinds == set(KINDS)  # one example per experiment of the paper


def test_convergence_plot_has_whole_epochs(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """Two epochs were drawn on an axis of 1.0, 1.2, ... 2.0 (looked at on a 2-epoch run)."""
    from types import SimpleNamespace

    import numpy as np

    from roadpred import plots

    figs: list[object] = []
    monkeypatch.setattr(plots, "_save_fig", lambda fig, path: figs.append(fig))
    hist = [{"epoch": e, "val_amr": 30.0 + e, "loss": 5.0 - e} for e in (1, 2)]
    plots.plot_convergence([SimpleNamespace(model="lstm", history=hist)], tmp_path / "c.png")
    for ax in figs[0].axes:  # type: ignore[attr-defined]
        lo, hi = ax.get_xlim()
        ticks = [t for t in ax.get_xticks() if lo <= t <= hi]
        assert ticks and np.allclose(ticks, np.round(ticks)), ticks


def test_dimension_plot_labels_only_the_dimensions(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """The log axis drew its minor labels (2x10^1, 3x10^1, 6x10^1) over 16, 32, 64."""
    from roadpred import plots

    figs: list[object] = []
    monkeypatch.setattr(plots, "_save_fig", lambda fig, path: figs.append(fig))
    rows = [{"d_model": d, "amr": 20.0 + d / 8, "de": 80.0 - d / 8, "seconds_per_epoch": d / 30}
            for d in (16, 32, 64)]  # fmt: skip
    plots.plot_dimension(rows, tmp_path / "d.png")
    fig = figs[0]
    fig.canvas.draw()  # type: ignore[attr-defined]
    for ax in fig.axes:  # type: ignore[attr-defined]
        major = [t.get_text() for t in ax.get_xticklabels()]
        minor = [t.get_text() for t in ax.get_xticklabels(minor=True) if t.get_text()]
        assert major == ["16", "32", "64"] and minor == [], (major, minor)
