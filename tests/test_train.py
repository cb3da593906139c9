"""Training: overfitting a tiny dataset, resume equivalence, the Markov chain, the CLI."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from typer.testing import CliRunner

from roadpred._errors import ConfigError
from roadpred.cli import app
from roadpred.dataset import DatasetConfig, dataset_build
from roadpred.evaluate import EvalConfig, evaluate_run
from roadpred.models.base import ModelConfig, SegmentGraph, build_model
from roadpred.models.markov import MarkovChain
from roadpred.train import TrainConfig, lr_lambda, train
from synth import FakeNetwork, grid_network, random_walks, write_matched

TINY = ModelConfig(d_model=32, n_heads=4, n_layers=1, d_ff=64, dropout=0.0)


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("ds")
    net = grid_network(6, 6)
    m = write_matched(random_walks(net, n_trips=12, length=14, seed=0), d / "m.parquet")
    ds = dataset_build(m, net, out_dir=d / "data", config=DatasetConfig(l_in=5, l_out=3))
    # precondition of the overfitting test: no input window has two different continuations
    src, tgt = ds.part("train")
    seen: dict[bytes, bytes] = {}
    for a, b in zip(src, tgt, strict=True):
        assert seen.setdefault(a.tobytes(), b.tobytes()) == b.tobytes()
    return d / "data"


def _cfg(**kw: object) -> TrainConfig:
    base = dict(progress=False, threads=1, batch_size=16, eval_batch_size=64, patience=0)
    base.update(kw)
    return TrainConfig(**base)  # type: ignore[arg-type]


@pytest.mark.parametrize("model", ["lstm", "transformer"])
def test_tiny_model_overfits_tiny_dataset(data: Path, tmp_path: Path, model: str) -> None:
    res = train(
        data,
        out_dir=tmp_path / "run",
        config=_cfg(epochs=60, lr=1e-2, schedule="constant", warmup_steps=0),
        model_config=dataclasses.replace(TINY, kind=model),
    )
    losses = [h["loss"] for h in res.history]
    assert losses[-1] < 0.1 * losses[0]
    out = evaluate_run(tmp_path / "run", config=EvalConfig(split="train", checkpoint="last"))
    assert out["amr"] == 100.0 and out["de"] == 0.0
    assert out["model"] == model and out["split"] == "train"
    for name in ("log.csv", "log.json", "config.json", "last.pt", "best.pt", "eval_train.json"):
        assert (tmp_path / "run" / name).exists()


def test_restricted_loss_trains_too(data: Path, tmp_path: Path) -> None:
    res = train(
        data,
        out_dir=tmp_path / "run",
        config=_cfg(epochs=30, lr=1e-2, loss="restricted", filter=True),
        model_config=dataclasses.replace(TINY, kind="lstm"),
    )
    assert res.history[-1]["loss"] < 0.5 * res.history[0]["loss"]
    assert all(h["loss_skipped_positions"] == 0 for h in res.history)
    out = evaluate_run(tmp_path / "run", config=EvalConfig(split="train", checkpoint="last"))
    assert out["filter"] is True and out["connected_pct"] == 100.0 and out["amr"] > 90.0


def test_evaluate_in_two_processes_gives_the_metrics_of_one(data: Path, tmp_path: Path) -> None:
    train(
        data,
        out_dir=tmp_path / "run",
        config=_cfg(epochs=2, filter=True),
        model_config=dataclasses.replace(TINY, kind="transformer"),
    )
    got = {}
    for workers in (1, 2):
        # one process of one torch thread, two of one thread each
        cfg = EvalConfig(split="train", beam=2, batch_size=5, workers=workers, threads=workers)
        got[workers] = evaluate_run(tmp_path / "run", config=cfg)
        got[workers].pop("decode_seconds")
    assert got[2] == got[1] and got[1]["n_windows"] > 2 * 5  # several batches


class _Killed(Exception):
    pass


def test_resume_equals_uninterrupted(data: Path, tmp_path: Path) -> None:
    cfg = _cfg(epochs=4, lr=3e-3)
    mcfg = ModelConfig(d_model=16, n_heads=2, n_layers=1, d_ff=32, dropout=0.1)  # dropout: RNG
    full = train(data, out_dir=tmp_path / "a", config=cfg, model_config=mcfg)

    def kill(epoch: int, row: dict[str, object]) -> None:
        if epoch == 2:
            raise _Killed

    with pytest.raises(_Killed):
        train(data, out_dir=tmp_path / "b", config=cfg, model_config=mcfg, on_epoch_end=kill)
    with pytest.raises(ConfigError, match="--resume"):
        train(data, out_dir=tmp_path / "b", config=cfg, model_config=mcfg)
    resumed = train(data, out_dir=tmp_path / "b", config=cfg, model_config=mcfg, resume=True)

    def strip(h: list[dict[str, object]]) -> list[dict[str, object]]:
        keep = ("epoch", "loss", "val_amr", "val_de", "lr")
        return [{k: r[k] for k in keep} for r in h]

    assert strip(resumed.history) == strip(full.history)
    a = torch.load(tmp_path / "a" / "last.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "b" / "last.pt", weights_only=True)["model"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    other = ModelConfig(d_model=16, n_heads=2, n_layers=1, d_ff=32, dropout=0.2)
    with pytest.raises(ConfigError, match=r"cannot resume .*--dropout 0\.2 \(the run's: 0\.1\)"):
        train(data, out_dir=tmp_path / "b", config=cfg, model_config=other, resume=True)
    more = dataclasses.replace(cfg, epochs=6)  # audit8: the whole dicts, no option named
    with pytest.raises(ConfigError, match=r"cannot resume .*: --epochs 6 \(the run's: 4\); "):
        train(data, out_dir=tmp_path / "b", config=more, model_config=mcfg, resume=True)


def test_markov_counts_and_backoff() -> None:
    g = SegmentGraph.from_csr([0, 2, 3, 4, 5], [1, 2, 3, 3, 0])  # 0->1,2; 1->3; 2->3; 3->0
    cfg = ModelConfig(kind="markov", n_segments=4, l_in=2, l_out=1, markov_order=2)
    m = build_model(cfg, g)
    assert isinstance(m, MarkovChain)
    # 3 0 -> 1 twice, 3 0 -> 2 once; 1 3 -> 0
    src = np.array([[3, 0], [3, 0], [3, 0], [1, 3]])
    tgt = np.array([[1], [1], [2], [0]])
    m.fit(src, tgt)
    logp = m.decode_step(None, torch.tensor([[3, 0], [2, 0]]), torch.zeros(2, 0, dtype=torch.long))
    p = logp.exp()
    assert p[0, 1] == pytest.approx(2 / 3) and p[0, 2] == pytest.approx(1 / 3)
    # context (2, 0) unseen at order 2: backs off to order 1 (after 0: 1 twice, 2 once)
    assert p[1, 1] == pytest.approx(2 / 3)
    assert int(p[1].argmax()) == 1
    # the counts survive a state_dict round trip
    m2 = build_model(cfg, g)
    m2.load_state_dict(m.state_dict())
    assert torch.equal(
        m2.decode_step(None, torch.tensor([[3, 0]]), torch.zeros(1, 0).long()), logp[:1]
    )


def test_evaluate_breaks_down_by_seen_input_and_writes_predictions(tmp_path: Path) -> None:
    import pyarrow.parquet as pq

    from roadpred.dataset import dataset_load

    # every walk driven twice (as taxis repeat routes), so test inputs recur in training
    net = grid_network(5, 5)
    walks = random_walks(net, n_trips=8, length=12, seed=3)
    again = walks.assign(trip_id=walks.trip_id + "b")
    m = write_matched(pd.concat([walks, again]), tmp_path / "m.parquet")
    data = tmp_path / "data"
    dataset_build(m, net, out_dir=data, config=DatasetConfig(l_in=4, l_out=2))
    n_train = 60
    train(
        data,
        out_dir=tmp_path / "mk",
        config=_cfg(filter=True, max_train_windows=n_train),
        model_config=ModelConfig(kind="markov"),
    )
    preds = tmp_path / "out" / "pred.parquet"
    out = evaluate_run(tmp_path / "mk", config=EvalConfig(split="test", predictions=str(preds)))
    ds = dataset_load(data)
    src, tgt = ds.part("test")
    # reference: the inputs among the first n_train training windows only (what the model saw)
    trained = {r.tobytes() for r in ds.part("train")[0][:n_train]}
    seen_ref = np.array([r.tobytes() in trained for r in src])
    assert 0 < seen_ref.sum() < len(src)  # both parts present, so the check below means something
    b = out["by_context"]
    assert (
        b["seen"]["n_windows"] == seen_ref.sum() and b["unseen"]["n_windows"] == (~seen_ref).sum()
    )
    t = pq.read_table(preds).to_pydict()
    assert t["window"] == list(range(len(src)))
    assert t["input_seen_in_training"] == seen_ref.tolist()
    eid = ds.graph.edge_id
    assert t["input"] == eid[src].tolist() and t["truth"] == eid[tgt].tolist()
    pred_ids = np.array(t["prediction"])
    truth_ids = eid[tgt]
    assert 100 * (pred_ids == truth_ids).mean() == pytest.approx(out["amr"])
    hit = (pred_ids == truth_ids).mean(axis=1)
    assert 100 * hit[seen_ref].mean() == pytest.approx(b["seen"]["amr"])
    assert 100 * hit[~seen_ref].mean() == pytest.approx(b["unseen"]["amr"])
    # unseen inputs next to a training window (one segment earlier or later along the path)
    tr_src, tr_tgt = (a[:n_train] for a in ds.part("train"))
    tr_in = {tuple(r) for r in tr_src.tolist()}
    tr_shifted = {
        tuple(a[1:] + b[:1]) for a, b in zip(tr_src.tolist(), tr_tgt.tolist(), strict=True)
    }
    adj_ref = np.array(
        [
            tuple(a[1:] + b[:1]) in tr_in or tuple(a) in tr_shifted
            for a, b in zip(src.tolist(), tgt.tolist(), strict=True)
        ]
    )
    for part, m in (
        ("unseen_adjacent", ~seen_ref & adj_ref),
        ("unseen_novel", ~seen_ref & ~adj_ref),
    ):
        assert b[part]["n_windows"] == m.sum()
        if m.any():
            assert 100 * hit[m].mean() == pytest.approx(b[part]["amr"])
    assert b["unseen_adjacent"]["n_windows"] > 0
    assert t["adjacent_to_training"] == adj_ref.tolist()
    # on its own training windows every input is seen
    own = evaluate_run(tmp_path / "mk", config=EvalConfig(split="train", max_windows=n_train))
    assert own["by_context"]["seen"]["share_pct"] == 100.0
    assert own["by_context"]["unseen"] == {
        "n_windows": 0,
        "share_pct": 0.0,
        "amr": None,
        "de": None,
    }


def test_markov_run_and_registry_errors(data: Path, tmp_path: Path) -> None:
    res = train(
        data,
        out_dir=tmp_path / "mk",
        config=_cfg(filter=True),
        model_config=ModelConfig(kind="markov"),
    )
    assert len(res.history) == 1
    out = evaluate_run(tmp_path / "mk", config=EvalConfig(beam=2))
    assert out["connected_pct"] == 100.0 and 0.0 <= out["amr"] <= 100.0
    with pytest.raises(ConfigError, match=r"kind = 'nope' is invalid: must be one of \['lstm'"):
        build_model(
            ModelConfig(kind="nope", n_segments=4, l_in=2, l_out=1),
            SegmentGraph.from_csr([0] * 5, []),
        )


def test_lr_schedule_shapes() -> None:
    kw = dict(total_steps=100, warmup=10)
    assert lr_lambda(0, schedule="cosine", **kw) == pytest.approx(0.1)
    assert lr_lambda(9, schedule="cosine", **kw) == pytest.approx(1.0)
    assert lr_lambda(99, schedule="cosine", **kw) == pytest.approx(0.0, abs=1e-9)
    assert lr_lambda(39, schedule="inverse_sqrt", **kw) == pytest.approx(0.5)
    assert lr_lambda(50, schedule="constant", **kw) == 1.0


def test_model_shapes_and_repr(grid: FakeNetwork) -> None:
    g = SegmentGraph.from_network(grid)
    cfg = ModelConfig(n_segments=g.n_segments, l_in=5, l_out=3, d_model=16, n_heads=2, d_ff=32)
    src = torch.randint(0, g.n_segments, (7, 5))
    tgt = torch.randint(0, g.n_segments, (7, 3))
    for name in ("lstm", "transformer"):
        m = build_model(dataclasses.replace(cfg, kind=name), g)
        assert m(src, tgt).shape == (7, 3, 16)
        mem = m.encode(src)  # type: ignore[operator]
        assert m.decode_step(mem, src, tgt[:, :2]).shape == (7, g.n_segments)  # type: ignore[operator]
        assert "d_model=16" in repr(m)


def test_cli_dataset_train_evaluate(tmp_path: Path, grid: FakeNetwork) -> None:
    m = write_matched(random_walks(grid, n_trips=10, length=12, seed=2), tmp_path / "m.parquet")
    data = tmp_path / "data"
    # a dataset directory doubles as the network argument (its graph.npz)
    dataset_build(m, grid, out_dir=tmp_path / "net", config=DatasetConfig(l_in=3, l_out=2))
    runner = CliRunner()
    r = runner.invoke(
        app,
        [
            "dataset",
            "build",
            str(m),
            "--network",
            str(tmp_path / "net"),
            "-o",
            str(data),
            "--l-in",
            "3",
            "--l-out",
            "2",
            "--split",
            "trip",
            "--json",
        ],
    )
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["config"]["split"] == "trip"
    r = runner.invoke(
        app,
        [
            "train",
            str(data),
            "--model",
            "lstm",
            "--filter",
            "-o",
            str(tmp_path / "run"),
            "--epochs",
            "2",
            "--d-model",
            "16",
            "--n-heads",
            "2",
            "--threads",
            "1",
            "--no-progress",
        ],
    )
    assert r.exit_code == 0, r.output
    r = runner.invoke(
        app, ["evaluate", str(tmp_path / "run"), "--split", "test", "--json", "--beam", "2"]
    )
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout)
    assert res["model"] == "lstm" and res["filter"] is True and res["split"] == "test"
    assert res["split_kind"] == "trip" and res["beam"] == 2 and "amr" in res and "de" in res
