"""Decoding over candidate sets (numpy): greedy, beam search and minimum-Bayes-risk (MBR).

For models that score only the successors of the previous segment (the successor model, the
Markov chain with the Filter). ``step(seq [M, T]) -> (cand [M, C], logp [M, C])`` gives the
candidates after each path (``-1`` = padding) and their log-probabilities (``-inf`` on padding);
nothing here depends on the size of the network.

A request of a few windows (a served one) spends its time in the per-call overhead of the
step's ~50 small numpy calls, not in the rows; with a :class:`ContextCache` (a step whose rows
depend only on the last ``context`` segments of the path, the Markov chain) at most
:data:`SMALL_MAX_WINDOWS` windows are searched hypothesis by hypothesis in plain Python over the
cached candidate lists (:func:`_small_search`), the vectorised step called only for contexts not
seen before: the same selections, so the same paths and scores as the batch search (tested).
Any :class:`SmallRows` step is searched so (the successor model's,
:mod:`roadpred.models.successor_small`, with MBR's pick as the batch's).

MBR: AMR counts matches position by position, so instead of the most probable sequence the MBR
decoder picks, among the final beam, the hypothesis ``h`` that maximises
``sum_j sum_h' P(h') [h_j == h'_j]`` with ``P`` the beam's scores renormalised over the beam:
the expected number of right positions under the model.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = [
    "SMALL_MAX_WINDOWS",
    "CandidateSearch",
    "ContextCache",
    "LiveStepFn",
    "SmallRows",
    "StepFn",
    "candidate_decode",
    "candidate_search",
]

#: with a :class:`ContextCache`, a search of at most this many windows runs per hypothesis in
#: plain Python (:func:`_small_search`); bigger ones run vectorised, as without a cache
SMALL_MAX_WINDOWS = 8

StepFn = Callable[[npt.NDArray[np.int64]], tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]]
#: ``step(seq [M, T], live [M] | None, window [M])``: as :data:`StepFn`, but the
#: log-probabilities of the rows with ``live[r] == False`` are not used (their hypothesis scores
#: ``-inf``: a beam that a window with fewer continuations than the beam width leaves empty), so
#: the step may skip scoring them and return ``-inf`` there; ``cand`` is still needed for every
#: row. ``window[r]``: the window (row of ``src``) that path ``r`` continues, for a step whose
#: scores depend on the window's own data (the successor model's vehicle and time); the rows are
#: not ``len(seq) // n`` per window when a second search rides along (``beams``).
LiveStepFn = Callable[
    [npt.NDArray[np.int64], npt.NDArray[np.bool_] | None, npt.NDArray[np.int64]],
    tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]],
]


def candidate_decode(
    step: StepFn | LiveStepFn,
    src: npt.NDArray[np.int64],
    *,
    l_out: int,
    width: int = 1,
    mbr: bool = False,
    top_k: int = 5,
    batch_size: int = 8192,
    live: bool = False,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """``(pred [N, L_out], topk_first [N, top_k])``; ``width 1`` is greedy decoding.

    ``live``: ``step`` is a :data:`LiveStepFn` and gets the mask of the rows whose hypothesis
    is alive (``None`` when all are), the same predictions, as a dead hypothesis (score
    ``-inf``) stays ``-inf`` whatever its row scores, and the window of each row.
    """
    out = candidate_search(
        step, src, l_out=l_out, width=width, mbr=mbr, top_k=top_k, batch_size=batch_size,
        live=live,
    )  # fmt: skip
    return out.pred, out.topk_first


@dataclass
class CandidateSearch:
    """What :func:`candidate_search` returns.

    ``pred [N, L_out]``, its log-probability ``score [N]`` and ``topk_first [N, top_k]``: the
    search of width ``width``; ``beams [N, K, L_out]`` and ``beam_score [N, K]``: the final
    beams of the second search of width ``K = beams``, best first (``-inf``: no such path).
    """

    pred: npt.NDArray[np.int64]
    score: npt.NDArray[np.float64]
    topk_first: npt.NDArray[np.int64]
    beams: npt.NDArray[np.int64]
    beam_score: npt.NDArray[np.float64]


class SmallRows:
    """A step that answers per path, for :func:`_small_search` (a search of at most
    :data:`SMALL_MAX_WINDOWS` windows run hypothesis by hypothesis in plain Python).

    :meth:`rows` gives, per path (all of one length) and the window it continues, the
    candidates with a finite log-probability, in the step's column order, and those
    log-probabilities: what ``batch`` (the vectorised :data:`StepFn`, or :data:`LiveStepFn`
    when ``live``) gives for that row. ``batch`` searches the windows :func:`_small_search`
    cannot (none left with a finite hypothesis)."""

    live = False

    def batch(self, *args: Any) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
        raise NotImplementedError

    def rows(
        self, paths: list[tuple[int, ...]], windows: list[int] | None = None
    ) -> list[tuple[list[int], list[float]]]:
        raise NotImplementedError


class ContextCache(SmallRows):
    """A :data:`StepFn` whose rows depend only on the last ``context`` segments of each path
    (the Markov chain of order ``context``), with its answers kept per context: a context once
    scored is a dict lookup afterwards. Called as a :data:`StepFn` it is ``step`` itself (big
    batches stay vectorised); :func:`candidate_search` searches at most
    :data:`SMALL_MAX_WINDOWS` windows over :meth:`rows`. At most ``limit`` contexts are kept
    (then it starts again empty; a context of the Markov chain on the grid sample takes ~400
    bytes, so ~20 MB at the default limit); ``hits`` / ``misses`` count the contexts looked
    up."""

    def __init__(self, step: StepFn, context: int, *, limit: int = 50_000) -> None:
        if context < 1:
            raise ValueError(f"context = {context} is invalid: must be >= 1")
        if limit < 1:
            raise ValueError(f"limit = {limit} is invalid: must be >= 1")
        self.step, self.context, self.limit = step, context, limit
        self._rows: dict[tuple[int, ...], tuple[list[int], list[float]]] = {}
        self.hits = self.misses = 0

    def __call__(
        self, seq: npt.NDArray[np.int64]
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
        return self.step(seq)

    def batch(self, *args: Any) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
        return self.step(*args)

    def __len__(self) -> int:
        return len(self._rows)

    def clear(self) -> None:
        self._rows.clear()

    def rows(
        self, paths: list[tuple[int, ...]], windows: list[int] | None = None
    ) -> list[tuple[list[int], list[float]]]:
        """Per path (all of one length): its candidates with a finite log-probability, in the
        step's column order, and those log-probabilities; the paths whose context is new are
        scored in one call of the step (the rows do not depend on ``windows``)."""
        if len(self._rows) >= self.limit:
            self._rows.clear()
        known, c = self._rows, self.context
        keys = [p[-c:] for p in paths]
        new: dict[tuple[int, ...], tuple[int, ...]] = {}
        for p, k in zip(paths, keys, strict=True):
            if k not in known and k not in new:
                new[k] = p
        self.misses += len(new)
        self.hits += len(keys) - len(new)
        if new:
            cand, logp = self.step(np.array(list(new.values()), np.int64))
            for k, cr, lr in zip(new, cand.tolist(), logp.tolist(), strict=True):
                ok = [j for j, v in enumerate(lr) if v > -math.inf]
                known[k] = ([cr[j] for j in ok], [lr[j] for j in ok])
        return [known[k] for k in keys]


def candidate_search(
    step: StepFn | LiveStepFn | SmallRows,
    src: npt.NDArray[np.int64],
    *,
    l_out: int,
    width: int = 1,
    mbr: bool = False,
    top_k: int = 5,
    beams: int = 0,
    batch_size: int = 8192,
    live: bool = False,
) -> CandidateSearch:
    """The search of :func:`candidate_decode` and, with ``beams > 0``, a second beam search of
    width ``beams`` carried along: one ``step`` call per position scores the paths of both
    (each search keeps its own hypotheses and selects as it would alone, so each gives what it
    gives alone; ``step`` scores every row independently of the others).

    ``step`` a :class:`SmallRows` (the Markov chain's :class:`ContextCache`, the successor
    model's small-request step) and at most :data:`SMALL_MAX_WINDOWS` windows: the search runs
    per hypothesis over its rows (:func:`_small_search`), the same selections as the vectorised
    one; more windows run vectorised over its ``batch`` step."""
    src = np.asarray(src, np.int64)
    if isinstance(step, SmallRows):
        if len(src) <= SMALL_MAX_WINDOWS:
            return CandidateSearch(*_small_search(step, src, l_out, width, mbr, top_k, beams))
        live = step.live
        step = step.batch
    parts = [
        _decode_batch(step, src[i : i + batch_size], l_out, width, mbr, top_k, beams, live, i)
        for i in range(0, len(src), batch_size)
    ]
    if not parts:
        return CandidateSearch(*_results(0, l_out, top_k, beams))
    return CandidateSearch(*(np.concatenate(x) for x in zip(*parts, strict=True)))


_Results = tuple[
    npt.NDArray[np.int64],
    npt.NDArray[np.float64],
    npt.NDArray[np.int64],
    npt.NDArray[np.int64],
    npt.NDArray[np.float64],
]


def _results(n: int, l_out: int, top_k: int, beams: int) -> _Results:
    """The arrays of a :class:`CandidateSearch` of ``n`` windows, empty: ``pred`` ``-1``,
    ``score`` ``-inf``, ``topk_first`` ``-1``, ``beams`` ``-1``, ``beam_score`` ``-inf``."""
    return (
        np.full((n, l_out), -1, np.int64),
        np.full(n, -np.inf),
        np.full((n, top_k), -1, np.int64),
        np.full((n, beams, l_out), -1, np.int64),
        np.full((n, beams), -np.inf),
    )


_Hyps = list[tuple[float, tuple[int, ...]]]


def _extend(hyps: _Hyps, rows: list[tuple[list[int], list[float]]], width: int) -> _Hyps:
    """:func:`_select` for one window's live hypotheses (best first) and their rows: the
    ``width`` best extensions, equal totals in hypothesis-then-candidate order (a stable sort,
    as ``_select``'s; ``width`` 1: the first maximum, as its ``argmax``)."""
    tot = [
        (s + v, (*p, c))
        for (s, p), (cs, vs) in zip(hyps, rows, strict=True)
        for c, v in zip(cs, vs, strict=True)
    ]
    if width == 1:
        best: _Hyps = []
        for x in tot:
            if not best or x[0] > best[0][0]:
                best = [x]
        return best
    return sorted(tot, key=lambda x: -x[0])[:width]


def _small_search(
    cache: SmallRows,
    src: npt.NDArray[np.int64],
    l_out: int,
    width: int,
    mbr: bool,
    top_k: int,
    beams: int,
) -> _Results:
    """:func:`_decode_batch` hypothesis by hypothesis over ``cache``'s rows (one call of
    :meth:`SmallRows.rows` per position), the rest plain Python, MBR's pick over the final
    hypotheses by :func:`_mbr_pick` as the vectorised search. Only finite hypotheses are kept
    (a ``-inf`` one of the vectorised search never outranks a finite one, nor counts in MBR's
    gains); a window left without any is searched by :func:`_decode_batch`."""
    n = len(src)
    pred, score, top, b_hyps, b_score = _results(n, l_out, top_k, beams)
    start = [(0.0, tuple(row)) for row in src.tolist()]
    hyp: list[_Hyps] = [[h] for h in start]
    hyp_b: list[_Hyps] = [[h] for h in start] if beams else [[] for _ in start]
    for t in range(l_out):
        paths = [p for hs in (*hyp, *hyp_b) for _, p in hs]
        windows = [i for hs in (hyp, hyp_b) for i, h in enumerate(hs) for _ in h]
        got = cache.rows(paths, windows)
        at = 0
        for i in range(n):
            rows = got[at : at + len(hyp[i])]
            at += len(hyp[i])
            if t == 0 and rows:
                cs, vs = rows[0]
                order = sorted(range(len(vs)), key=lambda j: -vs[j])[:top_k]
                top[i, : len(order)] = [cs[j] for j in order]
            hyp[i] = _extend(hyp[i], rows, width)
        for i in range(n):
            rows = got[at : at + len(hyp_b[i])]
            at += len(hyp_b[i])
            hyp_b[i] = _extend(hyp_b[i], rows, beams) if beams else []
    lost = [i for i in range(n) if not hyp[i] or (beams and not hyp_b[i])]
    for i in range(n):
        if i in lost:
            continue
        pick = 0
        if mbr and len(hyp[i]) > 1:
            fin = np.array([[p[-l_out:] for _, p in hyp[i]]], np.int64)
            pick = int(_mbr_pick(fin, np.array([[s for s, _ in hyp[i]]]))[0])
        pred[i] = hyp[i][pick][1][-l_out:]
        score[i] = hyp[i][pick][0]
        for j, (s, p) in enumerate(hyp_b[i]):
            b_hyps[i, j] = p[-l_out:]
            b_score[i, j] = s
    for i in lost:  # each alone: a LiveStepFn is told the window of each row
        again = _decode_batch(
            cache.batch, src[i : i + 1], l_out, width, mbr, top_k, beams, cache.live, i
        )
        for arr, part in zip((pred, score, top, b_hyps, b_score), again, strict=True):
            arr[i] = part[0]
    return pred, score, top, b_hyps, b_score


def _mbr_pick(hyps: npt.NDArray[np.int64], sc: npt.NDArray[np.float64]) -> npt.NDArray[np.intp]:
    """MBR's choice among the final beams ``hyps [N, W, L]`` with scores ``sc [N, W]``
    (module docstring): per window the beam of the highest expected number of right positions,
    the first of equal ones; never a ``-inf`` one while a finite one is there."""
    fin = np.isfinite(sc)
    post = np.exp(np.where(fin, sc, -np.inf) - sc.max(axis=1, keepdims=True))
    post = post / post.sum(axis=1, keepdims=True)
    agree = hyps[:, :, None, :] == hyps[:, None, :, :]  # [N, W, W, L]
    gain = (agree * post[:, None, :, None]).sum(axis=(2, 3))
    return np.asarray(np.where(fin, gain, -1.0).argmax(axis=1))


def _select(
    score: npt.NDArray[np.float64],
    seq: npt.NDArray[np.int64],
    cand: npt.NDArray[np.int64],
    logp: npt.NDArray[np.float64],
    w_cur: int,
    width: int,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64], int]:
    """One step of a width-``width`` beam search over ``n`` examples of ``w_cur`` hypotheses
    (``score [n * w_cur]``, ``seq [n * w_cur, T]``) with their candidates ``cand, logp [n *
    w_cur, C]``: the new ``(score, seq, w_new)``; equal totals keep the earlier hypothesis and
    candidate first."""
    n, c = len(score) // w_cur, cand.shape[1]
    tot = (score[:, None] + logp).reshape(n, w_cur * c)
    w_new = min(width, w_cur * c)
    if w_new == 1:
        best = tot.argmax(axis=1)[:, None]
    else:
        best = np.argsort(-tot, axis=1, kind="stable")[:, :w_new]
    ar = np.arange(n)[:, None]
    rows = (ar * w_cur + best // c).ravel()
    nxt = cand.reshape(n, w_cur * c)[ar, best].ravel()
    new_score = np.take_along_axis(tot, best, axis=1).ravel()
    return new_score, np.concatenate([seq[rows], nxt[:, None]], axis=1), w_new


def _decode_batch(
    step: StepFn | LiveStepFn,
    src: npt.NDArray[np.int64],
    l_out: int,
    width: int,
    mbr: bool,
    top_k: int,
    beams: int = 0,
    live: bool = False,
    offset: int = 0,
) -> _Results:
    """The search over ``src``, rows ``offset ..`` of the whole ``src`` (the windows that a
    :data:`LiveStepFn` is told)."""
    n = len(src)
    windows = np.arange(offset, offset + n)
    _, _, top, b_hyps, b_score = _results(n, l_out, top_k, beams)
    seq, seq_b = src, src
    score, score_b = np.zeros(n, np.float64), np.zeros(n, np.float64)
    w_cur = w_b = 1

    def call(
        seqs: npt.NDArray[np.int64], scores: npt.NDArray[np.float64], per: tuple[int, ...]
    ) -> tuple[Any, Any]:
        """``per``: hypotheses per window of each search whose rows ``seqs`` holds, in order
        (window-major within a search)."""
        if live:  # the rows of empty beams (-inf) need no scores
            alive = np.isfinite(scores)
            window = np.concatenate([np.repeat(windows, w) for w in per])
            return step(seqs, None if alive.all() else alive, window)  # type: ignore[call-arg]
        return step(seqs)  # type: ignore[call-arg]

    for t in range(l_out):
        if beams:  # both searches' paths in one call; rows are scored independently
            cand_all, logp_all = call(
                np.concatenate([seq, seq_b]), np.concatenate([score, score_b]), (w_cur, w_b)
            )
            m = len(seq)
            cand, logp = cand_all[:m], logp_all[:m]
            score_b, seq_b, w_b = _select(score_b, seq_b, cand_all[m:], logp_all[m:], w_b, beams)
        else:
            cand, logp = call(seq, score, (w_cur,))
        if t == 0:
            order = np.argsort(-logp, axis=1, kind="stable")[:, :top_k]
            tk = np.take_along_axis(cand, order, axis=1)
            tk = np.where(np.take_along_axis(logp, order, axis=1) > -np.inf, tk, -1)
            top[:, : tk.shape[1]] = tk
        score, seq, w_cur = _select(score, seq, cand, logp, w_cur, width)
    hyps = seq[:, -l_out:].reshape(n, w_cur, l_out)
    sc = score.reshape(n, w_cur)
    # beams are sorted best first: without MBR the first
    pick = _mbr_pick(hyps, sc) if mbr and w_cur > 1 else np.zeros(n, np.int64)
    ar = np.arange(n)
    if beams:
        b_hyps[:, :w_b] = seq_b[:, -l_out:].reshape(n, w_b, l_out)
        b_score[:, :w_b] = score_b.reshape(n, w_b)
    return hyps[ar, pick].astype(np.int64), sc[ar, pick], top, b_hyps, b_score


def candidate_table(graph: object) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """``(cand [V, C_max], n [V])``: the successors of every segment padded with ``-1`` (a dead
    end gets itself as its one candidate, so every row has one) and their number (>= 1)."""
    off = np.asarray(graph.succ_offsets, np.int64)  # type: ignore[attr-defined]
    succ = np.asarray(graph.succ, np.int64)  # type: ignore[attr-defined]
    v = len(off) - 1
    deg = np.diff(off)
    cand = np.full((v, max(int(deg.max()) if v else 1, 1)), -1, np.int64)
    rows = np.repeat(np.arange(v), deg)
    cand[rows, np.arange(len(succ)) - np.repeat(off[:-1], deg)] = succ
    dead = np.flatnonzero(deg == 0)
    cand[dead, 0] = dead
    return cand, np.maximum(deg, 1)


def log_softmax_rows(x: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Row-wise log-softmax, ``-inf`` entries kept."""
    mx = x.max(axis=1, keepdims=True)
    mx = np.where(np.isfinite(mx), mx, 0.0)
    with np.errstate(divide="ignore"):
        return x - mx - np.log(np.exp(x - mx).sum(axis=1, keepdims=True))
