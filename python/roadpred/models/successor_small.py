"""The successor model's small-request path (issue 12): a served request's search.

A request of at most :data:`roadpred.candidates.SMALL_MAX_WINDOWS` windows (one served trace)
spends its time in the per-call overhead of the batch step's small numpy calls, not in its
rows. :class:`SmallStep` answers the same rows per path for
:func:`roadpred.candidates._small_search` (the hypotheses in plain Python, one step call per
position over the distinct paths of both searches, MBR's pick as the batch's):

* every feature group is computed by :meth:`SuccessorModel.features`, the batch code, over the
  distinct ``(path, window)`` pairs of the position (the top-1 search and the beams carried
  along share most paths), so a group added there is served alike;
* except the ``counts`` group's columns, which depend only on the last segments of a path (the
  longest count pattern) and the candidate: :class:`CountColumns` keeps them per context
  (bounded), so a context once looked up costs a dict lookup afterwards. With ``smooth``
  (which shares their lookups) ``features`` looks the counts up itself, uncached.

The rows are those of the batch step (tested: every window of a dataset one request at a time
against the batch search); bigger searches (``roadpred evaluate``, ``/v1/predict/batch``) stay
vectorised and never touch the cache.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from roadpred.candidates import SmallRows

if TYPE_CHECKING:
    from roadpred.models.successor import Side, SuccessorModel

#: entries kept per cache and model (then it starts again empty); a context of the Beijing run
#: (8 count patterns, ~3 candidates) takes ~1 KiB, so ~30 MB at most
CACHE_LIMIT = 30_000


class _Blocks:
    """Feature columns per key, one row per candidate of the key's last segment in the step's
    column order; at most ``limit`` keys (then it starts again empty). ``hits`` / ``misses``
    count the keys looked up."""

    def __init__(self, model: SuccessorModel, limit: int) -> None:
        if limit < 1:
            raise ValueError(f"limit = {limit} is invalid: must be >= 1")
        self.model, self.limit = model, limit
        self._blocks: dict[Any, npt.NDArray[np.float32]] = {}
        self.hits = self.misses = 0

    def __len__(self) -> int:
        return len(self._blocks)

    def _get(self, keys: list[Any], paths: npt.NDArray[np.int64]) -> npt.NDArray[np.float32]:
        """The blocks of ``keys`` (one per path of ``paths [M, T]``) stacked; the new ones
        computed by :meth:`_fill` in one call."""
        if not keys:
            raise ValueError("a feature cache needs at least one path")
        if len(self._blocks) >= self.limit:
            self._blocks.clear()
        known = self._blocks
        new = {k: i for i, k in enumerate(keys) if k not in known}
        self.misses += len(new)
        self.hits += len(keys) - len(new)
        if new:
            sub = paths[list(new.values())]
            m = self.model
            prev = sub[:, -1]
            c = max(int(m._deg[prev].max()), 1)
            cand = m._cand[prev, :c]
            row, colix = np.nonzero(cand >= 0)
            parts = self._fill(sub, row, colix, cand[row, colix], c)
            block = np.concatenate(parts, axis=1).astype(np.float32, copy=False)
            ends = np.cumsum(np.bincount(row, minlength=len(sub)))
            for k, b in zip(new, np.split(block, ends[:-1]), strict=True):
                known[k] = b
        return np.concatenate([known[k] for k in keys])

    def _fill(
        self,
        paths: npt.NDArray[np.int64],
        row: npt.NDArray[np.int64],
        colix: npt.NDArray[np.int64],
        cf: npt.NDArray[np.int64],
        c: int,
    ) -> list[npt.NDArray[Any]]:
        raise NotImplementedError


class CountColumns(_Blocks):
    """The columns of :meth:`SuccessorModel.count_columns` per context (the last ``span``
    segments of a path, ``span`` the longest count pattern; a shorter path is its own context),
    for ``features(..., count_cache=...)``."""

    def __init__(self, model: SuccessorModel, *, limit: int = CACHE_LIMIT) -> None:
        super().__init__(model, limit)
        self.counts = model.counts
        self.span = max(max(p) for p in model.counts.patterns)

    def __call__(
        self, seq: npt.NDArray[np.int64], row: npt.NDArray[np.int64], cf: npt.NDArray[np.int64]
    ) -> npt.NDArray[np.float32]:
        """The columns ``[P, W]`` of the candidates ``cf`` after the paths ``seq [M, T]``
        (``row``: each candidate's path, as ``features`` lays them out)."""
        tails = seq[:, -self.span :] if seq.shape[1] >= self.span else seq
        return self._get([tuple(t) for t in tails.tolist()], tails)

    def _fill(
        self,
        paths: npt.NDArray[np.int64],
        row: npt.NDArray[np.int64],
        colix: npt.NDArray[np.int64],
        cf: npt.NDArray[np.int64],
        c: int,
    ) -> list[npt.NDArray[Any]]:
        gram, ctxr = self.counts.lookup_flat(paths, row, cf)
        return self.model.count_columns(
            self.counts, gram, ctxr[:, row], row, colix, cf, len(paths), c
        )


class SegmentColumns(_Blocks):
    """The columns of :meth:`SuccessorModel.segment_columns` (``road``, ``fourier``) per
    previous segment, for ``features(..., segment_cache=...)``."""

    def __init__(self, model: SuccessorModel, *, limit: int = CACHE_LIMIT) -> None:
        super().__init__(model, limit)
        self.attrs = model.attrs

    def __call__(self, prev: npt.NDArray[np.int64]) -> npt.NDArray[np.float32]:
        """The columns ``[P, W]`` of the candidates after each previous segment ``prev [M]``."""
        return self._get(prev.tolist(), prev[:, None])

    def _fill(
        self,
        paths: npt.NDArray[np.int64],
        row: npt.NDArray[np.int64],
        colix: npt.NDArray[np.int64],
        cf: npt.NDArray[np.int64],
        c: int,
    ) -> list[npt.NDArray[Any]]:
        return self.model.segment_columns(cf, paths[row, -1])


def caches(model: SuccessorModel) -> tuple[CountColumns, SegmentColumns]:
    """The model's caches, made again when its counts or segment attributes were replaced
    (``fit``, a loaded checkpoint)."""
    got: tuple[CountColumns, SegmentColumns] | None = getattr(model, "_small_caches", None)
    if got is None or got[0].counts is not model.counts or got[1].attrs is not model.attrs:
        got = (CountColumns(model), SegmentColumns(model))
        model._small_caches = got  # type: ignore[assignment]
    return got


class SmallStep(SmallRows):
    """The successor model's step per path (:class:`roadpred.candidates.SmallRows`) for the
    windows of one search, ``side`` their vehicles / times / fixes; ``batch`` the model's
    vectorised :data:`roadpred.candidates.LiveStepFn` over the same windows."""

    live = True

    def __init__(self, model: SuccessorModel, side: Side, batch: Any) -> None:
        self.model, self.side, self._batch = model, side, batch

    def batch(self, *args: Any) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
        return self._batch(*args)

    def rows(
        self, paths: list[tuple[int, ...]], windows: list[int] | None = None
    ) -> list[tuple[list[int], list[float]]]:
        m = self.model
        wins = windows if windows is not None else [0] * len(paths)
        uniq: dict[tuple[tuple[int, ...], int], int] = {}
        for key in zip(paths, wins, strict=True):
            uniq.setdefault(key, len(uniq))
        if not uniq:
            return []
        seq = np.array([p for p, _ in uniq], np.int64)
        win = np.array([w for _, w in uniq], np.int64)
        counts, segments = caches(m)
        f = m.features(
            seq, m.counts, self.side.take(win), count_cache=counts, segment_cache=segments
        )
        logp = m.score(f).cpu().numpy().astype(np.float64).tolist()
        out = []
        for cr, lr in zip(f.cand.tolist(), logp, strict=True):
            ok = [j for j, v in enumerate(lr) if v > -math.inf]
            out.append(([cr[j] for j in ok], [lr[j] for j in ok]))
        return [out[uniq[key]] for key in zip(paths, wins, strict=True)]


__all__ = ["CACHE_LIMIT", "CountColumns", "SegmentColumns", "SmallStep", "caches"]
