"""Decoding: greedy (as the paper) and beam search, both with or without the Filter, and
:func:`predict` over a whole split in batches.

Both work on any :class:`roadpred.models.base.SequenceModel`. With the Filter, step 1 is
restricted to successors of the last input segment and step ``t`` to successors of the output
of step ``t - 1`` (:class:`roadpred.nn.filter.SuccessorFilter`). Beam search with width 1 is
greedy decoding (one search, :func:`beam_search`).

How a step is scored (the same predictions as masking the full ``[B, V]`` log-softmax, tested):

* A :class:`~roadpred.models.base.Seq2SeqModel` decodes incrementally
  (``decoder_start`` / ``decoder_step``: the LSTM carries its state, the Transformers a key /
  value cache) and keeps the hidden state apart from its output layer. With the Filter only the
  successors' rows of the output layer are used (one dot product per (row, successor) pair,
  laid out ``[B, D]``, ``D`` the widest out-degree among the rows), and the log-softmax is over
  those successors, as the masked full row gives.
  Without the Filter (and for a dead end, whose row the Filter leaves unmasked) the logits are
  one ``[rows, V]`` matmul in chunks of :data:`FULL_CHUNK` rows; each row keeps only its ``k``
  best entries and its log-normaliser.
* Any other model gives full logits ``[B, V]`` through ``decode_step`` over the prefix; the
  Filter masks them.

Every row then carries its ``k`` best (token, log-probability) pairs, ``k`` the beam width
(and ``top_k`` at step 1): the next beam can only come from those.

Shapes: ``src [B, L_in]`` in; predictions ``[B, L_out]`` out.
"""

from __future__ import annotations

import contextlib
import inspect
import multiprocessing
import os
import warnings
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from roadpred._errors import ConfigError
from roadpred.models.base import Seq2SeqModel, SequenceModel, eval_mode
from roadpred.nn.filter import SuccessorFilter

#: rows per ``[rows, V]`` logits block when a step scores every segment
FULL_CHUNK = 512


@dataclass
class Decoded:
    """The result of decoding a batch.

    Attributes
    ----------
    pred
        ``[B, L_out]`` predicted segments.
    topk_first
        ``[B, k]`` the ``k`` best candidates of step 1 (after the Filter, when used); ``-1``
        where fewer than ``k`` segments are allowed.
    score
        ``[B]`` log-probability of ``pred`` under the (filtered) model.
    beams, beam_score
        ``[B, W, L_out]`` the final beams, best first, and ``[B, W]`` their log-probabilities
        (``W <= beam``; ``-inf`` for a beam that found no path).
    """

    pred: torch.Tensor
    topk_first: torch.Tensor
    score: torch.Tensor
    beams: torch.Tensor | None = None
    beam_score: torch.Tensor | None = None


def _best_of(
    logp: torch.Tensor, tokens: torch.Tensor | None, k: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` best entries of each row of ``logp [R, C]``, best first: ``(token [R, k],
    logp [R, k])`` (``tokens [R, C]`` names the columns; ``None``: the column is the token);
    ``k`` is capped at ``C``. Equal scores among the chosen keep the lower column first (for
    ``k = 1`` the first maximum, as ``argmax``)."""
    k = min(k, logp.shape[1])
    if k == 1:
        val, col = logp.max(dim=1, keepdim=True)
    else:
        val, col = logp.topk(k, dim=1)
        col, by_col = col.sort(dim=1)
        val = val.gather(1, by_col)
        order = (-val).sort(dim=1, stable=True).indices
        val, col = val.gather(1, order), col.gather(1, order)
    return (col if tokens is None else tokens.gather(1, col)), val


def _full_rows(
    model: Seq2SeqModel, hidden: torch.Tensor, k: int, normalise: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` best segments of every row over the whole network and their log-probabilities
    (``normalise=False``: their logits, which rank them alike and spare the ``[rows, V]``
    log-sum-exp, as costly as the matmul), ``[rows, V]`` logits in chunks of
    :data:`FULL_CHUNK` rows."""
    toks, vals = [], []
    for h in hidden.split(FULL_CHUNK):
        logits = model.project(h).float()
        tok, val = _best_of(logits, None, k)
        toks.append(tok)
        vals.append(val - torch.logsumexp(logits, dim=1, keepdim=True) if normalise else val)
    return torch.cat(toks), torch.cat(vals)


def _hidden_step(
    model: Seq2SeqModel,
    hidden: torch.Tensor,
    prev: torch.Tensor,
    filt: SuccessorFilter | None,
    k: int,
    normalise: bool,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(token [R, k'], logp [R, k'])`` of one step from the hidden states ``[R, d]``
    (``-1`` / ``-inf`` where a row has fewer than ``k'`` allowed segments)."""
    if filt is None:
        return _full_rows(model, hidden, k, normalise)
    v = filt.n_segments
    cand = filt.succ_table[prev]  # [R, D], padding == V (after the successors)
    valid = cand < v
    if cand.shape[0]:  # the widest row of these (D is the network's widest: 13 on Beijing)
        width = max(int(valid.sum(1).max()), 1)
        cand, valid = cand[:, :width], valid[:, :width]
    # only the (row, successor) pairs: a gather of [R, D, d] output rows was mostly padding
    rows, cols = valid.nonzero(as_tuple=True)
    seg = cand[rows, cols]
    val = (model.head.weight.index_select(0, seg) * hidden.index_select(0, rows)).sum(1)
    if model.head.bias is not None:
        val = val + model.head.bias.index_select(0, seg)
    logits = hidden.new_full(cand.shape, float("-inf"), dtype=torch.float32)
    logits[rows, cols] = val.float()
    tok, val = _best_of(torch.log_softmax(logits, dim=1), cand, k)
    tok = tok.masked_fill(val == float("-inf"), -1)
    dead = filt.dead_end[prev]
    if bool(dead.any()):  # the Filter leaves a dead end's row unmasked: every segment
        rows = dead.nonzero().squeeze(1)
        d_tok, d_val = _full_rows(model, hidden[rows], k, normalise=True)
        width = max(tok.shape[1], d_tok.shape[1])
        tok, val = _pad(tok, width, -1), _pad(val, width, float("-inf"))
        tok[rows] = _pad(d_tok, width, -1)
        val[rows] = _pad(d_val, width, float("-inf"))
    return tok, val


def _pad(x: torch.Tensor, width: int, fill: float) -> torch.Tensor:
    if x.shape[1] >= width:
        return x
    return torch.cat([x, x.new_full((x.shape[0], width - x.shape[1]), fill)], dim=1)


@torch.no_grad()
def beam_search(
    model: SequenceModel,
    src: torch.Tensor,
    *,
    l_out: int,
    beam: int,
    filt: SuccessorFilter | None = None,
    top_k: int = 5,
    scores: bool = True,
    width: torch.Tensor | None = None,
    best_only: bool = False,
) -> Decoded:
    """Keep the ``beam`` best partial sequences per example (sum of log-probabilities).

    With the Filter this is a constrained search over connected paths only. ``beam = 1`` is
    greedy decoding (:func:`greedy_decode`). ``scores=False`` (greedy only): ``score`` is
    NaN, which spares a full-network log-softmax per step without the Filter.

    ``width [B]`` (each ``<= beam``): example ``i`` keeps only its ``width[i]`` best; the
    others' scores are ``-inf`` after every step, so they never win and example ``i`` gets
    the beams of a search of width ``width[i]`` (searches of several widths in one batch,
    :func:`predict_with_topk`).

    A beam at score ``-inf`` (beyond ``width``, or one of the ``beam`` when fewer connected
    paths exist, e.g. after the first step at a junction with two successors) takes no model
    step: only the live beams' rows are decoded. Its sequence in ``beams`` is then arbitrary.

    ``best_only=True`` (``beam > 1``, a :class:`~roadpred.models.base.Seq2SeqModel`): only
    ``pred`` and ``score`` are wanted (``beams`` / ``beam_score`` are ``None``), so the last
    step decodes first the best beam of each example, and then only the beams whose score is
    above the best continuation found so far (:func:`_last_step_best_only`): the same best
    sequence and score as the full last step.
    """
    if beam < 1:
        raise ValueError(f"beam = {beam} is invalid: must be >= 1")
    b = src.shape[0]
    dev = src.device
    memory = model.encode(src)
    seq2seq = model if isinstance(model, Seq2SeqModel) else None
    state = seq2seq.decoder_start(memory, src) if seq2seq is not None else None
    src_w, prefix = src, src[:, :0]  # rows of the generic (full-logits) models
    prev = src[:, -1]
    score = torch.zeros(b, 1, device=dev)
    w_cur = 1  # live beams per example: only one before the first step
    # the flat beams [B * w_cur] that the model state holds, in order (None: all of them); a
    # beam at score -inf (fewer paths than beams, or beyond `width`) can never win, so it is
    # not scored: its row would only cost a model step
    live: torch.Tensor | None = None
    seqs = src[:, :0]
    topk_first = src.new_full((b, top_k), -1)
    for t in range(l_out):
        k = max(beam, top_k) if t == 0 else beam
        p = prev if live is None else prev.index_select(0, live)
        if seq2seq is not None and best_only and beam > 1 and t == l_out - 1 and t > 0:
            tok, lp = _last_step_best_only(seq2seq, state, prev, live, score, filt, k)
            live = None  # every flat beam has its row now
        elif seq2seq is not None:
            hidden, state = seq2seq.decoder_step(state, p)
            tok, lp = _hidden_step(seq2seq, hidden, p, filt, k, normalise=scores or beam > 1)
        else:
            pre = prefix if live is None else prefix.index_select(0, live)
            logits = model.decode_step(memory, src_w, pre)
            if filt is not None:
                logits = filt(logits, p)
            tok, lp = _best_of(torch.log_softmax(logits.float(), dim=-1), None, k)
        if live is not None:  # the other beams: no segment, -inf
            tok = tok.new_full((b * w_cur, tok.shape[1]), -1).index_copy_(0, live, tok)
            lp = lp.new_full((b * w_cur, lp.shape[1]), float("-inf")).index_copy_(0, live, lp)
        if t == 0:
            first = tok[:, :top_k].masked_fill(lp[:, :top_k] == float("-inf"), -1)
            topk_first[:, : first.shape[1]] = first
        c = tok.shape[1]
        total = (score.unsqueeze(2) + lp.view(b, w_cur, c)).view(b, w_cur * c)
        w_new = min(beam, w_cur * c)
        top_idx, top_score = _best_of(total, None, w_new)  # [B, W]
        if width is not None:
            beyond = torch.arange(w_new, device=dev).unsqueeze(0) >= width.unsqueeze(1)
            top_score = top_score.masked_fill(beyond, float("-inf"))
        rows = (torch.arange(b, device=dev).unsqueeze(1) * w_cur + top_idx // c).reshape(-1)
        # -1: no segment (a beam padded with a -inf score when fewer paths exist); it never wins
        prev = tok.view(b, w_cur * c).gather(1, top_idx).reshape(-1).clamp(min=0)
        seqs = torch.cat([seqs.index_select(0, rows), prev.unsqueeze(1)], dim=1)
        score = top_score
        prefix = seqs
        if t + 1 < l_out and beam > 1:  # greedy: rows == arange(B), nothing to reorder
            alive = score.reshape(-1) > float("-inf")
            new_live = None if bool(alive.all()) else alive.nonzero().squeeze(1)
            keep = rows if new_live is None else rows.index_select(0, new_live)
            if live is not None:  # parents of live beams are live: their row in the state
                at = torch.full((b * w_cur,), -1, dtype=torch.int64, device=dev)
                at[live] = torch.arange(len(live), device=dev)
                keep = at.index_select(0, keep)
            if seq2seq is not None:
                state = seq2seq.select(state, keep)
            else:
                memory = model.select(memory, keep)
                src_w = src_w.index_select(0, keep)
            live = new_live
        w_cur = w_new
    # beams are sorted best-first
    best = score[:, 0] if scores or beam > 1 else torch.full_like(score[:, 0], float("nan"))
    beams = seqs.view(b, w_cur, l_out)
    if best_only and beam > 1:  # the other final beams may lack continuations never scored
        return Decoded(beams[:, 0], topk_first, best)
    return Decoded(beams[:, 0], topk_first, best, beams, score)


def _last_step_best_only(
    model: Seq2SeqModel,
    state: Any,
    prev: torch.Tensor,
    live: torch.Tensor | None,
    score: torch.Tensor,
    filt: SuccessorFilter | None,
    k: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The last step of a beam search that wants only the best sequence: ``(token, logp)``
    ``[B * W, k']`` of every flat beam (``prev [B * W]``, scores ``score [B, W]`` best first,
    the model state holding the rows ``live``, all when ``None``), where a beam that cannot
    give the best sequence has ``-1`` / ``-inf`` and takes no model step.

    Exact: a log-probability is ``<= 0`` (also in float: ``x - logsumexp(x)`` with
    ``logsumexp(x) >= max(x)``), so every continuation of beam ``j`` scores ``<= score[j]``;
    once the best beam's best continuation scores ``s``, a beam with ``score[j] <= s`` cannot
    beat it (at ``=`` the tie goes to the lower column, the best beam's), and only the beams
    above ``s`` are decoded (few: ``s`` is near the best beam's score when the model is sure).
    """
    b, w = score.shape
    dev = prev.device
    ids = torch.arange(b * w, device=dev) if live is None else live  # flat beam of each row
    flat = score.reshape(-1)
    first = (ids % w == 0).nonzero().squeeze(1)  # rows (of the state) of the best beams
    parts: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []
    for rows in (first, None):
        if rows is None:  # the beams that can still beat the best continuation so far
            bound = torch.full((b,), float("-inf"), device=dev)
            bound[ids[first] // w] = flat[ids[first]] + parts[0][2][:, 0]
            rows = ((ids % w != 0) & (flat[ids] > bound[ids // w])).nonzero().squeeze(1)
            if len(rows) == 0:
                break
        p = prev.index_select(0, ids.index_select(0, rows))
        hidden, _ = model.decoder_step(model.select(state, rows), p)
        tok, lp = _hidden_step(model, hidden, p, filt, k, normalise=True)
        parts.append((ids.index_select(0, rows), tok, lp))
    width = max(tok.shape[1] for _, tok, _ in parts)
    tok = prev.new_full((b * w, width), -1)
    lp = score.new_full((b * w, width), float("-inf"))
    for at, t_part, l_part in parts:
        tok.index_copy_(0, at, _pad(t_part, width, -1))
        lp.index_copy_(0, at, _pad(l_part, width, float("-inf")))
    return tok, lp


def greedy_decode(
    model: SequenceModel,
    src: torch.Tensor,
    *,
    l_out: int,
    filt: SuccessorFilter | None = None,
    top_k: int = 5,
    scores: bool = True,
) -> Decoded:
    """Pick the most likely segment at each of ``l_out`` steps (the paper's decoding)."""
    return beam_search(model, src, l_out=l_out, beam=1, filt=filt, top_k=top_k, scores=scores)


def decode(
    model: SequenceModel,
    src: torch.Tensor,
    *,
    l_out: int,
    beam: int = 1,
    filt: SuccessorFilter | None = None,
    top_k: int = 5,
    scores: bool = True,
    best_only: bool = False,
) -> Decoded:
    """Greedy decoding for ``beam == 1``, beam search otherwise (``best_only``: see
    :func:`beam_search`)."""
    return beam_search(
        model, src, l_out=l_out, beam=beam, filt=filt, top_k=top_k, scores=scores,
        best_only=best_only,
    )  # fmt: skip


def predict(
    model: SequenceModel,
    src: npt.NDArray[np.int64],
    *,
    l_out: int,
    filt: SuccessorFilter | None = None,
    beam: int = 1,
    batch_size: int = 500,
    device: torch.device | str = "cpu",
    top_k: int = 5,
    side: dict[str, npt.NDArray[Any]] | None = None,
    workers: int = 1,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """Decode every row of ``src [N, L_in]``: ``(pred [N, L_out], topk_first [N, top_k])``.

    ``side``: per-window arrays beside the path (``vehicle``, ``time``, ``fix``, ``prefix``),
    passed to a model's ``predict_fast`` that takes them (the successor model); other models
    ignore them.
    Without a fast path each distinct row of ``src`` is decoded once (``batch_size`` distinct
    rows per batch) and its result copied to its repeats (a third of the T-Drive test windows
    repeat another one's input).

    ``workers`` (models without a fast path, on CPU): the batches are decoded by that many
    forked processes (:func:`decode_workers`; ``0``: its choice), each with
    ``torch.get_num_threads() // workers`` torch threads (at least one; this process too, for
    what it computes before the fork), the results gathered in order. Every batch holds the
    rows it holds in one process, so the predictions are those of one process with that many
    threads, to the bit.
    """
    if isinstance(model, torch.nn.Module):
        model.eval()
    # models that decode over candidate sets: the successor model, the Markov chain
    fast = getattr(model, "predict_fast", None)
    filtered = filt is not None or getattr(model, "structural_filter", False)
    if fast is not None and (filtered or getattr(model, "unfiltered_fast", False)):
        params = inspect.signature(fast).parameters
        kw: dict[str, Any] = {k: v for k, v in (side or {}).items() if k in params}
        if not filtered:
            kw["filtered"] = False
        try:
            pred, top = fast(np.asarray(src, np.int64), l_out=l_out, beam=beam, top_k=top_k, **kw)
            return np.asarray(pred, np.int64), np.asarray(top, np.int64)
        except NotImplementedError:
            pass
    if len(src) == 0:
        return np.zeros((0, l_out), np.int64), np.zeros((0, top_k), np.int64)
    # a window's prediction depends on its input only: each distinct input is decoded once
    uniq, inverse = np.unique(np.asarray(src, np.int64), axis=0, return_inverse=True)
    every = torch.as_tensor(uniq, dtype=torch.int64, device=device)
    batches = every.split(batch_size)
    n_proc = decode_workers(workers, len(batches), device)
    job = _Job(model, batches, {"l_out": l_out, "beam": beam, "filt": filt, "top_k": top_k})
    decoding = getattr(model, "decoding", None)
    threads = torch.get_num_threads()
    per_proc = max(1, threads // n_proc)
    try:
        # with workers, this process too computes on their share of the threads (a second
        # intra-op thread on a busy machine mostly waits): the same as one process with it
        torch.set_num_threads(per_proc)
        # (STATVTPred's spatial table is computed here, once: forked workers inherit it)
        with torch.inference_mode(), decoding(every) if decoding else contextlib.nullcontext():
            if n_proc == 1:
                outs = [job.run(i) for i in range(len(batches))]
            else:
                outs = _run_forked(job, n_proc, per_proc)
    finally:
        torch.set_num_threads(threads)
    inverse = inverse.reshape(-1)
    pred = np.concatenate([p for p, _ in outs]).astype(np.int64)
    top = np.concatenate([t for _, t in outs]).astype(np.int64)
    return pred[inverse], top[inverse]


def usable_cores() -> int:
    """The CPU cores this process may run on."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def decode_workers(requested: int, n_batches: int, device: torch.device | str) -> int:
    """How many processes :func:`predict` decodes ``n_batches`` batches with.

    ``requested = 0`` (the choice): as many as torch has threads (the CPU it is given, the
    cores by default), spent as one-thread processes instead of intra-op threads (which wait
    for each other), at most one per batch; 1 off the CPU, without ``fork`` or inside a
    daemonic process. ``requested >= 1``: that many, at most one per batch (a
    :class:`~roadpred._errors.ConfigError` for more than one off the CPU or without ``fork``).
    """
    if requested < 0:
        raise ConfigError.invalid("workers", requested, ">= 0 (0: the choice)")
    on_cpu = torch.device(device).type == "cpu"
    can_fork = "fork" in multiprocessing.get_all_start_methods()
    if requested == 0:
        if not on_cpu or not can_fork or multiprocessing.current_process().daemon:
            return 1
        requested = torch.get_num_threads()
    elif requested > 1 and not (on_cpu and can_fork):
        where = f"device {device}" if not on_cpu else "this platform (no fork)"
        raise ConfigError(
            f"--workers {requested}: decoding in several processes needs the CPU and fork; "
            f"not on {where} (use --workers 1)"
        )
    return max(1, min(requested, n_batches))


@dataclass
class _Job:
    """The batches :func:`predict` decodes and how (what forked workers inherit)."""

    model: SequenceModel
    batches: tuple[torch.Tensor, ...]
    kwargs: dict[str, Any]

    def run(self, i: int) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
        """``(pred, topk_first)`` of batch ``i``."""
        with torch.inference_mode():
            out = decode(self.model, self.batches[i], scores=False, best_only=True, **self.kwargs)
        return out.pred.cpu().numpy(), out.topk_first.cpu().numpy()


#: the job of the forked decoding workers, set in the parent just before the fork (they
#: inherit it: only batch numbers and results travel)
_FORKED: _Job | None = None


def _forked_batch(i: int) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    assert _FORKED is not None
    return _FORKED.run(i)


def _run_forked(
    job: _Job, n_proc: int, threads: int
) -> list[tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]]:
    """Every batch of ``job`` decoded by ``n_proc`` forked processes of ``threads`` torch
    threads, each taking the next batch as it finishes one (a process slowed by other jobs
    takes fewer), results in order."""
    global _FORKED
    _FORKED = job
    try:
        # a fork child runs only torch ops on one thread each (or the threads it is given),
        # which is what torch's DataLoader workers do too; Python 3.12+ warns of fork in a
        # process with threads (torch's own pool) whatever runs after it
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", "This process .* is multi-threaded, use of fork")
            with ProcessPoolExecutor(
                n_proc,
                mp_context=multiprocessing.get_context("fork"),
                initializer=torch.set_num_threads,
                initargs=(threads,),
            ) as pool:
                return list(pool.map(_forked_batch, range(len(job.batches))))
    finally:
        _FORKED = None


def predict_topk(
    model: SequenceModel,
    src: npt.NDArray[np.int64],
    *,
    l_out: int,
    k: int,
    filt: SuccessorFilter | None = None,
    batch_size: int = 500,
    device: torch.device | str = "cpu",
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
    """The ``k`` most likely continuations of every row of ``src [N, L_in]``: the final beams
    of :func:`beam_search` with width ``k``, best first, and their log-probabilities (``paths
    [N, k, L_out]``, ``logp [N, k]``; ``-inf`` where fewer than ``k`` paths exist)."""
    if isinstance(model, torch.nn.Module):
        model.eval()
    paths = np.full((len(src), k, l_out), -1, np.int64)
    logp = np.full((len(src), k), -np.inf)
    every = torch.as_tensor(np.asarray(src), dtype=torch.int64, device=device)
    with torch.inference_mode():
        for i, s in zip(range(0, len(src), batch_size), every.split(batch_size), strict=True):
            out = beam_search(model, s, l_out=l_out, beam=k, filt=filt, top_k=1)
            assert out.beams is not None and out.beam_score is not None
            w = out.beams.shape[1]
            paths[i : i + len(s), :w] = out.beams.cpu().numpy()
            logp[i : i + len(s), :w] = out.beam_score.cpu().numpy()
    return paths, logp


@dataclass
class TopK:
    """What :func:`predict_with_topk` returns: ``best [N, L_out]`` (what :func:`predict`
    predicts with the same ``beam``) and its log-probability ``best_logp [N]``; ``paths [N, k,
    L_out]`` and ``logp [N, k]``: the final beams of a width-``k`` search, best first (``-inf``
    where fewer than ``k`` paths exist)."""

    best: npt.NDArray[np.int64]
    best_logp: npt.NDArray[np.float64]
    paths: npt.NDArray[np.int64]
    logp: npt.NDArray[np.float64]


def predict_with_topk(
    model: SequenceModel,
    src: npt.NDArray[np.int64],
    *,
    l_out: int,
    k: int,
    beam: int = 1,
    filt: SuccessorFilter | None = None,
    batch_size: int = 500,
    device: torch.device | str = "cpu",
) -> TopK:
    """:func:`predict`'s prediction with ``beam`` and the ``k`` most likely continuations of
    every row of ``src [N, L_in]``, in one search where the model allows (one model step per
    position serves both searches; each keeps its own hypotheses):

    * a model with a candidate-set search (``predict_fast_search``: the Markov chain, the
      successor model): that search, the one :func:`predict` runs, with the width-``k`` beams
      carried along;
    * any other model without a fast path: :func:`beam_search` over the windows twice (widths
      ``beam`` and ``k``, ``width=``) in one batch, or once when ``beam == k``;
    * a model with a fast path but no ``predict_fast_search`` (none today): :func:`predict`,
      then :func:`predict_topk` (the top-1's probability from the beams or :func:`path_logp`).

    (The top-1 search scores log-probabilities here where :func:`predict`'s greedy one ranks
    raw logits over every segment without the Filter or at a dead end: the same order, up to
    two logits that round to one log-probability.)
    """
    if isinstance(model, torch.nn.Module):
        eval_mode(model)
    src = np.asarray(src, np.int64)
    filtered = filt is not None or getattr(model, "structural_filter", False)
    search = getattr(model, "predict_fast_search", None)
    if search is not None and (filtered or getattr(model, "unfiltered_fast", False)):
        kw = {} if filtered else {"filtered": False}
        try:
            out = search(src, l_out=l_out, beam=beam, top_k=1, beams=k, **kw)
            return TopK(out.pred, out.score, out.beams, out.beam_score)
        except NotImplementedError:
            pass
    elif getattr(model, "predict_fast", None) is not None:
        best, _ = predict(
            model, src, l_out=l_out, filt=filt, beam=beam, batch_size=batch_size, device=device
        )
        paths, logp = predict_topk(
            model, src, l_out=l_out, k=k, filt=filt, batch_size=batch_size, device=device
        )
        same = (paths == best[:, None, :]).all(axis=2) & np.isfinite(logp)
        found = same.any(axis=1)
        best_lp = np.where(same, logp, 0.0).sum(axis=1)
        if not found.all():
            miss = np.flatnonzero(~found)
            best_lp[miss] = path_logp(model, src[miss], best[miss], filt=filt, device=device)
        return TopK(best, best_lp, paths, logp)
    n_all, w = len(src), max(beam, k)
    best = np.zeros((n_all, l_out), np.int64)
    best_lp = np.full(n_all, -np.inf)
    paths = np.full((n_all, k, l_out), -1, np.int64)
    logp = np.full((n_all, k), -np.inf)
    every = torch.as_tensor(src, dtype=torch.int64, device=device)
    decoding = getattr(model, "decoding", None)
    with torch.inference_mode(), decoding(every) if decoding else contextlib.nullcontext():
        for i, s in zip(range(0, n_all, batch_size), every.split(batch_size), strict=True):
            n, rows = len(s), slice(i, i + len(s))
            if beam == k:
                out = beam_search(model, s, l_out=l_out, beam=k, filt=filt, top_k=1)
                a = b = slice(0, n)
            else:  # the rows twice: the first n keep `beam` beams, the others `k`
                width = torch.tensor([beam] * n + [k] * n, device=s.device)
                two = torch.cat([s, s])
                out = beam_search(model, two, l_out=l_out, beam=w, filt=filt, top_k=1, width=width)
                a, b = slice(0, n), slice(n, 2 * n)
            assert out.beams is not None and out.beam_score is not None
            beams, score = out.beams.cpu().numpy(), out.beam_score.cpu().numpy()
            best[rows], best_lp[rows] = beams[a, 0], score[a, 0]
            kk = min(k, beams.shape[1])
            paths[rows, :kk], logp[rows, :kk] = beams[b, :kk], score[b, :kk]
    return TopK(best, best_lp, paths, logp)


@torch.no_grad()
def path_logp(
    model: SequenceModel,
    src: npt.NDArray[np.int64],
    paths: npt.NDArray[np.int64],
    *,
    filt: SuccessorFilter | None = None,
    device: torch.device | str = "cpu",
) -> npt.NDArray[np.float64]:
    """Log-probability ``[N]`` of each continuation ``paths [N, L_out]`` of ``src [N, L_in]``
    under the (filtered) model, step by step as :func:`beam_search` scores it (``-inf`` for a
    path the Filter forbids)."""
    if isinstance(model, torch.nn.Module):
        model.eval()
    s = torch.as_tensor(np.asarray(src), dtype=torch.int64, device=device)
    p = torch.as_tensor(np.asarray(paths), dtype=torch.int64, device=device)
    memory = model.encode(s)
    total = torch.zeros(len(s), dtype=torch.float64, device=device)
    for t in range(p.shape[1]):
        logits = model.decode_step(memory, s, p[:, :t])
        if filt is not None:
            logits = filt(logits, s[:, -1] if t == 0 else p[:, t - 1])
        lp = torch.log_softmax(logits.float(), dim=-1)
        total += lp.gather(1, p[:, t : t + 1]).squeeze(1).double()
    return total.cpu().numpy()
