"""torchrun with 2 CPU processes (gloo) against one process on a tiny dataset.

Tolerance: the two runs see the same global batches (DistributedSampler's shares of the
single-process permutation) and, with dropout 0 and a training set that divides by 2, differ
only in the floating-point order of the gradient average (measured: losses equal to ~1e-8
relative, the same validation AMR / DE). The test allows the loss 1e-4 relative and the
validation AMR / DE one validation window's share, for platforms whose rounding differs
more; it is not exact because gloo's all-reduce adds the two ranks' mean gradients, which
rounds differently from one mean over the whole batch.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from roadpred.dataset import DatasetConfig, dataset_build, dataset_load
from roadpred.models.config import ModelConfig
from roadpred.train import TrainConfig, train
from synth import grid_network, random_walks, write_matched

TINY = dict(kind="transformer", d_model=16, n_heads=2, n_layers=1, d_ff=32, dropout=0.0)
OPTS = dict(epochs=3, batch_size=16, lr=1e-2, seed=0, patience=0, threads=1)


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("ddp")
    net = grid_network(6, 6)
    m = write_matched(random_walks(net, n_trips=30, length=16, seed=1), d / "m.parquet")
    dataset_build(m, net, out_dir=d / "data", config=DatasetConfig(l_in=5, l_out=3, seed=1))
    return d / "data"


def _torchrun(*args: str, nproc: int = 2) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone"]
    cmd += ["--nproc-per-node", str(nproc), *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)


def _cli_opts(**kw: object) -> list[str]:
    out = ["--device", "cpu"]
    for k, v in {**OPTS, **TINY, **kw}.items():
        out += [f"--{k.replace('_', '-')}", str(v)]
    return out


def test_two_processes_match_one(data: Path, tmp_path: Path) -> None:
    sizes = dataset_load(data).sizes()
    cap = sizes["train"] - sizes["train"] % 2  # divisible by 2: no padded windows
    tol = 100.0 / sizes["val"]  # one validation window
    one = train(
        data,
        out_dir=tmp_path / "one",
        config=TrainConfig(device="cpu", max_train_windows=cap, **OPTS),  # type: ignore[arg-type]
        model_config=ModelConfig(**TINY),  # type: ignore[arg-type]
    )
    r = _torchrun(
        "-m", "roadpred", "train", str(data), "-o", str(tmp_path / "two"),
        *_cli_opts(max_train_windows=cap),
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    two = json.loads((tmp_path / "two" / "log.json").read_text())
    assert len(two) == len(one.history) == OPTS["epochs"]
    for a, b in zip(one.history, two, strict=True):
        assert abs(a["val_amr"] - b["val_amr"]) <= tol
        assert abs(a["val_de"] - b["val_de"]) <= tol
        assert b["loss"] == pytest.approx(a["loss"], rel=1e-4)
    assert one.history[-1]["val_amr"] > 5.0  # above chance: something worth comparing
    # rank 0 alone wrote the run: one log line per epoch, one checkpoint pair
    assert r.stdout.count("epoch 1:") == 1
    assert {p.name for p in (tmp_path / "two").iterdir()} >= {"last.pt", "best.pt", "log.json"}


@pytest.mark.slow
def test_resume_under_ddp_equals_uninterrupted(data: Path, tmp_path: Path) -> None:
    opts = _cli_opts(dropout=0.1)  # dropout: every rank's RNG must come back
    full = _torchrun("-m", "roadpred", "train", str(data), "-o", str(tmp_path / "a"), *opts)
    assert full.returncode == 0, full.stderr[-3000:]
    killer = tmp_path / "kill.py"
    killer.write_text(
        "import sys\n"
        "from roadpred import cli\n"
        "import roadpred.train as t\n"
        "orig = t.train\n"
        "def stop(epoch, row):\n"
        "    if epoch == 2:\n"
        "        raise SystemExit(3)\n"
        "t.train = lambda *a, **k: orig(*a, **{**k, 'on_epoch_end': stop})\n"
        "sys.argv = ['roadpred', *sys.argv[1:]]\n"
        "cli.main()\n"
    )
    cut = _torchrun(str(killer), "train", str(data), "-o", str(tmp_path / "b"), *opts)
    assert cut.returncode != 0
    assert len(json.loads((tmp_path / "b" / "log.json").read_text())) == 2
    res = _torchrun(
        "-m", "roadpred", "train", str(data), "-o", str(tmp_path / "b"), "--resume", *opts
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]

    def strip(path: Path) -> list[dict[str, object]]:
        rows = json.loads((path / "log.json").read_text())
        return [{k: r[k] for k in ("epoch", "loss", "val_amr", "val_de", "lr")} for r in rows]

    assert strip(tmp_path / "b") == strip(tmp_path / "a")
