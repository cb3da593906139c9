"""Evaluating a trained run: decode one split and score it (:mod:`roadpred.metrics`).

``evaluate_run`` writes ``eval_<split>[...].json`` into the run directory; ``write_predictions``
optionally writes every window's input, truth and prediction.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from roadpred._errors import ConfigError
from roadpred._io import atomic_path, write_json
from roadpred.config import check, option
from roadpred.dataset import SPLITS, rows_in
from roadpred.metrics import adjacent_in, context_breakdown, sequence_metrics
from roadpred.segment_graph import SegmentGraph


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


# --------------------------------------------------------------------------- evaluating a run


@dataclass
class EvalConfig:
    """How a trained run is evaluated."""

    split: str = option("test", "which split to evaluate: train | val | test")
    beam: int = option(1, "beam width (1: greedy decoding, as the paper)")
    filter: str = option("run", "connectivity Filter: run (as trained) | on | off")
    batch_size: int = option(500, "windows per decoding batch")
    device: str = option("auto", "auto | cpu | cuda | cuda:N")
    threads: int = option(0, "torch CPU threads (0: leave torch's default)")
    workers: int = option(
        0,
        "decoding processes for the neural models on CPU, sharing --threads "
        "(0: one per thread, at most one per batch; 1: this process only)",
    )
    max_windows: int = option(0, "evaluate at most this many windows (0: all), the first ones")
    checkpoint: str = option("best", "best (highest val AMR) | last")
    predictions: str = option(
        "", "also write every window's input, truth and prediction to this Parquet file"
    )
    max_decode_gb: float = option(
        4.0, "refuse a decoding whose estimated memory (beam x vocabulary x ...) exceeds this GB"
    )

    def validate(self) -> None:
        check(self.split in ("train", "val", "test"), "split", self.split, "train | val | test")
        check(self.beam >= 1, "beam", self.beam, "must be >= 1")
        check(self.filter in ("run", "on", "off"), "filter", self.filter, "run | on | off")
        check(self.batch_size >= 1, "batch_size", self.batch_size, "must be >= 1")
        check(self.threads >= 0, "threads", self.threads, "must be >= 0")
        check(self.workers >= 0, "workers", self.workers, "must be >= 0")
        check(self.max_windows >= 0, "max_windows", self.max_windows, "must be >= 0")
        check(self.checkpoint in ("best", "last"), "checkpoint", self.checkpoint, "best | last")
        check(
            self.max_decode_gb > 0 and math.isfinite(self.max_decode_gb),
            "max_decode_gb",
            self.max_decode_gb,
            "> 0",
        )


def decode_bytes_per_window(
    *, beam: int, vocab: int, l_in: int, l_out: int, d_model: int, d_ff: int, n_layers: int
) -> int:
    """Estimated peak bytes that decoding one window allocates.

    Each of the ``beam`` rows holds about four float32 ``[vocab]`` tensors per step (logits,
    log-probabilities, the beam scores added, the Filter mask) and the model's activations over
    ``L_in + L_out`` positions.
    """
    per_row = 16 * vocab + 4 * (l_in + l_out) * max(n_layers, 1) * (8 * d_model + d_ff)
    return beam * per_row


def decode_batch_size(config: EvalConfig, **shape: int) -> int:
    """The decoding batch (windows) that keeps the estimate under ``config.max_decode_gb``."""
    per_window = decode_bytes_per_window(beam=config.beam, **shape)
    limit = config.max_decode_gb * 1e9
    if per_window > limit:
        per_beam = per_window / config.beam
        raise ConfigError(
            f"--beam {config.beam} would need about {per_window / 1e9:.1f} GB even one window at "
            f"a time (beam x vocabulary {shape['vocab']:,} x ...), above --max-decode-gb "
            f"{config.max_decode_gb:g}; use --beam {max(1, int(limit // per_beam))} or less, or "
            f"raise --max-decode-gb to {math.ceil(per_window / 1e9)}"
        )
    return max(1, min(config.batch_size, int(limit // per_window)))


def evaluate_run(run_dir: str | Path, *, config: EvalConfig | None = None) -> dict[str, Any]:
    """Evaluate the run in ``run_dir`` on one split; writes ``eval_<split>[...].json`` there.

    Returns
    -------
    dict
        ``{"model", "filter", "split", "split_kind", "amr", "de", ...}`` (AMR, DE in %).
    """
    # torch-heavy modules imported here: EvalConfig stays light for the CLI
    from roadpred.decode import predict
    from roadpred.nn.filter import SuccessorFilter
    from roadpred.train import load_run, resolve_device

    config = config or EvalConfig()
    config.validate()
    if config.threads:
        import torch

        torch.set_num_threads(config.threads)
    run_dir = Path(run_dir)
    run = load_run(run_dir, checkpoint=config.checkpoint, device=resolve_device(config.device))
    use_filter = run.train_config.filter if config.filter == "run" else config.filter == "on"
    src, tgt = run.dataset.part(config.split)
    rows = run.dataset.split == SPLITS.index(config.split)
    side = {
        "vehicle": run.dataset.vehicle[rows],
        "time": run.dataset.time[rows],
        "fix": run.dataset.fix[rows],
        "prefix": run.dataset.prefix[rows],
    }
    if config.max_windows:
        src, tgt = src[: config.max_windows], tgt[: config.max_windows]
        side = {k: v[: config.max_windows] for k, v in side.items()}
    if len(src) == 0:
        raise ConfigError(f"split = {config.split!r} of {run.dataset_dir} holds no windows")
    filt = SuccessorFilter(run.dataset.graph).to(run.device) if use_filter else None
    mc = run.model_config
    batch_size = decode_batch_size(
        config,
        vocab=run.dataset.n_segments,
        l_in=run.dataset.l_in,
        l_out=run.dataset.l_out,
        d_model=mc.d_model,
        d_ff=mc.d_ff,
        n_layers=mc.n_layers,
    )
    t0 = time.perf_counter()
    pred, top = predict(
        run.model,
        src,
        l_out=run.dataset.l_out,
        filt=filt,
        beam=config.beam,
        batch_size=batch_size,
        device=run.device,
        side=side,
        workers=config.workers,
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
        "model": run.model_config.kind,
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
