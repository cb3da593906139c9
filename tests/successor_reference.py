"""The successor model's decoding before the speed-ups of issue 11 (third session), kept as the
specification the fast path is tested against (tests/test_successor.py) and as the baseline of
benchmarks/bench_decode.py.

The speed-ups replaced two primitives that every candidate feature goes through; here they are
as they were on main at 1318f88, verbatim but for the names:

* the n-gram table lookups: a binary search of the sorted unique keys (``np.searchsorted``)
  instead of a hash lookup (``NgramCounts._positions``);
* the assembly of the feature matrix: one ``np.concatenate`` of all parts over all rows instead
  of blocks of rows (``roadpred.models.successor._hstack``);

and :func:`reference_predict_fast` is main's ``SuccessorModel.predict_fast``, which scored every
row of a beam step, also the empty beams (hypotheses at ``-inf``) that the fast path skips.

:func:`reference_primitives` swaps them in for the duration of a ``with`` block, so the model's
own ``features`` / ``predict_fast`` run as they did before (and keep doing so when feature groups
are added: only the primitives are the reference).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

import roadpred.models.successor as successor
from roadpred.candidates import candidate_decode
from roadpred.features import NgramCounts
from roadpred.models.successor import Side


def _positions_by_binary_search(
    self: NgramCounts, keys: npt.NDArray[np.uint64], q: npt.NDArray[np.uint64]
) -> npt.NDArray[np.intp]:
    # main's NgramCounts._find / lookup_flat: pos = searchsorted, clipped, hit = keys[pos] == q
    if len(keys) == 0:
        return np.full(q.shape, -1, np.intp)
    pos = np.minimum(np.searchsorted(keys, q), len(keys) - 1)
    return np.where(keys[pos] == q, pos, -1)


def _hstack_at_once(parts: list[npt.NDArray[Any]], p: int, block: int = 0) -> Any:
    # main's SuccessorModel.features: feats = np.concatenate(parts, axis=1).astype(np.float32)
    return np.concatenate(parts, axis=1).astype(np.float32, copy=False)


@contextmanager
def reference_primitives() -> Iterator[None]:
    """Within the block, the successor model looks up and assembles as main at 1318f88 did."""
    saved = NgramCounts._positions, successor._hstack
    NgramCounts._positions = _positions_by_binary_search  # type: ignore[method-assign]
    successor._hstack = _hstack_at_once
    try:
        yield
    finally:
        NgramCounts._positions, successor._hstack = saved  # type: ignore[method-assign]


@torch.no_grad()
def reference_predict_fast(
    model: Any,
    src: npt.NDArray[np.int64],
    *,
    l_out: int,
    beam: int = 1,
    top_k: int = 5,
    decoder: str | None = None,
    batch_size: int = 4096,
    vehicle: npt.NDArray[np.int64] | None = None,
    time: npt.NDArray[np.float64] | None = None,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """``SuccessorModel.predict_fast`` of main at 1318f88 (every beam row scored, also the empty
    beams of windows with fewer continuations than the beam width), with its primitives."""
    model.eval()
    dec = decoder or model.config.succ_decoder
    if dec == "greedy" and beam > 1:
        dec = "beam"
    width = 1 if dec == "greedy" else (beam if beam > 1 else model.config.succ_beam)

    src = np.asarray(src, np.int64)
    side = Side.of(len(src), vehicle, time)
    preds, tops = [], []
    with reference_primitives():
        for i in range(0, len(src), batch_size):
            chunk = side.take(np.arange(i, min(i + batch_size, len(src))))

            def step(seq: npt.NDArray[np.int64], chunk: Side = chunk) -> tuple[Any, Any]:
                per = len(seq) // len(chunk.vehicle)
                f = model.features(seq, model.counts, chunk.take(np.arange(len(seq)) // per))
                return f.cand, model.score(f).cpu().numpy().astype(np.float64)

            p, t = candidate_decode(
                step, src[i : i + batch_size], l_out=l_out, width=width, mbr=dec == "mbr",
                top_k=top_k, batch_size=batch_size,
            )  # fmt: skip
            preds.append(p)
            tops.append(t)
    if not preds:
        return np.zeros((0, l_out), np.int64), np.zeros((0, top_k), np.int64)
    return np.concatenate(preds), np.concatenate(tops)
