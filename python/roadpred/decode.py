"""Decoding: greedy (as the paper) and beam search, both with or without the Filter, and
:func:`predict` over a whole split in batches.

Both work on any :class:`roadpred.models.base.SequenceModel`. With the Filter, step 1 is
restricted to successors of the last input segment and step ``t`` to successors of the output
of step ``t - 1`` (:class:`roadpred.nn.filter.SuccessorFilter`). Beam search with width 1 is
greedy decoding (tested).

Shapes: ``src [B, L_in]`` in; predictions ``[B, L_out]`` out.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from typing import Any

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
    """

    pred: torch.Tensor
    topk_first: torch.Tensor
    score: torch.Tensor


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
    pred = prefix.view(b, beam, l_out)[:, 0]
    return Decoded(pred, topk_first, score.view(b, beam)[:, 0])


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
    side: dict[str, npt.NDArray[Any]] | None = None,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """Decode every row of ``src [N, L_in]``: ``(pred [N, L_out], topk_first [N, top_k])``.

    ``side``: per-window arrays beside the path (``vehicle``, ``time``), passed to a model's
    ``predict_fast`` that takes them (the successor model); other models ignore them.
    """
    if isinstance(model, torch.nn.Module):
        model.eval()
    # models that decode over candidate sets: the successor model, the Markov chain with the Filter
    fast = getattr(model, "predict_fast", None)
    if fast is not None and (filt is not None or getattr(model, "structural_filter", False)):
        params = inspect.signature(fast).parameters
        kw = {k: v for k, v in (side or {}).items() if k in params}
        try:
            pred, top = fast(np.asarray(src, np.int64), l_out=l_out, beam=beam, top_k=top_k, **kw)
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
