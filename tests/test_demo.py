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
@pytest.mark.timeout(240)
def test_demo_quick_end_to_end(tmp_path: Path) -> None:
    out = tmp_path / "demo"

    def demo(out: Path) -> dict[str, Any]:
        r = subprocess.run(
            [sys.executable, "-m", "roadpred", "demo", "--quick", "--out", str(out), "--seed", "1"],
            capture_output=True,
            text=True,
            timeout=110,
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
    report = (out / "report.md").read_text()
    for name in LABELS:
        assert f"| {name} |" in report
    assert "trip split" in report and "route precision" in report
    assert f"occurs in training **{seen.pop():.1f} %**" in report
    assert "| AMR % input seen | AMR % input unseen |" in report
