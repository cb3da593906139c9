"""The fast decoding path gives the predictions of the obviously-correct one.

The reference (tests/decode_reference.py, the decoding before the fast path) is the
specification: at every step run the model over the whole prefix (``decode_step``), mask the
full ``[B, V]`` row with the Filter, log-softmax, and take the best ``beam`` of ``beam x V``
continuations. ``roadpred.decode`` decodes incrementally (cached decoder
states), scores only the successors' rows of the output layer with the Filter and keeps a few
best entries per row; greedy must give exactly the same sequences, beam search the same scores.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import pytest
import torch

import decode_reference as ref
from roadpred._errors import ConfigError
from roadpred.decode import beam_search, decode_workers, predict
from roadpred.models.base import ModelConfig, SegmentGraph, Seq2SeqModel, build_model, select_batch
from roadpred.nn.filter import SuccessorFilter

NEURAL = ("lstm", "transformer", "statvtpred")


def _sequence_logp(
    model: Any, src: torch.Tensor, seq: torch.Tensor, filt: SuccessorFilter | None
) -> torch.Tensor:
    """Log-probability of the given outputs ``seq [B, L_out]`` under the reference."""
    memory = model.encode(src)
    total = torch.zeros(src.shape[0])
    for t in range(seq.shape[1]):
        logits = model.decode_step(memory, src, seq[:, :t])
        if filt is not None:
            logits = filt(logits, src[:, -1] if t == 0 else seq[:, t - 1])
        total += torch.log_softmax(logits.float(), -1).gather(1, seq[:, t : t + 1]).squeeze(1)
    return total


def _graph(n: int = 40, seed: int = 0) -> SegmentGraph:
    """A random directed graph with out-degrees 0..4 (so a few dead ends)."""
    rng = np.random.default_rng(seed)
    deg = rng.choice([0, 1, 2, 3, 4], size=n, p=[0.1, 0.2, 0.3, 0.25, 0.15])
    succ = np.concatenate([np.sort(rng.choice(n, size=d, replace=False)) for d in deg])
    return SegmentGraph.from_csr(np.concatenate([[0], np.cumsum(deg)]), succ)


def _model(kind: str, g: SegmentGraph, l_in: int = 5, l_out: int = 4) -> Seq2SeqModel:
    torch.manual_seed(0)
    mc = ModelConfig(
        kind=kind, n_segments=g.n_segments, l_in=l_in, l_out=l_out, d_model=16, n_heads=2,
        d_ff=32, gat_heads=2, edge_dim=4,
    )  # fmt: skip
    model = build_model(mc, g).eval()
    with torch.no_grad():  # spread the logits out, as a trained model's are
        model.head.weight.mul_(8.0)
    assert isinstance(model, Seq2SeqModel)
    return model


def _src(g: SegmentGraph, n: int = 96, l_in: int = 5, seed: int = 1) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    src = torch.randint(0, g.n_segments, (n, l_in), generator=gen)
    dead = np.flatnonzero(g.out_degree() == 0)
    src[:8, -1] = torch.as_tensor(dead[np.arange(8) % len(dead)])  # decoding from a dead end
    return src


@pytest.mark.parametrize("kind", NEURAL)
def test_incremental_step_gives_the_hidden_states_of_the_full_prefix(kind: str) -> None:
    g = _graph()
    model, src = _model(kind, g), _src(g)
    tgt = torch.randint(0, g.n_segments, (src.shape[0], 4), generator=torch.Generator())
    with torch.no_grad():
        memory = model.encode(src)
        full = model.decode_hidden(memory, src, tgt[:, :-1])  # [B, 4, d]
        state = model.decoder_start(memory, src)
        for t, token in enumerate(torch.cat([src[:, -1:], tgt[:, :-1]], dim=1).T):
            hidden, state = model.decoder_step(state, token)
            torch.testing.assert_close(hidden, full[:, t], atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("kind", NEURAL)
@pytest.mark.parametrize("use_filter", [True, False])
def test_greedy_gives_the_reference_predictions(kind: str, use_filter: bool) -> None:
    g = _graph()
    model, src = _model(kind, g), _src(g)
    filt = SuccessorFilter(g) if use_filter else None
    want = ref.greedy_decode(model, src, l_out=4, filt=filt)
    with torch.no_grad():
        out = beam_search(model, src, l_out=4, beam=1, filt=filt)
    assert torch.equal(out.pred, want.pred)
    torch.testing.assert_close(out.score, want.score, atol=1e-4, rtol=1e-4)
    # top-5 of step 1: the reference's allowed entries, -1 where fewer are allowed (the
    # reference lists arbitrary -inf segments there)
    n_allowed = torch.full((src.shape[0],), g.n_segments)
    if use_filter:
        deg = torch.as_tensor(g.out_degree())[src[:, -1]]
        n_allowed = torch.where(deg > 0, deg, g.n_segments)
    allowed = torch.arange(5).unsqueeze(0) < n_allowed.unsqueeze(1)
    assert torch.equal(out.topk_first, torch.where(allowed, want.topk_first, -1))
    if use_filter:  # some rows have fewer than 5 successors, the dead ends all V
        assert bool((out.topk_first == -1).any()) and bool((out.topk_first[:8] >= 0).all())


@pytest.mark.parametrize("kind", NEURAL)
@pytest.mark.parametrize("use_filter", [True, False])
def test_beam_search_gives_the_reference_scores(kind: str, use_filter: bool) -> None:
    g = _graph()
    model, src = _model(kind, g), _src(g)
    filt = SuccessorFilter(g) if use_filter else None
    want = ref.beam_search(model, src, l_out=4, beam=3, filt=filt)
    with torch.no_grad():
        out = beam_search(model, src, l_out=4, beam=3, filt=filt)
        own = _sequence_logp(model, src, out.pred, filt)
    torch.testing.assert_close(out.score, want.score, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(own, out.score, atol=1e-4, rtol=1e-4)  # the score is its own
    assert (out.pred == want.pred).all(dim=1).float().mean() >= 0.95  # up to tie order


def test_statvtpred_decoding_context_gives_the_same_memory() -> None:
    g = _graph()
    model, src = _model("statvtpred", g), _src(g)
    with torch.no_grad():
        plain = model.encode(src)
        with model.decoding(src):
            assert model._spatial_table is not None
            cached = model.encode(src)
        assert model._spatial_table is None
    torch.testing.assert_close(cached, plain, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("kind", NEURAL)
@pytest.mark.parametrize("use_filter", [True, False])
def test_predict_batches_give_the_reference(kind: str, use_filter: bool) -> None:
    g = _graph()
    model, src = _model(kind, g), _src(g)
    filt = SuccessorFilter(g) if use_filter else None
    want, _ = ref.reference_predict(model, src.numpy(), l_out=4, filt=filt)
    pred, top = predict(model, src.numpy(), l_out=4, filt=filt, batch_size=7)
    assert np.array_equal(pred, want)
    assert top.shape == (src.shape[0], 5)


def _count_decoder_rows(model: Any) -> list[int]:
    """Wrap ``model.decoder_step`` to record the rows of every call; the list it fills."""
    rows: list[int] = []
    step = model.decoder_step

    def counted(state: Any, token: torch.Tensor) -> Any:
        rows.append(len(token))
        return step(state, token)

    model.decoder_step = counted
    return rows


@pytest.mark.parametrize("kind", NEURAL)
def test_beam_search_steps_only_the_live_beams(kind: str) -> None:
    g = _graph()
    model, src = _model(kind, g), _src(g)
    filt = SuccessorFilter(g)
    rows = _count_decoder_rows(model)
    with torch.no_grad():
        out = beam_search(model, src, l_out=4, beam=3, filt=filt)
    want = ref.beam_search(model, src, l_out=4, beam=3, filt=filt)
    torch.testing.assert_close(out.score, want.score, atol=1e-4, rtol=1e-4)
    # after step 1 an example has as many live beams as connected choices (a dead end: all)
    deg = g.out_degree()[src[:, -1].numpy()]
    live = np.minimum(np.where(deg == 0, g.n_segments, deg), 3)
    assert rows[0] == len(src) and rows[1] == int(live.sum()) < 3 * len(src)
    assert all(r <= 3 * len(src) for r in rows[2:])


@pytest.mark.parametrize("kind", NEURAL)
@pytest.mark.parametrize("use_filter", [True, False])
def test_best_only_beam_search_gives_the_best_of_the_full_search(
    kind: str, use_filter: bool
) -> None:
    g = _graph()
    model, src = _model(kind, g), _src(g)
    filt = SuccessorFilter(g) if use_filter else None
    rows = _count_decoder_rows(model)
    with torch.no_grad():
        full = beam_search(model, src, l_out=4, beam=3, filt=filt)
        n_full = list(rows)
        rows.clear()
        best = beam_search(model, src, l_out=4, beam=3, filt=filt, best_only=True)
    assert torch.equal(best.pred, full.pred)
    assert torch.equal(best.topk_first, full.topk_first)
    torch.testing.assert_close(best.score, full.score, atol=1e-5, rtol=1e-5)
    assert best.beams is None and best.beam_score is None
    # the steps before the last are the same; the last decodes the best beams, then fewer
    # of the others than the full search (the first call: one row per example)
    assert rows[:3] == n_full[:3] and rows[3] == len(src)
    others = sum(rows[4:])
    assert others <= n_full[3] - len(src)
    if use_filter:  # few successors: the best beam's best continuation often beats the rest
        assert others < n_full[3] - len(src)
    want = ref.beam_search(model, src, l_out=4, beam=3, filt=filt)
    torch.testing.assert_close(best.score, want.score, atol=1e-4, rtol=1e-4)
    # predict decodes so: the full search's predictions
    pred, _ = predict(model, src.numpy(), l_out=4, filt=filt, beam=3, batch_size=7)
    assert np.array_equal(pred, full.pred.numpy())


@pytest.mark.parametrize("kind", NEURAL)
def test_predict_decodes_each_distinct_input_once(kind: str) -> None:
    g = _graph()
    model, src = _model(kind, g), _src(g).numpy()
    filt = SuccessorFilter(g)
    twice = np.concatenate([src, src[::-1][:40], src[:5]])
    rows: list[int] = []
    encode = model.encode

    def counted(s: torch.Tensor) -> Any:
        rows.append(len(s))
        return encode(s)

    model.encode = counted  # type: ignore[method-assign]
    pred, top = predict(model, twice, l_out=4, filt=filt, batch_size=7)
    assert sum(rows) == len(np.unique(src, axis=0)) < len(twice)
    want, want_top = ref.reference_predict(model, twice, l_out=4, filt=filt)
    assert np.array_equal(pred, want)
    assert np.array_equal(top[:, 0], want_top[:, 0])


@pytest.mark.parametrize("kind", NEURAL)
@pytest.mark.parametrize("beam", [1, 3])
def test_forked_workers_give_the_predictions_of_one_process(kind: str, beam: int) -> None:
    g = _graph()
    model, src = _model(kind, g), _src(g).numpy()
    filt = SuccessorFilter(g)
    src = np.concatenate([src, src[:30]])  # repeats too
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)  # one process of one thread
        want, want_top = predict(model, src, l_out=4, filt=filt, beam=beam, batch_size=7)
        parent, encode = os.getpid(), model.encode

        def in_a_worker(s: torch.Tensor) -> Any:  # every batch is decoded by a forked worker
            assert os.getpid() != parent and torch.get_num_threads() == 1
            return encode(s)

        model.encode = in_a_worker  # type: ignore[method-assign]
        torch.set_num_threads(2)  # two processes of one thread
        pred, top = predict(model, src, l_out=4, filt=filt, beam=beam, batch_size=7, workers=2)
        assert torch.get_num_threads() == 2  # given back
    finally:
        torch.set_num_threads(threads)
    assert np.array_equal(pred, want) and np.array_equal(top, want_top)


def test_decode_workers_are_one_per_thread_and_batch_on_cpu_only() -> None:
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        assert decode_workers(0, 10, "cpu") == 2  # one per torch thread
        assert decode_workers(0, 1, "cpu") == 1  # one batch: no fork
        assert decode_workers(0, 10, "meta") == 1  # off the CPU: this process
        assert decode_workers(3, 2, "cpu") == 2 and decode_workers(1, 9, "cpu") == 1
        torch.set_num_threads(1)
        assert decode_workers(0, 10, "cpu") == 1
    finally:
        torch.set_num_threads(threads)
    with pytest.raises(ConfigError, match="needs the CPU"):
        decode_workers(2, 10, "meta")
    with pytest.raises(ConfigError, match="workers"):
        decode_workers(-1, 10, "cpu")


def test_select_batch_copies_the_rows_of_any_layout() -> None:
    x = torch.randn(6, 3, 4, 2)
    idx = torch.tensor([5, 0, 0, 2])
    for t in (x, x.transpose(1, 2), x[:, :, :0], x[:0], x[:, 0]):  # contiguous or not, empty
        i = idx if len(t) else idx[:0]
        got = select_batch({"a": [t], "n": 3}, i)
        assert got["n"] == 3 and torch.equal(got["a"][0], t.index_select(0, i))
        assert got["a"][0].shape == (len(i), *t.shape[1:])


def _walks(g: SegmentGraph, n: int, length: int, seed: int) -> np.ndarray:
    """Random walks over ``g`` (a dead end repeats itself)."""
    rng = np.random.default_rng(seed)
    off, succ = np.asarray(g.succ_offsets, np.int64), np.asarray(g.succ, np.int64)
    cur = rng.integers(0, g.n_segments, n)
    out = [cur]
    for _ in range(length - 1):
        deg = off[cur + 1] - off[cur]
        pick = off[cur] + rng.integers(0, 1 << 30, n) % np.maximum(deg, 1)
        cur = np.where(deg > 0, succ[np.minimum(pick, len(succ) - 1)], cur)
        out.append(cur)
    return np.stack(out, axis=1)


@pytest.mark.parametrize("use_filter", [True, False])
@pytest.mark.parametrize("beam", [1, 4])
def test_markov_candidate_path_gives_the_reference(use_filter: bool, beam: int) -> None:
    g = _graph(60, seed=3)
    mc = ModelConfig(kind="markov", n_segments=g.n_segments, l_in=5, l_out=4, markov_order=2)
    model = build_model(mc, g)
    train = _walks(g, 400, 9, seed=4)
    model.fit(train[:, :5], train[:, 5:])
    src = np.concatenate([_walks(g, 150, 5, seed=5), _src(g, 50).numpy()])  # seen and random
    filt = SuccessorFilter(g) if use_filter else None
    want, want_top = ref.reference_predict(model, src, l_out=4, filt=filt, beam=beam)
    pred, top = predict(model, src, l_out=4, filt=filt, beam=beam)
    same = (pred == want).all(axis=1).mean()
    if beam == 1:
        assert same == 1.0
        # the best of step 1 heads the top-5 (the reference's topk lists equal scores in any order)
        assert np.array_equal(top[:, 0], pred[:, 0])
        assert (top[:, 0] == want_top[:, 0]).mean() >= 0.9
    else:
        assert same >= 0.95  # up to tie order (the chain has many equal scores)


@pytest.mark.parametrize("kind", [*NEURAL, "markov"])
@pytest.mark.parametrize("use_filter", [True, False])
@pytest.mark.parametrize("beam", [1, 3, 4])
def test_one_search_gives_what_the_two_searches_gave(
    kind: str, use_filter: bool, beam: int
) -> None:
    """`predict_with_topk` (one search) against `predict` + `predict_topk` (two, the service
    before): the top-1 exactly; for the neural models the beams and their log-probabilities
    too. The Markov chain's beams now come from its candidate-set search (the search
    `evaluate --beam` runs, float64) instead of the generic one over `[B, V]` float32 rows:
    they differ only where partial paths tie (the chain has many equal scores, and float32
    breaks some of those ties), so there each beam's log-probability is its path's."""
    from roadpred.decode import path_logp, predict_with_topk

    g = _graph(60, seed=3)
    if kind == "markov":
        mc = ModelConfig(kind="markov", n_segments=g.n_segments, l_in=5, l_out=4, markov_order=2)
        model: Any = build_model(mc, g)
        train = _walks(g, 400, 9, seed=4)
        model.fit(train[:, :5], train[:, 5:])
        src = np.concatenate([_walks(g, 150, 5, seed=5), _src(g, 50).numpy()])
    else:
        model, src = _model(kind, g), _src(g).numpy()
    filt = SuccessorFilter(g) if use_filter else None
    best, best_lp, paths, logp = ref.two_searches(model, src, l_out=4, k=3, beam=beam, filt=filt)
    got = predict_with_topk(model, src, l_out=4, k=3, beam=beam, filt=filt, batch_size=37)
    assert np.array_equal(got.best, best)
    np.testing.assert_allclose(got.best_logp, best_lp, rtol=1e-5, atol=1e-5)
    if beam == 3:  # the same width: the top-1 is the best beam
        assert np.array_equal(got.paths[:, 0], got.best)
    if kind != "markov":
        assert np.array_equal(got.paths, paths)
        np.testing.assert_allclose(got.logp, logp, rtol=1e-5, atol=1e-5)
        return
    same = (got.paths == paths).all(axis=(1, 2)) & np.isclose(got.logp, logp, atol=1e-5).all(1)
    assert same.mean() >= 0.9
    ok = np.isfinite(got.logp)
    assert (np.diff(got.logp, axis=1)[ok[:, 1:]] <= 1e-9).all()  # best first
    rows, cols = np.nonzero(ok)
    own = path_logp(model, src[rows], got.paths[rows, cols], filt=filt)
    np.testing.assert_allclose(own, got.logp[rows, cols], rtol=1e-5, atol=1e-5)


def _same_search(got: Any, want: Any) -> None:
    """Two `CandidateSearch`es agree: the same paths (the finite beams; the others -inf in
    both), top-k of step 1, and scores to 1e-9."""
    assert np.array_equal(got.pred, want.pred)
    assert np.array_equal(got.topk_first, want.topk_first)
    np.testing.assert_allclose(got.score, want.score, rtol=0, atol=1e-9)
    fin = np.isfinite(want.beam_score)
    assert np.array_equal(np.isfinite(got.beam_score), fin)
    assert np.array_equal(got.beams[fin], want.beams[fin])
    np.testing.assert_allclose(got.beam_score[fin], want.beam_score[fin], rtol=0, atol=1e-9)


@pytest.mark.parametrize("order", [1, 2, 3])
@pytest.mark.parametrize("use_filter", [True, False])
@pytest.mark.parametrize("beam", [1, 3])
def test_markov_small_requests_search_as_the_batch(order: int, use_filter: bool, beam: int) -> None:
    """A request of at most `SMALL_MAX_WINDOWS` windows is searched per hypothesis over the
    chain's per-context cache; it gives the vectorised search's paths, top-k and scores, with
    the cache cold and warm, one window at a time and a few at once (random graphs with dead
    ends, windows from walks and random ones)."""
    from roadpred.candidates import SMALL_MAX_WINDOWS

    for seed in (3, 7):
        g = _graph(60, seed=seed)
        mc = ModelConfig(
            kind="markov", n_segments=g.n_segments, l_in=5, l_out=4, markov_order=order
        )
        model: Any = build_model(mc, g)
        train = _walks(g, 400, 9, seed=seed + 1)
        model.fit(train[:, :5], train[:, 5:])
        src = np.concatenate([_walks(g, 60, 5, seed=seed + 2), _src(g, 40).numpy()])
        kw = {"l_out": 4, "beam": beam, "top_k": 3, "beams": 3, "filtered": use_filter}
        assert len(src) > SMALL_MAX_WINDOWS
        want = model.predict_fast_search(src, **kw)  # vectorised
        (cache,) = model._steps.values()
        assert len(cache) == 0  # the batch search does not fill the cache
        for n in (1, SMALL_MAX_WINDOWS, 1):  # cold, then warm
            parts = [
                vars(model.predict_fast_search(src[i : i + n], **kw)).values()
                for i in range(0, len(src), n)
            ]
            got = type(want)(*(np.concatenate(x) for x in zip(*parts, strict=True)))
            _same_search(got, want)
        assert cache.hits > 0 and cache.misses == len(cache)


def test_context_cache_scores_each_new_context_once_and_is_bounded() -> None:
    from roadpred.candidates import ContextCache

    calls: list[int] = []

    def step(seq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        calls.append(len(seq))
        cand = np.stack([seq[:, -1] + 1, np.full(len(seq), -1)], axis=1)
        return cand, np.where(cand >= 0, -1.0 * seq[:, -1:], -np.inf)

    c = ContextCache(step, 2, limit=3)
    assert c.rows([(1, 2), (5, 2)]) == [([3], [-2.0])] * 2
    assert calls == [2] and len(c) == 2 and (c.hits, c.misses) == (0, 2)
    assert c.rows([(9, 1, 2)]) == [([3], [-2.0])]  # context (1, 2): known
    assert calls == [2] and (c.hits, c.misses) == (1, 2)
    c.rows([(7, 8), (9, 8)])
    assert len(c) == 4  # the bound is checked before a call: full now
    c.rows([(1, 2)])
    assert len(c) == 1 and calls == [2, 2, 1]  # started again empty
    with pytest.raises(ValueError, match="context = 0"):
        ContextCache(step, 0)


def test_markov_keeps_a_bounded_number_of_context_caches() -> None:
    """Every `top_k` a request asks for makes its own candidate count (`n_top`): only the
    `MAX_CACHED_STEPS` most recently used steps and their caches are kept."""
    from roadpred.models.markov import MAX_CACHED_STEPS

    g = _graph(60, seed=3)
    mc = ModelConfig(kind="markov", n_segments=g.n_segments, l_in=5, l_out=4, markov_order=2)
    model: Any = build_model(mc, g)
    train = _walks(g, 400, 9, seed=4)
    model.fit(train[:, :5], train[:, 5:])
    src = _walks(g, 1, 5, seed=5)
    for k in (1, 2, 3, 4, 1, 5):
        model.predict_fast_search(src, l_out=4, top_k=1, beams=k)
    assert MAX_CACHED_STEPS == 4
    f = int(model._fast_tables()[1].max())  # n_top = followers + max(beam, top_k, beams)
    assert [n - f for _, n in model._steps] == [3, 4, 1, 5]  # 1 used again: 2 went first


def test_eval_mode_finds_a_submodule_in_training_mode_at_any_depth(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """`eval_mode` (every served request) calls `eval()` only when the module or one of its
    submodules, however deep, is in training mode, and then leaves every one in eval mode."""
    from roadpred.models.base import eval_mode

    net = torch.nn.Sequential(
        torch.nn.Linear(2, 2),
        torch.nn.Sequential(torch.nn.ReLU(), torch.nn.Sequential(torch.nn.Dropout())),
    )
    calls = []
    real_eval = torch.nn.Module.eval
    monkeypatch.setattr(torch.nn.Module, "eval", lambda self: calls.append(self) or real_eval(self))
    net.eval()
    calls.clear()
    eval_mode(net)
    assert calls == []  # all in eval mode already: nothing to do
    deep = net[1][1][0]
    deep.train()
    assert not net.training and deep.training
    eval_mode(net)
    assert calls == [net] and not any(m.training for m in net.modules())
