"""Decoding over candidate sets (numpy): greedy, beam search and minimum-Bayes-risk (MBR).

For models that score only the successors of the previous segment (the successor model, the
Markov chain with the Filter). ``step(seq [M, T]) -> (cand [M, C], logp [M, C])`` gives the
candidates after each path (``-1`` = padding) and their log-probabilities (``-inf`` on padding);
nothing here depends on the size of the network.

MBR: AMR counts matches position by position, so instead of the most probable sequence the MBR
decoder picks, among the final beam, the hypothesis ``h`` that maximises
``sum_j sum_h' P(h') [h_j == h'_j]`` with ``P`` the beam's scores renormalised over the beam:
the expected number of right positions under the model.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["CandidateSearch", "StepFn", "candidate_decode", "candidate_search"]

StepFn = Callable[[npt.NDArray[np.int64]], tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]]


def candidate_decode(
    step: StepFn,
    src: npt.NDArray[np.int64],
    *,
    l_out: int,
    width: int = 1,
    mbr: bool = False,
    top_k: int = 5,
    batch_size: int = 8192,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """``(pred [N, L_out], topk_first [N, top_k])``; ``width 1`` is greedy decoding."""
    out = candidate_search(
        step, src, l_out=l_out, width=width, mbr=mbr, top_k=top_k, batch_size=batch_size
    )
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


def candidate_search(
    step: StepFn,
    src: npt.NDArray[np.int64],
    *,
    l_out: int,
    width: int = 1,
    mbr: bool = False,
    top_k: int = 5,
    beams: int = 0,
    batch_size: int = 8192,
) -> CandidateSearch:
    """The search of :func:`candidate_decode` and, with ``beams > 0``, a second beam search of
    width ``beams`` carried along: one ``step`` call per position scores the paths of both
    (each search keeps its own hypotheses and selects as it would alone, so each gives what it
    gives alone; ``step`` scores every row independently of the others)."""
    src = np.asarray(src, np.int64)
    parts = [
        _decode_batch(step, src[i : i + batch_size], l_out, width, mbr, top_k, beams)
        for i in range(0, len(src), batch_size)
    ]
    if not parts:
        return CandidateSearch(
            np.zeros((0, l_out), np.int64),
            np.zeros(0),
            np.zeros((0, top_k), np.int64),
            np.zeros((0, beams, l_out), np.int64),
            np.zeros((0, beams)),
        )
    return CandidateSearch(*(np.concatenate(x) for x in zip(*parts, strict=True)))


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
    step: StepFn,
    src: npt.NDArray[np.int64],
    l_out: int,
    width: int,
    mbr: bool,
    top_k: int,
    beams: int = 0,
) -> tuple[
    npt.NDArray[np.int64],
    npt.NDArray[np.float64],
    npt.NDArray[np.int64],
    npt.NDArray[np.int64],
    npt.NDArray[np.float64],
]:
    n = len(src)
    seq, seq_b = src, src
    score, score_b = np.zeros(n, np.float64), np.zeros(n, np.float64)
    w_cur = w_b = 1
    top = np.full((n, top_k), -1, np.int64)
    for t in range(l_out):
        if beams:  # both searches' paths in one call; rows are scored independently
            cand_all, logp_all = step(np.concatenate([seq, seq_b]))
            m = len(seq)
            cand, logp = cand_all[:m], logp_all[:m]
            score_b, seq_b, w_b = _select(score_b, seq_b, cand_all[m:], logp_all[m:], w_b, beams)
        else:
            cand, logp = step(seq)
        if t == 0:
            order = np.argsort(-logp, axis=1, kind="stable")[:, :top_k]
            tk = np.take_along_axis(cand, order, axis=1)
            tk = np.where(np.take_along_axis(logp, order, axis=1) > -np.inf, tk, -1)
            top[:, : tk.shape[1]] = tk
        score, seq, w_cur = _select(score, seq, cand, logp, w_cur, width)
    hyps = seq[:, -l_out:].reshape(n, w_cur, l_out)
    sc = score.reshape(n, w_cur)
    if mbr and w_cur > 1:
        fin = np.isfinite(sc)
        post = np.exp(np.where(fin, sc, -np.inf) - sc.max(axis=1, keepdims=True))
        post = post / post.sum(axis=1, keepdims=True)
        agree = hyps[:, :, None, :] == hyps[:, None, :, :]  # [N, W, W, L]
        gain = (agree * post[:, None, :, None]).sum(axis=(2, 3))
        pick = np.where(fin, gain, -1.0).argmax(axis=1)
    else:
        pick = np.zeros(n, np.int64)  # beams are sorted best first
    ar = np.arange(n)
    b_hyps = np.full((n, beams, l_out), -1, np.int64)
    b_score = np.full((n, beams), -np.inf)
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
