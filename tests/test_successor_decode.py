"""The successor model's fast decoding gives the predictions of main's (issue 11, third session).

The reference (tests/successor_reference.py) is main's ``predict_fast`` with main's lookups
(binary search) and feature assembly (one concatenate), scoring every beam row. The fast path
looks the counts up in hash tables, assembles the features by blocks of rows and skips the
empty beams; the features must be bit-identical, so greedy, beam and MBR decoding give the same
sequences and top-k.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import successor_reference as ref
from roadpred.features import NgramCounts
from roadpred.models.base import build_model
from test_successor import fit_on_grid

GROUPS = "counts,geom,road,fourier,context,id,vehicle,time,smooth,gru"


@pytest.fixture(scope="module")
def fitted(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    """A successor model with every feature group, fitted briefly on walks over a grid, and
    held-out windows with their vehicles and times."""
    model, src, side = fit_on_grid(tmp_path_factory.mktemp("succ"), GROUPS)
    return model, src, side.vehicle, side.time


def test_hash_lookups_equal_the_binary_search() -> None:
    rng = np.random.default_rng(0)
    keys = np.unique(rng.integers(0, 2**64 - 1, 5000, dtype=np.uint64, endpoint=True))
    keys = np.concatenate([keys, np.array([2**64 - 1], np.uint64)])  # the largest key
    keys = np.unique(keys)
    q = np.concatenate([rng.choice(keys, 3000), rng.integers(0, 2**63, 3000).astype(np.uint64)])
    c = NgramCounts(10, 1)
    got = c._positions(keys, q)
    want = ref._positions_by_binary_search(c, keys, q)
    np.testing.assert_array_equal(got, want)
    assert (got >= 0).sum() >= 3000 and (got == -1).any()
    assert (c._positions(keys, q) == got).all()  # the cached index
    assert (c._positions(np.zeros(0, np.uint64), q) == -1).all()
    # small queries (a served request) take the binary search: the same positions
    from roadpred.features import HASH_MIN_QUERIES

    for n in (1, 7, HASH_MIN_QUERIES - 1):
        small = q[rng.choice(len(q), n)]
        assert small.size < HASH_MIN_QUERIES
        np.testing.assert_array_equal(c._positions(keys, small), want_of(small, keys))


def want_of(q: np.ndarray, keys: np.ndarray) -> np.ndarray:
    where = {int(k): i for i, k in enumerate(keys)}
    return np.array([where.get(int(x), -1) for x in q], np.intp)


def test_features_are_bit_identical_to_the_reference(fitted) -> None:  # type: ignore[no-untyped-def]
    from roadpred.models.successor import Side

    model, src, veh, tim = fitted
    for t in (0, 2, 4):  # after the input, and after two / four predicted segments
        seq = np.concatenate([src, src[:, :t]], axis=1)
        side = Side.of(len(seq), veh, tim)
        new = model.features(seq, model.counts, side)
        with ref.reference_primitives():
            old = model.features(seq, model.counts, side)
        for name in ("cand", "row", "col", "feats", "ctx", "path"):
            np.testing.assert_array_equal(getattr(new, name), getattr(old, name), err_msg=name)
        assert new.feats.dtype == old.feats.dtype == np.float32


@pytest.mark.parametrize("decoder", ["greedy", "beam", "mbr"])
def test_predict_fast_equals_the_reference(fitted, decoder: str) -> None:  # type: ignore[no-untyped-def]
    model, src, veh, tim = fitted
    # the grid's segments have at most 4 successors, fewer than the beam's 8: after the first
    # step most beams of every window are empty, the rows the fast path skips
    assert model.c_max < model.config.succ_beam
    kw = dict(l_out=4, decoder=decoder, vehicle=veh, time=tim, batch_size=37)
    pred, top = model.predict_fast(src, **kw)
    want, want_top = ref.reference_predict_fast(model, src, **kw)
    np.testing.assert_array_equal(pred, want)
    np.testing.assert_array_equal(top, want_top)
    assert (pred >= 0).all()  # never an empty beam's padding


def test_model_reloads_after_hash_lookups(fitted, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """The cached hash indexes are not state: a reloaded model decodes the same."""
    import torch

    model, src, veh, tim = fitted
    model.predict_fast(src, l_out=4)
    torch.save(model.state_dict(), tmp_path / "m.pt")
    again = build_model(model.config, model.graph)
    again.load_state_dict(torch.load(tmp_path / "m.pt", weights_only=True))
    for dec in ("greedy", "mbr"):
        a, _ = again.predict_fast(src, l_out=4, decoder=dec, vehicle=veh, time=tim)  # type: ignore[operator]
        b, _ = model.predict_fast(src, l_out=4, decoder=dec, vehicle=veh, time=tim)
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("decoder", ["greedy", "mbr"])
def test_one_search_sees_each_rows_window(fitted, decoder: str) -> None:  # type: ignore[no-untyped-def]
    """With a width-3 beam search carried along (`beams`, the service's one search) every row of
    a step is scored with its own window's vehicle and time: the batch gives what each window
    searched alone gives, and the main search what `predict_fast` gives. (Mapping rows to
    windows by `len(seq) // n`, as `predict_fast` did, scored the beams' rows with other
    windows' vehicles: this failed then.)"""
    model, src, veh, tim = fitted
    kw = dict(l_out=4, decoder=decoder, top_k=1, beams=3)
    got = model.predict_fast_search(src, vehicle=veh, time=tim, batch_size=37, **kw)
    pred, _ = model.predict_fast(src, l_out=4, decoder=decoder, top_k=1, vehicle=veh, time=tim)
    np.testing.assert_array_equal(got.pred, pred)
    for i in range(len(src)):
        one = model.predict_fast_search(
            src[i : i + 1], vehicle=veh[i : i + 1], time=tim[i : i + 1], **kw
        )
        np.testing.assert_array_equal(got.pred[i], one.pred[0])
        np.testing.assert_array_equal(got.beams[i], one.beams[0])
        np.testing.assert_allclose(got.beam_score[i], one.beam_score[0], rtol=1e-6, atol=1e-6)
    assert np.isfinite(got.beam_score).all()


def test_service_one_search_is_the_former_two_searches(fitted) -> None:  # type: ignore[no-untyped-def]
    """`decode.predict_with_topk` on the successor model is now its candidate-set search with
    the width-3 beams carried along (one search); it answers what the service's two searches
    (`decode.predict`, then the generic `decode.predict_topk`) answered: the same top-1 (what
    `roadpred evaluate` predicts) and the same beams, their probabilities to float32
    rounding (the generic search scores float32 `[B, V]` rows)."""
    import decode_reference as dref
    from roadpred.decode import predict_with_topk
    from roadpred.nn.filter import SuccessorFilter

    model, src, _, _ = fitted
    filt = SuccessorFilter(model.graph)
    best, best_lp, paths, logp = dref.two_searches(model, src, l_out=4, k=3, beam=1, filt=filt)
    got = predict_with_topk(model, src, l_out=4, k=3, beam=1, filt=filt)
    np.testing.assert_array_equal(got.best, best)
    np.testing.assert_allclose(got.best_logp, best_lp, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(got.paths, paths)
    np.testing.assert_allclose(got.logp, logp, rtol=1e-5, atol=1e-5)
