"""The successor model's small-request path (issue 12, `roadpred.models.successor_small`): a
search of at most `SMALL_MAX_WINDOWS` windows, per path in plain Python with the counts and the
road / Fourier columns cached, answers what the batch search answers."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from roadpred.candidates import SMALL_MAX_WINDOWS
from roadpred.features import NgramCounts
from roadpred.models.base import ModelConfig, build_model
from roadpred.models.successor import Side
from roadpred.models.successor_small import (
    ContextRows,
    CountColumns,
    MergedCounts,
    SegmentColumns,
    caches,
    context_rows,
)
from synth import random_walks
from test_decode import _graph, _src, _walks
from test_successor import _planar_grid, fit_on_grid

#: the groups of the served Beijing run (docs/benchmarks.md), and every group the features of a
#: model without fixes can have (``smooth`` shares the counts' lookups: not cached)
RUN_GROUPS = "counts,geom,road,fourier,context"
ALL_GROUPS = "counts,geom,road,fourier,context,id,vehicle,time,smooth,gru,ahead"


def _fit_on_random_graph(seed: int) -> tuple[Any, np.ndarray, Side]:
    """The same on a random graph with dead ends and no geometry (the run's groups), windows
    from walks and random ones (some ending at a dead end)."""
    g = _graph(60, seed=seed)
    cfg = ModelConfig(
        kind="successor", succ_groups=RUN_GROUPS, succ_epochs=1, succ_batch=64, succ_beam=8,
    ).resolved(n_segments=g.n_segments, l_in=5, l_out=4)  # fmt: skip
    model: Any = build_model(cfg, g)
    train = _walks(g, 400, 9, seed=seed + 1)
    model.fit(train[:, :5], train[:, 5:])
    src = np.concatenate([_walks(g, 25, 5, seed=seed + 2), _src(g, 15).numpy()])
    return model, src, Side.unknown(len(src))


def _same(got: Any, want: Any) -> None:
    """Two searches agree: the same paths and top-k of step 1, the same finite beams, and the
    log-probabilities to 1e-6 (the batch's MLP runs over other rows: float32 rounding)."""
    np.testing.assert_array_equal(got.pred, want.pred)
    np.testing.assert_array_equal(got.topk_first, want.topk_first)
    np.testing.assert_allclose(got.score, want.score, rtol=0, atol=1e-6)
    fin = np.isfinite(want.beam_score)
    np.testing.assert_array_equal(np.isfinite(got.beam_score), fin)
    np.testing.assert_array_equal(got.beams[fin], want.beams[fin])
    np.testing.assert_allclose(got.beam_score[fin], want.beam_score[fin], rtol=0, atol=1e-6)


def _searched_in_pieces(model: Any, src: np.ndarray, side: Side, n: int, **kw: Any) -> Any:
    parts = []
    for i in range(0, len(src), n):
        w = np.arange(i, min(i + n, len(src)))
        s = side.take(w)
        out = model.predict_fast_search(src[w], vehicle=s.vehicle, time=s.time, **kw)
        parts.append(vars(out).values())
    return type(out)(*(np.concatenate(x) for x in zip(*parts, strict=True)))


@pytest.fixture(scope="module", params=[RUN_GROUPS, ALL_GROUPS])
def grid_model(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Any:
    return fit_on_grid(tmp_path_factory.mktemp("small"), request.param)


@pytest.mark.parametrize("decoder", ["greedy", "beam", "mbr"])
def test_small_requests_search_as_the_batch(grid_model: Any, decoder: str) -> None:
    """Every held-out window, one request at a time and `SMALL_MAX_WINDOWS` at a time, caches
    cold then warm, gets the batch search's top-1, top-k of step 1 and width-3 beams carried
    along (the service's one search), with the run's groups and with every group."""
    model, src, side = grid_model
    # the run's groups: the rows per context; every group: the counts columns per context
    rows = context_rows(model)
    assert (rows is not None) == (model.groups == tuple(RUN_GROUPS.split(",")))
    counts: Any = rows if rows is not None else caches(model)[0]
    model.clear_context_cache()  # cold
    assert len(counts) == 0
    seen = counts.hits + counts.misses
    kw = {"l_out": 4, "decoder": decoder, "top_k": 3, "beams": 3}
    assert len(src) > SMALL_MAX_WINDOWS
    want = model.predict_fast_search(src, vehicle=side.vehicle, time=side.time, **kw)
    assert counts.hits + counts.misses == seen  # the batch search does not touch the cache
    hits, misses = counts.hits, counts.misses
    for n in (1, SMALL_MAX_WINDOWS):  # cold, then warm
        _same(_searched_in_pieces(model, src, side, n, **kw), want)
    assert (rows if rows is not None else caches(model)[0]) is counts
    if "smooth" in model.groups:  # its lookups are shared with counts: never cached
        assert len(counts) == 0 and counts.hits + counts.misses == seen
    else:
        assert counts.hits > hits and counts.misses - misses == len(counts) > 0


@pytest.mark.parametrize("seed", [3, 7])
@pytest.mark.parametrize("decoder", ["greedy", "mbr"])
def test_small_requests_on_random_graphs_with_dead_ends(seed: int, decoder: str) -> None:
    model, src, side = _fit_on_random_graph(seed)
    kw = {"l_out": 4, "decoder": decoder, "top_k": 3, "beams": 3}
    want = model.predict_fast_search(src, **kw)
    for n in (1, SMALL_MAX_WINDOWS):  # cold, then warm
        _same(_searched_in_pieces(model, src, side, n, **kw), want)


def test_a_group_the_small_path_was_not_tested_with_takes_the_batch_path(
    grid_model: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`speed`, or a group added later: one window is searched by the batch path (its caches
    untouched), with the batch's answer."""
    from roadpred.models import successor_small

    model, src, side = grid_model
    kw = {"l_out": 4, "top_k": 3, "beams": 3}
    counts, _ = caches(model)
    seen = counts.hits + counts.misses
    monkeypatch.setattr(model, "groups", (*model.groups, "a-new-group"))
    assert not successor_small.serves(model)
    batch: list[Any] = []
    monkeypatch.setattr(
        successor_small, "SmallStep", lambda *a: batch.append(a) or pytest.fail("small path")
    )
    got = model.predict_fast_search(src[:1], vehicle=side.vehicle[:1], time=side.time[:1], **kw)
    assert counts.hits + counts.misses == seen and not batch
    monkeypatch.undo()
    assert successor_small.serves(model)
    want = model.predict_fast_search(src[:1], vehicle=side.vehicle[:1], time=side.time[:1], **kw)
    _same(got, want)


def test_cached_columns_are_the_features_columns(grid_model: Any) -> None:
    """`features` with the caches gives bit-identical features to `features` without, after
    the input and after one to four predicted segments, for the paths of a search."""
    model, src, side = grid_model
    model.clear_context_cache()
    counts, segments = caches(model)
    rng = np.random.default_rng(0)
    for t in range(5):
        seq = np.concatenate([src, src[rng.permutation(len(src)), :t]], axis=1)
        for rows in (np.arange(len(seq)), np.arange(3), np.array([0, 0, 5])):
            s = side.take(rows % len(src))
            want = model.features(seq[rows], model.counts, s)
            got = model.features(
                seq[rows], model.counts, s, count_cache=counts, segment_cache=segments
            )
            for name in ("cand", "row", "col", "feats", "ctx", "path"):
                np.testing.assert_array_equal(getattr(got, name), getattr(want, name), name)


def test_context_rows_are_the_features(grid_model: Any) -> None:
    """`ContextRows` (rows kept per context, the per-path columns computed per path) gives
    bit-identical features to `features`, after the input and after one to four predicted
    segments, cold and warm, also for paths that share their context but not their beginning
    (so a column that depends on more than the context, kept per context, would differ); a
    model with a group it does not serve has none, and making one says which group."""
    model, src, side = grid_model
    rows = context_rows(model)
    if rows is None:
        assert not set(model.groups) <= {"counts", "geom", "road", "fourier", "context"}
        with pytest.raises(ValueError, match="gru"):
            ContextRows(model, *caches(model))
        return
    assert context_rows(model) is rows
    model.clear_context_cache()
    assert len(rows) == 0
    hits, misses = rows.hits, rows.misses
    rng = np.random.default_rng(0)
    for t in range(5):
        seq = np.concatenate([src, src[rng.permutation(len(src)), :t]], axis=1)
        # the same last `span` segments after another beginning: only the per-path columns differ
        other = seq.copy()
        other[:, : max(seq.shape[1] - rows.span, 0)] = seq[::-1, : max(seq.shape[1] - rows.span, 0)]
        both = np.concatenate([seq, other])
        for pick in (
            np.arange(len(both)),
            np.arange(3),
            np.array([0, 0, 5]),
            np.array([1, len(seq) - 2]),
        ):
            for _ in range(2):  # cold, then warm
                got = rows(both[pick])
                want = model.features(both[pick], model.counts, side.take(pick % len(src)))
                for name in ("cand", "row", "col", "feats", "ctx", "path"):
                    a, b = getattr(got, name), getattr(want, name)
                    assert a.dtype == b.dtype and a.shape == b.shape, name
                    np.testing.assert_array_equal(a, b, name)
    assert rows.hits > hits and rows.misses - misses == len(rows) > 0
    with pytest.raises(ValueError, match="at least one path"):
        rows(src[:0])
    small = ContextRows(model, *caches(model), limit=2)
    small(src[:2])
    assert len(small) == 2
    small(src[2:3])
    assert len(small) == 1  # full before the call: started again empty


def test_merged_counts_look_up_what_lookup_flat_does(grid_model: Any) -> None:
    """`MergedCounts` (all tables in one sorted array, all patterns hashed at once) gives the
    values of `NgramCounts.lookup_flat`, also for paths shorter than the longest pattern, and
    when a key of one table equals a key of another (the query's table answers)."""
    model, src, _ = grid_model
    merged = MergedCounts(model.counts)
    rng = np.random.default_rng(1)
    for t in range(5):
        seq = np.concatenate([src, src[rng.permutation(len(src)), :t]], axis=1)
        for s in (seq, seq[:3], seq[:, -5:], seq[:, -1:]):
            prev = s[:, -1]
            cand = model._cand[prev, : max(int(model._deg[prev].max()), 1)]
            row, col = np.nonzero(cand >= 0)
            want = model.counts.lookup_flat(s, row, cand[row, col])
            got = merged.lookup(s, row, cand[row, col])
            for a, b in zip(got, want, strict=True):
                np.testing.assert_array_equal(a, b)
            assert s.shape[1] < 8 or (want[0] > 0).any()
    # table 1 given a key of table 2 (with another count), before it in the merged array
    c = NgramCounts.from_windows(np.array([[1, 2, 3, 4], [2, 3, 4, 5]]), 10, 2)
    path = np.array([[1, 2, 3]])
    h2 = c.ctx_hash(2, path[:, -2:])[0]
    assert h2 in set(c.ctx_keys[2].tolist())
    keys = np.concatenate([c.ctx_keys[1], [h2]])
    order = np.argsort(keys)
    c.ctx_keys[1] = keys[order]
    c.ctx_counts[1] = np.concatenate([c.ctx_counts[1], [99.0]])[order]
    c.ctx_types[1] = np.concatenate([c.ctx_types[1], [1.0]])[order]
    row, cand = np.zeros(1, np.int64), np.array([4])
    want = c.lookup_flat(path, row, cand)
    got = MergedCounts(c).lookup(path, row, cand)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a, b)
    assert want[1][1, 0] == 2.0  # table 2's count of (2, 3), not table 1's 99
    with pytest.raises(ValueError, match="keyed"):
        MergedCounts(model.vcounts)


def test_caches_are_bounded_and_follow_the_model(grid_model: Any) -> None:
    model, src, _ = grid_model
    c = CountColumns(model, limit=3)
    seq = src[:5]
    prev = seq[:, -1]
    cf = model._cand[prev, 0]
    c(seq[:2], np.arange(2), cf[:2])
    assert len(c) == 2 and (c.hits, c.misses) == (0, 2)
    c(seq[:2], np.arange(2), cf[:2])
    assert (c.hits, c.misses) == (2, 2)
    c(seq[2:4], np.arange(2), cf[2:4])
    assert len(c) == 4  # the bound is checked before a call: full now
    c(seq[4:5], np.arange(1), cf[4:5])
    assert len(c) == 1  # started again empty
    with pytest.raises(ValueError, match="limit = 0"):
        CountColumns(model, limit=0)
    seg = SegmentColumns(model)
    assert len(seg.table) == int((model._cand >= 0).sum())  # every (segment, candidate) pair
    with pytest.raises(ValueError, match="at least one path"):
        c(seq[:0], np.arange(0), cf[:0])
    first = caches(model)
    assert caches(model) is first
    model.counts = type(model.counts).from_state(model.counts.state())  # e.g. a reload
    assert caches(model)[0] is not first[0] and caches(model)[0].counts is model.counts


def test_served_successor_top1_is_what_evaluate_predicts(tmp_path: Path) -> None:
    """A successor run (MBR, width 8) served one window per request (the small path) gets on
    every test window the prediction `roadpred evaluate --predictions` writes (the batch)."""
    from roadpred.dataset import DatasetConfig, dataset_build
    from roadpred.evaluate import EvalConfig, evaluate_run
    from roadpred.serve.predictor import Predictor
    from roadpred.train import TrainConfig, train
    from synth import write_matched

    net = _planar_grid(5)
    net.save(tmp_path / "net")
    m = write_matched(random_walks(net, n_trips=60, length=16, seed=4), tmp_path / "m.parquet")
    dataset_build(m, net, out_dir=tmp_path / "data", config=DatasetConfig(l_in=6, l_out=4))
    mcfg = ModelConfig(
        kind="successor", succ_network=str(tmp_path / "net"), succ_epochs=1, succ_batch=64,
        succ_groups=RUN_GROUPS, succ_decoder="mbr", succ_beam=8,
    )  # fmt: skip
    run = tmp_path / "run"
    train(tmp_path / "data", out_dir=run, model_config=mcfg, config=TrainConfig(progress=False))
    out = tmp_path / "eval.parquet"
    evaluate_run(run, config=EvalConfig(split="test", filter="on", predictions=str(out)))
    ev = pd.read_parquet(out)
    assert len(ev) > SMALL_MAX_WINDOWS
    p = Predictor(run, network=tmp_path / "net")
    src = p.to_dense(np.stack(ev["input"].to_numpy()).ravel()).reshape(len(ev), -1)
    top1 = [p.edge_ids(p.forecast(w[None], top_k=3)[0][0].segments) for w in src]
    assert top1 == [list(x) for x in ev["prediction"]]
    rows = context_rows(p.model)
    assert rows is not None and len(rows) > 0  # the small path served them


def _torch_rows(model: Any, f: Any) -> list[tuple[list[int], list[float]]]:
    import torch

    with torch.no_grad():
        lp = model.score(f).tolist()
    return [
        ([c for c, v in zip(cr, lr, strict=True) if v > -np.inf], [v for v in lr if v > -np.inf])
        for cr, lr in zip(f.cand.tolist(), lp, strict=True)
    ]


@pytest.mark.parametrize("heads", [1, 2])
def test_the_numpy_scorer_gives_the_models_log_probabilities(heads: int) -> None:
    """`NumpyScorer.rows` (the small path's scoring) gives `score`'s candidates and their
    log-probabilities to 1e-6 (float32 rounding: not bit for bit), windows at dead ends among
    them, with one head and with two; the search with it answers as the batch's; it
    follows weights changed in place, is made again for a replaced parameter, and declines a
    model in training mode or with a group it does not cover."""
    import torch

    from roadpred.models.successor_small import NumpyScorer

    g = _graph(60, seed=5)
    cfg = ModelConfig(
        kind="successor", succ_groups=RUN_GROUPS, succ_epochs=1, succ_batch=64, succ_beam=8,
        succ_heads=heads,
    ).resolved(n_segments=g.n_segments, l_in=5, l_out=4)  # fmt: skip
    model: Any = build_model(cfg, g)
    train = _walks(g, 400, 9, seed=6)
    model.fit(train[:, :5], train[:, 5:])
    model.eval()
    dead = np.flatnonzero(np.diff(g.succ_offsets) == 0)[:3]  # windows ending at a dead end
    ends = np.repeat(dead[:, None], 5, axis=1)
    src = np.concatenate([_walks(g, 25, 5, seed=7), _src(g, 15).numpy(), ends])
    side = Side.unknown(len(src))
    f = model.features(src, model.counts, side)
    assert len(dead) and (f.cand[-len(dead) :, 1:] < 0).all()  # one candidate each
    sc = NumpyScorer.of(model)
    assert sc is not None and NumpyScorer.of(model) is sc

    def same_rows(sc: NumpyScorer) -> None:
        got, want = sc.rows(f), _torch_rows(model, f)
        assert [c for c, _ in got] == [c for c, _ in want]
        for (_, a), (_, b) in zip(got, want, strict=True):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)

    same_rows(sc)
    kw = {"l_out": 4, "decoder": "mbr", "top_k": 3, "beams": 3}
    _same(_searched_in_pieces(model, src, side, 1, **kw), model.predict_fast_search(src, **kw))
    with torch.no_grad():  # in place (a training step, load_state_dict): seen as it is
        model.scorer[0].weight.mul_(1.5)
    assert NumpyScorer.of(model) is sc
    same_rows(sc)
    lin = model.scorer[0]
    lin.weight = torch.nn.Parameter(lin.weight.detach().clone())
    assert NumpyScorer.of(model) is not sc
    for replace in (  # a layer, a whole MLP
        lambda: model.scorer.__setitem__(3, torch.nn.Linear(*model.scorer[3].weight.T.shape)),
        lambda: setattr(model, "ctx_mlp", copy.deepcopy(model.ctx_mlp)),
    ):
        before = NumpyScorer.of(model)
        replace()
        now = NumpyScorer.of(model)
        assert now is not None and now is not before
        same_rows(now)
    model.train()
    assert NumpyScorer.of(model) is None
    model.eval()
    assert NumpyScorer.of(model) is not None
    model.emb = torch.nn.Embedding(g.n_segments, 4)  # as the `id` group's
    assert NumpyScorer.of(model) is None
