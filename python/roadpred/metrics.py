"""Metrics of next-segment prediction (paper section IV-C).

* AMR (average match rate): ``100 / (N_t * L_out) * sum_i sum_j [v'_ij == v_ij]``.
* DE (distance error): ``100 / (N_t * L_out) * sum_i Edit(P'_i, P_i)``, the Levenshtein
  distance between predicted and true segment sequences (rapidfuzz, on integer sequences).

Both in percent, as the paper reports them. Also: per-position accuracy, top-k accuracy of the
first output step, the share of predicted sequences that are connected paths (each segment a
successor of the one before, the first of the last input segment), and AMR / DE apart for the
windows whose input sequence the model saw in training and those it did not
(:func:`context_breakdown`): on dense taxi data most test inputs recur verbatim in training, where a
lookup table (the Markov chain) is hard to beat, so the unseen part is where models differ.

Pure numpy (no torch): training, evaluation and the experiments all score with these.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
from rapidfuzz import process
from rapidfuzz.distance import Levenshtein

from roadpred.dataset import rows_in
from roadpred.segment_graph import SegmentGraph

__all__ = [
    "adjacent_in",
    "amr",
    "connected_share",
    "context_breakdown",
    "de",
    "edit_distances",
    "per_position_accuracy",
    "sequence_metrics",
    "topk_accuracy",
]


def _check_shapes(pred: npt.ArrayLike, true: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    p, t = np.asarray(pred), np.asarray(true)
    if p.ndim != 2 or p.shape != t.shape:
        raise ValueError(f"pred {p.shape} and true {t.shape} must both be [N, L_out]")
    return p, t


def amr(pred: npt.ArrayLike, true: npt.ArrayLike) -> float:
    """Average match rate in % (paper Eq. 12): position-wise matches / (N * L_out)."""
    p, t = _check_shapes(pred, true)
    if p.size == 0:
        return float("nan")
    return 100.0 * float((p == t).sum()) / p.size


def edit_distances(pred: npt.ArrayLike, true: npt.ArrayLike) -> npt.NDArray[np.int64]:
    """Levenshtein distance of each predicted row to its true row (``[N]``)."""
    p, t = _check_shapes(pred, true)
    if len(p) == 0:
        return np.zeros(0, dtype=np.int64)
    d = process.cpdist(p.tolist(), t.tolist(), scorer=Levenshtein.distance, workers=1)
    return np.asarray(d, dtype=np.int64)


def de(pred: npt.ArrayLike, true: npt.ArrayLike) -> float:
    """Distance error in % (paper Eq. 11): sum of edit distances / (N * L_out)."""
    p, _ = _check_shapes(pred, true)
    if p.size == 0:
        return float("nan")
    return 100.0 * float(edit_distances(pred, true).sum()) / p.size


def per_position_accuracy(pred: npt.ArrayLike, true: npt.ArrayLike) -> list[float]:
    """Accuracy in % at each output position ``1 .. L_out``."""
    p, t = _check_shapes(pred, true)
    return [100.0 * float(x) for x in (p == t).mean(axis=0)] if len(p) else []


def topk_accuracy(
    topk_first: npt.ArrayLike, true_first: npt.ArrayLike, ks: tuple[int, ...] = (1, 3, 5)
) -> dict[str, float]:
    """Top-k accuracy in % of the first output step, from the ranked candidates ``[N, K]``."""
    cand, t = np.asarray(topk_first), np.asarray(true_first)
    out = {}
    for k in ks:
        if k <= cand.shape[1] and len(t):
            out[f"top{k}"] = 100.0 * float((cand[:, :k] == t[:, None]).any(axis=1).mean())
    return out


def connected_share(pred: npt.ArrayLike, src: npt.ArrayLike, graph: SegmentGraph) -> float:
    """Share in % of predicted sequences that are connected paths continuing ``src``."""
    p, s = np.asarray(pred, dtype=np.int64), np.asarray(src, dtype=np.int64)
    if len(p) == 0:
        return float("nan")
    seq = np.concatenate([s[:, -1:], p], axis=1)
    ok = graph.is_successor(seq[:, :-1].ravel(), seq[:, 1:].ravel()).reshape(p.shape)
    return 100.0 * float(ok.all(axis=1).mean())


def sequence_metrics(
    pred: npt.ArrayLike,
    true: npt.ArrayLike,
    *,
    src: npt.ArrayLike | None = None,
    graph: SegmentGraph | None = None,
    topk_first: npt.ArrayLike | None = None,
) -> dict[str, Any]:
    """AMR, DE, per-position accuracy and, when given the inputs, top-k and connectivity."""
    p, t = _check_shapes(pred, true)
    out: dict[str, Any] = {
        "n_windows": len(p),
        "amr": amr(p, t),
        "de": de(p, t),
        "per_position_accuracy": per_position_accuracy(p, t),
    }
    if topk_first is not None:
        out["first_step_topk_accuracy"] = topk_accuracy(topk_first, t[:, 0])
    if src is not None and graph is not None:
        out["connected_pct"] = connected_share(p, src, graph)
    return out


def context_breakdown(
    pred: npt.ArrayLike,
    true: npt.ArrayLike,
    seen: npt.ArrayLike,
    adjacent: npt.ArrayLike | None = None,
) -> dict[str, dict[str, Any]]:
    """AMR / DE (%) over the windows whose input was ``seen`` in training and over the rest.

    ``adjacent`` (optional, ``[N]`` bool) marks the windows next to a training window: one that
    starts one segment earlier or later along the same path (:func:`adjacent_in`). With it the
    unseen part is split further into ``unseen_adjacent`` and ``unseen_novel``: under a random
    split over overlapping windows, a model with a long enough context can recognise the trip and
    recall its continuation from the adjacent training windows, which a disjoint split rules out.

    Returns ``{"seen": {...}, "unseen": {...}[, "unseen_adjacent": ..., "unseen_novel": ...]}``,
    each with ``n_windows``, ``share_pct`` (of all windows), ``amr`` and ``de`` (``None`` for an
    empty part).
    """
    p, t = _check_shapes(pred, true)
    masks = {"seen": np.asarray(seen, dtype=bool)}
    if adjacent is not None:
        masks["adjacent"] = np.asarray(adjacent, dtype=bool)
    for name, m in masks.items():
        if m.shape != (len(p),):
            raise ValueError(f"{name} {m.shape} must be [N] = [{len(p)}]")
    parts = {"seen": masks["seen"], "unseen": ~masks["seen"]}
    if adjacent is not None:
        parts["unseen_adjacent"] = ~masks["seen"] & masks["adjacent"]
        parts["unseen_novel"] = ~masks["seen"] & ~masks["adjacent"]
    out = {}
    for name, part in parts.items():
        n = int(part.sum())
        out[name] = {
            "n_windows": n,
            "share_pct": 100.0 * n / len(p) if len(p) else None,
            "amr": amr(p[part], t[part]) if n else None,
            "de": de(p[part], t[part]) if n else None,
        }
    return out


def adjacent_in(
    src: npt.NDArray[np.int64],
    tgt: npt.NDArray[np.int64],
    train_src: npt.NDArray[np.int64],
    train_tgt: npt.NDArray[np.int64],
) -> npt.NDArray[np.bool_]:
    """``[N]`` bool: a training window starts one segment later (its input is ``src[1:] +
    tgt[:1]``) or one segment earlier (its input shifted by one is ``src``) along the same path."""
    later = rows_in(np.concatenate([src[:, 1:], tgt[:, :1]], axis=1), train_src)
    earlier = rows_in(src, np.concatenate([train_src[:, 1:], train_tgt[:, :1]], axis=1))
    return later | earlier
