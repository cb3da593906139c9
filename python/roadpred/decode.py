"""Decoding: greedy (as the paper) and beam search, both with or without the Filter, and
:func:`predict` over a whole split in batches.

Both work on any :class:`roadpred.models.base.SequenceModel`. With the Filter, step 1 is
restricted to successors of the last input segment and step ``t`` to successors of the output
of step ``t - 1`` (:class:`roadpred.nn.filter.SuccessorFilter`). Beam search with width 1 is
greedy decoding (tested).

Shapes: ``src [B, L_in]`` in; predictions ``[B, L_out]`` out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import torch

from roadpred.models.base import SequenceModel
from roadpred.nn.filter import SuccessorFilter


@dataclass
class Decoded:
    """The result of decoding a batch.

    Attributes
    ----------
    pred
        ``[B, L_out]`` predicted segments.
    topk_first
        ``[B, k]`` the ``k`` best candidates of step 1 (after the Filter, when used).
    score
        ``[B]`` log-probability of ``pred`` under the (filtered) model.
    beams, beam_score
        Beam search only: ``[B, beam, L_out]`` the final beams, best first, and ``[B, beam]``
        their log-probabilities (``-inf`` for a beam that found no path).
    """

    pred: torch.Tensor
    topk_first: torch.Tensor
    score: torch.Tensor
    beams: torch.Tensor | None = None
    beam_score: torch.Tensor | None = None


def _step_logits(
    model: SequenceModel,
    memory: object,
    src: torch.Tensor,
    prefix: torch.Tensor,
    filt: SuccessorFilter | None,
) -> torch.Tensor:
    logits = model.decode_step(memory, src, prefix)
    if filt is not None:
        prev = src[:, -1] if prefix.shape[1] == 0 else prefix[:, -1]
        logits = filt(logits, prev)
    return logits


@torch.no_grad()
def greedy_decode(
    model: SequenceModel,
    src: torch.Tensor,
    *,
    l_out: int,
    filt: SuccessorFilter | None = None,
    top_k: int = 5,
) -> Decoded:
    """Pick the most likely segment at each of ``l_out`` steps (the paper's decoding)."""
    memory = model.encode(src)
    prefix = src.new_zeros((src.shape[0], 0))
    score = torch.zeros(src.shape[0], device=src.device)
    topk_first = src.new_zeros((src.shape[0], 0))
    for t in range(l_out):
        logp = torch.log_softmax(_step_logits(model, memory, src, prefix, filt).float(), -1)
        if t == 0:
            topk_first = logp.topk(min(top_k, logp.shape[1]), dim=-1).indices
        best = logp.argmax(-1)
        score = score + logp.gather(1, best.unsqueeze(1)).squeeze(1)
        prefix = torch.cat([prefix, best.unsqueeze(1)], dim=1)
    return Decoded(prefix, topk_first, score)


@torch.no_grad()
def beam_search(
    model: SequenceModel,
    src: torch.Tensor,
    *,
    l_out: int,
    beam: int,
    filt: SuccessorFilter | None = None,
    top_k: int = 5,
) -> Decoded:
    """Keep the ``beam`` best partial sequences per example (sum of log-probabilities).

    With the Filter this is a constrained search over connected paths only. ``beam = 1`` gives
    exactly :func:`greedy_decode`.
    """
    if beam < 1:
        raise ValueError(f"beam = {beam} is invalid: must be >= 1")
    b = src.shape[0]
    memory = model.encode(src)
    index = torch.arange(b, device=src.device).repeat_interleave(beam)
    memory = model.select(memory, index)
    src_w = src.index_select(0, index)  # [B*W, L_in]
    prefix = src.new_zeros((b * beam, 0))
    # only the first beam of each example is alive at the start
    score = torch.full((b, beam), float("-inf"), device=src.device)
    score[:, 0] = 0.0
    score = score.reshape(-1)
    topk_first = src.new_zeros((b, 0))
    for t in range(l_out):
        logp = torch.log_softmax(_step_logits(model, memory, src_w, prefix, filt).float(), -1)
        v = logp.shape[1]
        if t == 0:
            topk_first = logp.view(b, beam, v)[:, 0].topk(min(top_k, v), dim=-1).indices
        total = (score.unsqueeze(1) + logp).view(b, beam * v)
        top_score, top_idx = total.topk(beam, dim=-1)  # [B, W]
        src_beam = torch.div(top_idx, v, rounding_mode="floor")
        token = top_idx % v
        rows = (torch.arange(b, device=src.device).unsqueeze(1) * beam + src_beam).reshape(-1)
        prefix = torch.cat([prefix.index_select(0, rows), token.reshape(-1, 1)], dim=1)
        score = top_score.reshape(-1)
    # beams are sorted best-first by topk
    beams = prefix.view(b, beam, l_out)
    scores = score.view(b, beam)
    return Decoded(beams[:, 0], topk_first, scores[:, 0], beams, scores)


def decode(
    model: SequenceModel,
    src: torch.Tensor,
    *,
    l_out: int,
    beam: int = 1,
    filt: SuccessorFilter | None = None,
    top_k: int = 5,
) -> Decoded:
    """Greedy decoding for ``beam == 1``, beam search otherwise."""
    if beam == 1:
        return greedy_decode(model, src, l_out=l_out, filt=filt, top_k=top_k)
    return beam_search(model, src, l_out=l_out, beam=beam, filt=filt, top_k=top_k)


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
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """Decode every row of ``src [N, L_in]``: ``(pred [N, L_out], topk_first [N, top_k])``."""
    if isinstance(model, torch.nn.Module):
        model.eval()
    # models that decode over candidate sets: the successor model, the Markov chain with the Filter
    fast = getattr(model, "predict_fast", None)
    if fast is not None and (filt is not None or getattr(model, "structural_filter", False)):
        try:
            pred, top = fast(np.asarray(src, np.int64), l_out=l_out, beam=beam, top_k=top_k)
            return np.asarray(pred, np.int64), np.asarray(top, np.int64)
        except NotImplementedError:
            pass
    preds, tops = [], []
    for i in range(0, len(src), batch_size):
        s = torch.as_tensor(src[i : i + batch_size], dtype=torch.int64, device=device)
        out = decode(model, s, l_out=l_out, beam=beam, filt=filt, top_k=top_k)
        preds.append(out.pred.cpu().numpy())
        tops.append(out.topk_first.cpu().numpy())
    if not preds:
        return np.zeros((0, l_out), np.int64), np.zeros((0, top_k), np.int64)
    return np.concatenate(preds).astype(np.int64), np.concatenate(tops).astype(np.int64)


def _candidate_step(model: SequenceModel, filt: SuccessorFilter | None) -> object | None:
    """The candidate-set step function :func:`predict` decodes with, or None (generic path)."""
    if filt is None and not getattr(model, "structural_filter", False):
        return None
    make = getattr(model, "candidate_step", None)
    if make is None:
        return None
    try:
        return make()
    except NotImplementedError:
        return None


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
    """The ``k`` most likely continuations of every row of ``src [N, L_in]`` (the final beams
    of a width-``k`` beam search, best first) and their log-probabilities: ``(paths [N, k,
    L_out], logp [N, k])``, ``logp = -inf`` where fewer than ``k`` paths exist. The same search
    as :func:`predict` with ``beam = k`` (the candidate-set path where :func:`predict` takes
    it), so ``paths[:, 0]`` is its prediction unless the model's own decoder is MBR."""
    from roadpred.candidates import candidate_beams

    if isinstance(model, torch.nn.Module):
        model.eval()
    step = _candidate_step(model, filt)
    if step is not None:
        return candidate_beams(step, np.asarray(src, np.int64), l_out=l_out, width=k)  # type: ignore[arg-type]
    paths = np.full((len(src), k, l_out), -1, np.int64)
    logp = np.full((len(src), k), -np.inf)
    for i in range(0, len(src), batch_size):
        s = torch.as_tensor(src[i : i + batch_size], dtype=torch.int64, device=device)
        out = beam_search(model, s, l_out=l_out, beam=k, filt=filt, top_k=1)
        assert out.beams is not None and out.beam_score is not None
        paths[i : i + len(s)] = out.beams.cpu().numpy()
        logp[i : i + len(s)] = out.beam_score.cpu().numpy()
    return paths, logp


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
    under the model as :func:`predict` decodes it (``-inf`` for a path it cannot produce)."""
    if isinstance(model, torch.nn.Module):
        model.eval()
    src = np.asarray(src, np.int64)
    paths = np.asarray(paths, np.int64)
    total = np.zeros(len(src))
    step = _candidate_step(model, filt)
    if step is not None:
        for t in range(paths.shape[1]):
            cand, lp = step(np.concatenate([src, paths[:, :t]], axis=1))  # type: ignore[operator]
            hit = cand == paths[:, t : t + 1]
            total += np.where(hit.any(axis=1), np.where(hit, lp, 0.0).sum(axis=1), -np.inf)
        return total
    s = torch.as_tensor(src, dtype=torch.int64, device=device)
    p = torch.as_tensor(paths, dtype=torch.int64, device=device)
    memory = model.encode(s)
    for t in range(p.shape[1]):
        logp = torch.log_softmax(_step_logits(model, memory, s, p[:, :t], filt).float(), -1)
        total += logp.gather(1, p[:, t : t + 1]).squeeze(1).cpu().numpy()
    return total
