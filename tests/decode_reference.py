"""The reference decoding: ``roadpred.decode`` as it was before the fast path (main at
ae4d10b, verbatim but for the names), kept as the specification the fast path is tested
against (tests/test_decode.py) and as the baseline of benchmarks/bench_decode.py.

At every step it runs the model over the whole prefix (``decode_step``), masks the full
``[B, V]`` row with the Filter, log-softmaxes it and takes the best ``beam`` of ``beam x V``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from roadpred.decode import Decoded
from roadpred.models.base import SequenceModel
from roadpred.nn.filter import SuccessorFilter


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


def reference_predict(
    model: SequenceModel,
    src: npt.NDArray[np.int64],
    *,
    l_out: int,
    filt: SuccessorFilter | None = None,
    beam: int = 1,
    batch_size: int = 500,
    top_k: int = 5,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """``roadpred.decode.predict`` of main for the models without ``predict_fast``."""
    if isinstance(model, torch.nn.Module):
        model.eval()
    preds, tops = [], []
    for i in range(0, len(src), batch_size):
        s = torch.as_tensor(src[i : i + batch_size], dtype=torch.int64)
        if beam == 1:
            out = greedy_decode(model, s, l_out=l_out, filt=filt, top_k=top_k)
        else:
            out = beam_search(model, s, l_out=l_out, beam=beam, filt=filt, top_k=top_k)
        preds.append(out.pred.numpy())
        tops.append(out.topk_first.numpy())
    return np.concatenate(preds).astype(np.int64), np.concatenate(tops).astype(np.int64)


def two_searches(
    model: SequenceModel,
    src: npt.NDArray[np.int64],
    *,
    l_out: int,
    k: int,
    beam: int,
    filt: SuccessorFilter | None,
) -> tuple[Any, Any, Any, Any]:
    """The service's decoding before :func:`roadpred.decode.predict_with_topk` (main at
    1318f88, ``Predictor.forecast``): ``decode.predict`` for the top-1, then a second search,
    ``decode.predict_topk``, for the width-``k`` beams; the top-1's log-probability from the
    beams or ``decode.path_logp``. ``(best, best_logp, paths, logp)``."""
    from roadpred.decode import path_logp, predict, predict_topk

    best, _ = predict(model, src, l_out=l_out, filt=filt, beam=beam, top_k=1)
    paths, logp = predict_topk(model, src, l_out=l_out, k=k, filt=filt)
    same = (paths == best[:, None, :]).all(axis=2) & np.isfinite(logp)
    found = same.any(axis=1)
    best_lp = np.where(found, np.where(same, logp, 0.0).sum(axis=1), np.nan)
    if not found.all():
        miss = np.flatnonzero(~found)
        best_lp[miss] = path_logp(model, src[miss], best[miss], filt=filt)
    return best, best_lp, paths, logp
