"""Metrics (paper section IV-C) and the evaluation of a trained run.

* AMR (average match rate): ``100 / (N_t * L_out) * sum_i sum_j [v'_ij == v_ij]``.
* DE (distance error): ``100 / (N_t * L_out) * sum_i Edit(P'_i, P_i)``, the Levenshtein
  distance between predicted and true segment sequences (rapidfuzz, on integer sequences).

Both in percent, as the paper reports them. Also: per-position accuracy, top-k accuracy of the
first output step, the share of predicted sequences that are connected paths (each segment a
successor of the one before, the first of the last input segment), and AMR / DE apart for the
windows whose input sequence the model saw in training and those it did not
(:func:`context_breakdown`): on dense taxi data most test inputs recur verbatim in training, where a
lookup table (the Markov chain) is hard to beat, so the unseen part is where models differ.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
from rapidfuzz import process
from rapidfuzz.distance import Levenshtein

from roadpred._errors import ConfigError
from roadpred._io import atomic_path, write_json
from roadpred.config import check, option
from roadpred.dataset import rows_in
from roadpred.segment_graph import SegmentGraph

# torch is imported where it is used: the metrics and EvalConfig stay light for the CLI
if TYPE_CHECKING:
    import torch

    from roadpred.models.base import SequenceModel
    from roadpred.nn.filter import SuccessorFilter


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


def write_predictions(
    path: str | Path,
    src: npt.NDArray[np.int64],
    true: npt.NDArray[np.int64],
    pred: npt.NDArray[np.int64],
    seen: npt.NDArray[np.bool_],
    adjacent: npt.NDArray[np.bool_],
    graph: SegmentGraph,
) -> None:
    """One Parquet row per window: ``window`` (its row in the split), ``input``, ``truth``,
    ``prediction`` (lists of external segment ids), ``input_seen_in_training`` and
    ``adjacent_to_training`` (:func:`adjacent_in`); written atomically."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    def lists(a: npt.NDArray[np.int64]) -> pa.Array:
        ids = graph.edge_id[a]
        return pa.FixedSizeListArray.from_arrays(pa.array(ids.ravel(), pa.int64()), a.shape[1])

    table = pa.table(
        {
            "window": pa.array(np.arange(len(src)), pa.int64()),
            "input": lists(src),
            "truth": lists(true),
            "prediction": lists(pred),
            "input_seen_in_training": pa.array(np.asarray(seen, bool)),
            "adjacent_to_training": pa.array(np.asarray(adjacent, bool)),
        }
    )
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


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
    import torch

    from roadpred.nn.decode import decode

    if isinstance(model, torch.nn.Module):
        model.eval()
    # models that decode over candidates (the successor model; the Markov chain with the Filter)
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


# --------------------------------------------------------------------------- evaluating a run


@dataclass
class EvalConfig:
    """How a trained run is evaluated."""

    split: str = option("test", "which split to evaluate: train | val | test")
    beam: int = option(1, "beam width (1: greedy decoding, as the paper)")
    filter: str = option("run", "connectivity Filter: run (as trained) | on | off")
    batch_size: int = option(500, "windows per decoding batch")
    device: str = option("auto", "auto | cpu | cuda | cuda:N")
    max_windows: int = option(0, "evaluate at most this many windows (0: all), the first ones")
    checkpoint: str = option("best", "best (highest val AMR) | last")
    predictions: str = option(
        "", "also write every window's input, truth and prediction to this Parquet file"
    )

    def validate(self) -> None:
        check(self.split in ("train", "val", "test"), "split", self.split, "train | val | test")
        check(self.beam >= 1, "beam", self.beam, "must be >= 1")
        check(self.filter in ("run", "on", "off"), "filter", self.filter, "run | on | off")
        check(self.batch_size >= 1, "batch_size", self.batch_size, "must be >= 1")
        check(self.max_windows >= 0, "max_windows", self.max_windows, "must be >= 0")
        check(self.checkpoint in ("best", "last"), "checkpoint", self.checkpoint, "best | last")


def evaluate_run(run_dir: str | Path, *, config: EvalConfig | None = None) -> dict[str, Any]:
    """Evaluate the run in ``run_dir`` on one split; writes ``eval_<split>[...].json`` there.

    Returns
    -------
    dict
        ``{"model", "filter", "split", "split_kind", "amr", "de", ...}`` (AMR, DE in %).
    """
    from roadpred.nn.filter import SuccessorFilter
    from roadpred.train import load_run, resolve_device

    config = config or EvalConfig()
    config.validate()
    run_dir = Path(run_dir)
    run = load_run(run_dir, checkpoint=config.checkpoint, device=resolve_device(config.device))
    use_filter = run.train_config.filter if config.filter == "run" else config.filter == "on"
    src, tgt = run.dataset.part(config.split)
    if config.max_windows:
        src, tgt = src[: config.max_windows], tgt[: config.max_windows]
    if len(src) == 0:
        raise ConfigError(f"split = {config.split!r} of {run.dataset_dir} holds no windows")
    filt = SuccessorFilter(run.dataset.graph).to(run.device) if use_filter else None
    import time

    t0 = time.perf_counter()
    pred, top = predict(
        run.model,  # type: ignore[arg-type]
        src,
        l_out=run.dataset.l_out,
        filt=filt,
        beam=config.beam,
        batch_size=config.batch_size,
        device=run.device,
    )
    seconds = time.perf_counter() - t0
    metrics = sequence_metrics(pred, tgt, src=src, graph=run.dataset.graph, topk_first=top)
    train_src, train_tgt = run.dataset.part("train")
    if run.train_config.max_train_windows:  # the windows this model was trained on
        train_src = train_src[: run.train_config.max_train_windows]
        train_tgt = train_tgt[: run.train_config.max_train_windows]
    seen = rows_in(src, train_src)
    adjacent = adjacent_in(src, tgt, train_src, train_tgt)
    if config.predictions:
        write_predictions(config.predictions, src, tgt, pred, seen, adjacent, run.dataset.graph)
    manifest = run.dataset.manifest
    overlap = manifest.get("overlap_with_train_pct", {}).get(config.split)
    result: dict[str, Any] = {
        "model": run.train_config.model,
        "filter": use_filter,
        "split": config.split,
        "split_kind": run.dataset.config.split,
        "amr": metrics["amr"],
        "de": metrics["de"],
        "beam": config.beam,
        **{k: v for k, v in metrics.items() if k not in ("amr", "de")},
        "overlap_with_train_pct": None if overlap is None or math.isnan(overlap) else overlap,
        "by_context": context_breakdown(pred, tgt, seen, adjacent),
        "l_in": run.dataset.l_in,
        "l_out": run.dataset.l_out,
        "dataset_sizes": run.dataset.sizes(),
        "checkpoint": config.checkpoint,
        "epochs_trained": run.epochs_trained,
        "best_epoch": run.best_epoch,
        "train_seconds": run.train_seconds,
        "decode_seconds": round(seconds, 3),
        "device": str(run.device),
    }
    name = f"eval_{config.split}"
    if config.beam != 1:
        name += f"_beam{config.beam}"
    if config.filter != "run":
        name += f"_filter-{config.filter}"
    write_json(run_dir / f"{name}.json", result)
    return result
