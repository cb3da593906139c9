"""Inductive segment attributes and vectorised n-gram counts for candidate scoring (numpy only).

Two pieces the successor model (:mod:`roadpred.models.successor`) and the fast Markov decoder
build on:

* :func:`segment_attributes` — per-segment arrays taken from a :class:`RoadNetwork`: start / end
  point (metric), entry / exit heading, length, road class (ordinal rank and ``_link`` flag),
  speed limit, in- and out-degree, and location normalised to the network's bounding box (for
  Fourier features). A network without geometry (a bare :class:`SegmentGraph`) gets
  :func:`graph_attributes`: degrees only, the rest zero.
* :class:`NgramCounts` — counts of every ``(k + 1)``-gram ``(ctx_k, next)`` for ``k = 1..K`` and
  of every segment, over windows, stored as sorted ``uint64`` keys so that a lookup of millions of
  ``(context, candidate)`` pairs is one ``np.searchsorted`` per order. It also gives the
  stupid-back-off score of :class:`roadpred.models.markov.MarkovChain` for any candidate set.
* :func:`fold_of_rows` — folds over groups (trips) for out-of-fold counts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from roadpred.segment_graph import SegmentGraph

__all__ = [
    "CLASS_RANK",
    "NgramCounts",
    "SegmentAttributes",
    "chain_groups",
    "fold_of_rows",
    "graph_attributes",
    "segment_attributes",
]

#: ordinal rank of the OSM road classes (0 = most important); unknown classes get the last rank
CLASS_RANK: dict[str, int] = {
    "motorway": 0,
    "trunk": 1,
    "primary": 2,
    "secondary": 3,
    "tertiary": 4,
    "unclassified": 5,
    "residential": 6,
    "living_street": 7,
    "service": 8,
}
N_CLASSES = len(CLASS_RANK) + 1


@dataclass
class SegmentAttributes:
    """Per-segment arrays (index = dense segment index); float arrays are ``float32``."""

    start: npt.NDArray[np.float32]  # [V, 2] metric start point
    end: npt.NDArray[np.float32]  # [V, 2] metric end point
    head_in: npt.NDArray[np.float32]  # [V] heading (rad) of the first piece of the geometry
    head_out: npt.NDArray[np.float32]  # [V] heading (rad) of the last piece
    head: npt.NDArray[np.float32]  # [V] heading start -> end
    length: npt.NDArray[np.float32]  # [V] metres
    klass: npt.NDArray[np.int64]  # [V] class rank 0 .. N_CLASSES - 1
    link: npt.NDArray[np.float32]  # [V] 1 for ``*_link`` classes
    maxspeed: npt.NDArray[np.float32]  # [V] km/h, 0 when unknown
    out_deg: npt.NDArray[np.float32]  # [V]
    in_deg: npt.NDArray[np.float32]  # [V]
    loc: npt.NDArray[np.float32]  # [V, 2] midpoint scaled to [0, 1] over the bounding box
    has_geometry: bool

    def to_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SegmentAttributes:
        return cls(**{k: d[k] for k in cls.__dataclass_fields__})


def _degrees(graph: SegmentGraph) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    out_deg = graph.out_degree().astype(np.float32)
    in_deg = np.bincount(graph.succ, minlength=graph.n_segments).astype(np.float32)
    return out_deg, in_deg


def graph_attributes(graph: SegmentGraph) -> SegmentAttributes:
    """Attributes from the successor graph alone: degrees; geometry and classes zero."""
    v = graph.n_segments
    out_deg, in_deg = _degrees(graph)
    z = np.zeros(v, np.float32)
    z2 = np.zeros((v, 2), np.float32)
    return SegmentAttributes(
        z2, z2.copy(), z, z.copy(), z.copy(), z.copy(), np.full(v, N_CLASSES - 1, np.int64),
        z.copy(), z.copy(), out_deg, in_deg, z2.copy(), False,
    )  # fmt: skip


def segment_attributes(net: Any, graph: SegmentGraph | None = None) -> SegmentAttributes:
    """Attributes of every segment of a :class:`roadpred.network.RoadNetwork`."""
    off = np.asarray(net.geom_offsets, dtype=np.int64)
    xy = np.asarray(net.xy, dtype=np.float64)
    first, last = off[:-1], off[1:] - 1
    start, end = xy[first], xy[last]
    d_in = xy[first + 1] - xy[first]
    d_out = xy[last] - xy[last - 1]
    d = end - start
    hw = [str(h) for h in net.highway]
    base = [h[: -len("_link")] if h.endswith("_link") else h for h in hw]
    klass = np.array([CLASS_RANK.get(b, N_CLASSES - 1) for b in base], np.int64)
    link = np.array([h.endswith("_link") for h in hw], np.float32)
    ms = np.nan_to_num(np.asarray(net.maxspeed_kmh, np.float64), nan=0.0)
    mid = (start + end) / 2.0
    lo, hi = mid.min(axis=0), mid.max(axis=0)
    loc = (mid - lo) / np.maximum(hi - lo, 1e-9)
    if graph is None:
        graph = SegmentGraph.from_network(net)
    out_deg, in_deg = _degrees(graph)
    f32 = np.float32
    return SegmentAttributes(
        start=start.astype(f32),
        end=end.astype(f32),
        head_in=np.arctan2(d_in[:, 1], d_in[:, 0]).astype(f32),
        head_out=np.arctan2(d_out[:, 1], d_out[:, 0]).astype(f32),
        head=np.arctan2(d[:, 1], d[:, 0]).astype(f32),
        length=np.asarray(net.length_m, np.float64).astype(f32),
        klass=klass,
        link=link,
        maxspeed=ms.astype(f32),
        out_deg=out_deg,
        in_deg=in_deg,
        loc=loc.astype(f32),
        has_geometry=True,
    )


# --------------------------------------------------------------------------- n-gram counts


def _bits(n_segments: int) -> int:
    return max(1, math.ceil(math.log2(max(n_segments, 2))))


class NgramCounts:
    """Counts of ``(ctx_k, next)`` for ``k = 1..order`` and of single segments, over windows.

    ``seqs [N, L]``: every window (input + target), counted as :class:`MarkovChain` counts them
    (each window on its own, so overlapping windows count a transition several times). Keys pack
    ``k + 1`` segment indices of ``bits`` bits each into one ``uint64``; ``order`` is lowered
    until ``(order + 1) * bits <= 64``.
    """

    def __init__(self, n_segments: int, order: int) -> None:
        self.n_segments = n_segments
        self.bits = _bits(n_segments)
        self.order = max(1, min(order, 64 // self.bits - 1))
        self.unigram = np.zeros(n_segments, np.float64)
        self.gram_keys: dict[int, npt.NDArray[np.uint64]] = {}
        self.gram_counts: dict[int, npt.NDArray[np.float64]] = {}
        self.ctx_keys: dict[int, npt.NDArray[np.uint64]] = {}
        self.ctx_counts: dict[int, npt.NDArray[np.float64]] = {}

    # ------------------------------------------------------------------ building
    def encode(self, cols: npt.NDArray[np.int64]) -> npt.NDArray[np.uint64]:
        """Key of each row of ``cols [M, j]`` (``j <= order + 1``)."""
        cols = np.asarray(cols)
        key = np.zeros(cols.shape[0], np.uint64)
        b = np.uint64(self.bits)
        for j in range(cols.shape[1]):
            key = (key << b) | cols[:, j].astype(np.uint64)
        return key

    @classmethod
    def from_windows(cls, seqs: npt.NDArray[np.int64], n_segments: int, order: int) -> NgramCounts:
        self = cls(n_segments, order)
        seqs = np.asarray(seqs, dtype=np.int64)
        length = seqs.shape[1] if seqs.ndim == 2 else 0
        if len(seqs):
            self.unigram = np.bincount(seqs.ravel(), minlength=n_segments).astype(np.float64)
        for k in range(1, self.order + 1):
            if k >= length or not len(seqs):
                break
            grams = np.concatenate([seqs[:, p - k : p + 1] for p in range(k, length)], axis=0)
            keys, cnt = np.unique(self.encode(grams), return_counts=True)
            ctx = keys >> np.uint64(self.bits)
            # keys are sorted, so equal contexts are contiguous and ctx is sorted too
            change = np.concatenate([[True], ctx[1:] != ctx[:-1]])
            starts = np.flatnonzero(change)
            self.gram_keys[k] = keys
            self.gram_counts[k] = cnt.astype(np.float64)
            self.ctx_keys[k] = ctx[starts]
            self.ctx_counts[k] = np.add.reduceat(cnt, starts).astype(np.float64)
        return self

    @classmethod
    def from_grams(
        cls,
        n_segments: int,
        order: int,
        unigram: npt.NDArray[np.float64],
        grams: dict[int, tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]],
    ) -> NgramCounts:
        """From :class:`MarkovChain`'s state: ``grams[k] = (rows [G, k + 1] sorted, counts)``."""
        self = cls(n_segments, order)
        self.unigram = np.asarray(unigram, np.float64)
        for k, (rows, cnt) in grams.items():
            if k > self.order:
                continue
            keys = self.encode(rows)
            srt = np.argsort(keys, kind="stable")
            keys, c = keys[srt], np.asarray(cnt, np.float64)[srt]
            ctx = keys >> np.uint64(self.bits)
            starts = np.flatnonzero(np.concatenate([[True], ctx[1:] != ctx[:-1]]))
            self.gram_keys[k], self.gram_counts[k] = keys, c
            self.ctx_keys[k] = ctx[starts]
            self.ctx_counts[k] = np.add.reduceat(c, starts) if len(c) else c
        return self

    # ------------------------------------------------------------------ (de)serialising
    def state(self) -> dict[str, npt.NDArray[Any]]:
        out: dict[str, npt.NDArray[Any]] = {
            "unigram": self.unigram,
            "meta": np.array([self.n_segments, self.order], np.int64),
        }
        for k in self.gram_keys:
            out[f"gram_keys{k}"] = self.gram_keys[k].view(np.int64)
            out[f"gram_counts{k}"] = self.gram_counts[k]
            out[f"ctx_keys{k}"] = self.ctx_keys[k].view(np.int64)
            out[f"ctx_counts{k}"] = self.ctx_counts[k]
        return out

    @classmethod
    def from_state(cls, st: dict[str, npt.NDArray[Any]]) -> NgramCounts:
        n, order = (int(x) for x in np.asarray(st["meta"]))
        self = cls(n, order)
        self.unigram = np.asarray(st["unigram"], np.float64)
        for k in range(1, self.order + 1):
            if f"gram_keys{k}" in st:
                self.gram_keys[k] = np.asarray(st[f"gram_keys{k}"], np.int64).view(np.uint64)
                self.gram_counts[k] = np.asarray(st[f"gram_counts{k}"], np.float64)
                self.ctx_keys[k] = np.asarray(st[f"ctx_keys{k}"], np.int64).view(np.uint64)
                self.ctx_counts[k] = np.asarray(st[f"ctx_counts{k}"], np.float64)
        return self

    # ------------------------------------------------------------------ lookups
    @staticmethod
    def _find(
        keys: npt.NDArray[np.uint64], values: npt.NDArray[np.float64], q: npt.NDArray[np.uint64]
    ) -> npt.NDArray[np.float64]:
        if len(keys) == 0:
            return np.zeros(q.shape, np.float64)
        pos = np.searchsorted(keys, q)
        pos_c = np.minimum(pos, len(keys) - 1)
        hit = keys[pos_c] == q
        return np.where(hit, values[pos_c], 0.0)

    def lookup(
        self, seq: npt.NDArray[np.int64], cand: npt.NDArray[np.int64]
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """Counts for the candidates ``cand [M, C]`` after the sequences ``seq [M, T]``.

        Returns ``(gram [K, M, C], ctx [K, M])``: ``c(ctx_k, cand)`` and ``c(ctx_k)`` for
        ``k = 1..K`` (``K = order``; zeros where ``k > T`` or the order was not counted).
        """
        m, c = cand.shape
        gram = np.zeros((self.order, m, c), np.float64)
        ctxc = np.zeros((self.order, m), np.float64)
        cand_u = np.maximum(cand, 0).astype(np.uint64)
        b = np.uint64(self.bits)
        for k in range(1, self.order + 1):
            if k > seq.shape[1] or k not in self.gram_keys:
                break
            ck = self.encode(seq[:, -k:])
            ctxc[k - 1] = self._find(self.ctx_keys[k], self.ctx_counts[k], ck)
            q = (ck[:, None] << b) | cand_u
            gram[k - 1] = self._find(self.gram_keys[k], self.gram_counts[k], q.ravel()).reshape(
                m, c
            )
        return gram, ctxc

    def backoff_scores(
        self,
        gram: npt.NDArray[np.float64],
        ctxc: npt.NDArray[np.float64],
        cand: npt.NDArray[np.int64],
        *,
        order: int,
        alpha: float,
    ) -> npt.NDArray[np.float64]:
        """``log S`` of :class:`MarkovChain` (stupid back-off, order ``order``) per candidate.

        ``gram`` / ``ctxc`` from :meth:`lookup`. Orders whose context was seen each add
        ``log alpha`` to the scores of the orders below them, as in ``MarkovChain.decode_step``.
        """
        order = min(order, self.order)
        la = math.log(alpha)
        n_tot = self.unigram.sum() + self.n_segments
        out = np.log((self.unigram[np.maximum(cand, 0)] + 1.0) / n_tot)
        seen = ctxc[:order] > 0  # [k, M]
        n_seen = seen.sum(axis=0)  # [M]
        out = out + (n_seen * la)[:, None]
        for k in range(1, order + 1):  # higher orders override lower ones
            above = seen[k:].sum(axis=0)  # seen orders above k
            g = gram[k - 1]
            hit = (g > 0) & seen[k - 1][:, None]
            with np.errstate(divide="ignore"):
                lp = np.log(g / np.maximum(ctxc[k - 1], 1.0)[:, None]) + (above * la)[:, None]
            out = np.where(hit, lp, out)
        return out


# --------------------------------------------------------------------------- folds


def chain_groups(src: npt.NDArray[np.int64], tgt: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
    """Group ids of windows cut from one path: window ``i + 1`` continues ``i`` when it starts
    one segment later along the same sequence (stride-1 windows of one matched piece)."""
    seq = np.concatenate([src, tgt], axis=1)
    if len(seq) == 0:
        return np.zeros(0, np.int64)
    cont = np.all(seq[1:, :-1] == seq[:-1, 1:], axis=1)
    return np.concatenate([[0], np.cumsum(~cont)]).astype(np.int64)


def fold_of_rows(groups: npt.NDArray[np.int64], k: int, seed: int = 0) -> npt.NDArray[np.int64]:
    """Fold ``0 .. k-1`` of every row, whole groups per fold (groups shuffled, then dealt out
    by cumulative row count so folds have about equal size)."""
    uniq, inv, cnt = np.unique(groups, return_inverse=True, return_counts=True)
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(uniq))
    mid = np.cumsum(cnt[order]) - cnt[order] / 2.0
    fold_sorted = np.minimum((mid / max(len(groups), 1) * k).astype(np.int64), k - 1)
    fold = np.empty(len(uniq), np.int64)
    fold[order] = fold_sorted
    return fold[inv]
