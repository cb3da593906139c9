"""roadpred demo end to end through the CLI (a reduced run: --quick)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from roadpred.demo import DemoConfig

LABELS = [
    "Markov chain",
    "LSTM-ED",
    "LSTM-ED+Filter",
    "Transformer",
    "Transformer+Filter",
    "STATVTPred-Filter",
    "STATVTPred",
    "Successor",
]


def test_quick_config_is_small() -> None:
    q = DemoConfig(quick=True, seed=3).resolved()
    assert q.train.epochs == 1 and q.sim.vehicles < DemoConfig().sim.vehicles
    assert q.seed == q.sim.seed == q.dataset.seed == q.train.seed == 3
    assert q.match.threads == q.train.threads == 1
    assert DemoConfig().resolved() == DemoConfig()


def test_demo_options_keep_their_short_names() -> None:
    from typer.testing import CliRunner

    from roadpred.cli import app

    r = CliRunner().invoke(app, ["demo", "--help"], env={"COLUMNS": "200"})
    assert r.exit_code == 0, r.output
    for name in ("--epochs", "--train-epochs", "--d-model", "--vehicles", "--radius-m", "--seed"):
        assert name in r.output, name
    assert "--model-kind" not in r.output  # the demo trains every model itself


@pytest.mark.slow
@pytest.mark.timeout(420)  # two quick runs of 8 models: ~40 s each idle, 100+ s on shared cores
def test_demo_quick_end_to_end(tmp_path: Path) -> None:
    out = tmp_path / "demo"

    def demo(out: Path) -> dict[str, Any]:
        r = subprocess.run(
            [sys.executable, "-m", "roadpred", "demo", "--quick", "--out", str(out), "--seed", "1"],
            capture_output=True,
            text=True,
            timeout=200,
        )
        assert r.returncode == 0, r.stderr[-3000:]
        return dict(json.loads((out / "metrics.json").read_text()))

    metrics = demo(out)
    again = demo(tmp_path / "again")  # deterministic with a seed
    for name, m in metrics["models"].items():
        assert (m["amr"], m["de"]) == (again["models"][name]["amr"], again["models"][name]["de"])
    assert list(metrics["models"]) == LABELS
    for name, m in metrics["models"].items():
        for key in ("amr", "de"):
            assert math.isfinite(m[key]) and 0.0 <= m[key] <= 100.0, (name, key, m[key])
        assert m["split"] == "trip" and m["epochs"] == 1 and m["train_s"] >= 0
        # every row splits the test windows by whether their input occurs in training
        assert 0.0 < m["seen_input_pct"] < 100.0
        for key in ("amr_seen_input", "amr_unseen_input"):
            assert 0.0 <= m[key] <= 100.0, (name, key, m[key])
    seen = {m["seen_input_pct"] for m in metrics["models"].values()}
    assert len(seen) == 1  # one test set for all
    # the successor model scores only successors: connected by construction
    assert metrics["models"]["Successor"]["connected_pct"] == 100.0
    # the Filter only removes disconnected predictions
    assert metrics["models"]["STATVTPred"]["connected_pct"] == 100.0
    match = metrics["matching"]
    assert 50.0 < match["route_precision_pct"]["overall"] <= 100.0
    assert 50.0 < match["route_recall_pct"]["overall"] <= 100.0
    for png in ("convergence.png", "predictions.png"):
        data = (out / png).read_bytes()
        assert data.startswith(b"\x89PNG\r\n\x1a\n") and len(data) > 5000, png
        import matplotlib.image

        assert matplotlib.image.imread(out / png).ndim == 3
    models = metrics["models"]
    best = max(models, key=lambda k: models[k]["amr"])  # the first of equals, as the report's
    assert metrics["prediction_map"]["model"] == best
    report = (out / "report.md").read_text()
    assert f"Predictions on the map: {best}, the best test AMR" in report
    for name in LABELS:
        assert f"| {name} |" in report
    assert "trip split" in report and "route precision" in report
    assert f"occurs in training **{seen.pop():.1f} %**" in report
    assert "| AMR % input seen | AMR % input unseen |" in report


def test_prediction_map_draws_the_best_model_by_amr(tmp_path: Path, monkeypatch: Any) -> None:
    """The map shows the run and Filter setting of the best test AMR, and says which."""
    import numpy as np

    import roadpred.plots
    from roadpred.dataset import DatasetConfig, dataset_build, dataset_load
    from roadpred.demo import _prediction_map, best_by_amr
    from roadpred.experiments import ModelRun
    from roadpred.models.config import ModelConfig
    from roadpred.train import TrainConfig, train
    from synth import random_walks, write_matched
    from test_successor import _planar_grid

    net = _planar_grid()
    m = write_matched(random_walks(net, n_trips=30, length=14, seed=0), tmp_path / "m.parquet")
    dataset_build(m, net, out_dir=tmp_path / "data", config=DatasetConfig(l_in=5, l_out=3))
    ds = dataset_load(tmp_path / "data")
    for order in (1, 2):
        train(
            tmp_path / "data", out_dir=tmp_path / f"mc{order}", config=TrainConfig(progress=False),
            model_config=ModelConfig(kind="markov", markov_order=order),
        )  # fmt: skip

    def run(order: int, *results: tuple[str, float, bool]) -> ModelRun:
        res = [{"label": lb, "amr": a, "filter": f} for lb, a, f in results]
        return ModelRun("markov", tmp_path / f"mc{order}", [], res, 0.0, 1, 1)

    runs = [
        run(1, ("first", 40.0, False), ("first+Filter", 55.0, True)),
        run(2, ("second", 55.0, False), ("second+Filter", 60.0, True)),
        run(1, ("third", 60.0, False)),  # equal to the best: the first of equals wins
    ]
    best, res = best_by_amr(runs)
    assert best is runs[1] and res["label"] == "second+Filter"
    drawn: dict[str, Any] = {}

    def plot(net: Any, src: Any, tgt: Any, pred: Any, path: Path, *, title: str) -> None:
        drawn.update(pred=pred, title=title, path=path)

    monkeypatch.setattr(roadpred.plots, "plot_predictions", plot)
    info = _prediction_map(net, runs, ds, DemoConfig(map_trips=3), tmp_path)  # type: ignore[arg-type]
    assert info["model"] == "second+Filter" and info["amr"] == 60.0
    assert drawn["title"].startswith("second+Filter (the best test AMR, 60.00 %)")
    assert "STATVTPred" not in drawn["title"]
    from roadpred.decode import predict
    from roadpred.nn.filter import SuccessorFilter
    from roadpred.train import load_run

    src, _ = ds.part("test")
    want, _ = predict(
        load_run(tmp_path / "mc2").model, src[info["windows"]], l_out=3,
        filt=SuccessorFilter(ds.graph),
    )  # fmt: skip
    np.testing.assert_array_equal(drawn["pred"], want)  # the best run, decoded with its Filter
