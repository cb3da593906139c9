"""Inductive segment attributes and vectorised n-gram counts for candidate scoring (numpy only).

Two pieces the successor model (:mod:`roadpred.models.successor`) and the fast Markov decoder
build on:

* :func:`segment_attributes` — per-segment arrays taken from a :class:`RoadNetwork`: start / end
  point (metric), entry / exit heading, length, road class (ordinal rank and ``_link`` flag),
  speed limit, in- and out-degree, and location normalised to the network's bounding box (for
  Fourier features). A network without geometry (a bare :class:`SegmentGraph`) gets
  :func:`graph_attributes`: degrees only, the rest zero.
* :class:`NgramCounts` — counts of every ``(k + 1)``-gram ``(ctx_k, next)`` for ``k = 1..K`` and
  of every segment, over windows, stored as sorted unique ``uint64`` keys so that a lookup of
  millions of ``(context, candidate)`` pairs is one vectorised hash lookup per order. It also
  gives the
  stupid-back-off score of :class:`roadpred.models.markov.MarkovChain` for any candidate set.
* :func:`fold_of_rows` — folds over groups (trips) for out-of-fold counts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import pandas as pd

from roadpred.segment_graph import SegmentGraph

__all__ = [
    "CLASS_RANK",
    "NgramCounts",
    "SegmentAttributes",
    "chain_groups",
    "discounted_logp",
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


_C1 = np.uint64(0x9E3779B97F4A7C15)
_C2 = np.uint64(0xBF58476D1CE4E5B9)
_C3 = np.uint64(0x94D049BB133111EB)


def _mix(h: npt.NDArray[np.uint64], x: npt.NDArray[np.int64]) -> npt.NDArray[np.uint64]:
    """One step of a 64-bit hash over segment indices (splitmix64 finaliser on ``h ^ x``)."""
    z = (h ^ (x.astype(np.uint64) + _C1)) * _C2
    z = (z ^ (z >> np.uint64(27))) * _C3
    return z ^ (z >> np.uint64(31))


def contiguous_patterns(order: int) -> list[tuple[int, ...]]:
    """The contexts of orders ``1..order``: distances back from the position, oldest first."""
    return [tuple(range(k, 0, -1)) for k in range(1, order + 1)]


#: Below this many queries :meth:`NgramCounts._positions` binary-searches the sorted keys
#: rather than building pandas indexes for the query (their fixed cost is ~0.1 ms a call).
HASH_MIN_QUERIES = 512


class NgramCounts:
    """Counts of ``(context, next)`` over windows, for context *patterns*, and of segments.

    A pattern is a tuple of distances back from the predicted position, oldest first: ``(1,)``
    is the previous segment, ``(3, 2, 1)`` the last three (order 3), ``(8, 1)`` a skip-gram of
    the previous segment and the one eight back. The first ``order`` patterns are always the
    contiguous orders ``1..order`` (what :meth:`backoff_scores` uses); ``extra`` ones follow.

    ``seqs [N, L]``: every window (input + target), counted as :class:`MarkovChain` counts them
    (each window on its own, so overlapping windows count a transition several times). Contexts
    and grams are 64-bit hashes of their segment indices (sorted unique arrays, one hash lookup
    per pattern and lookup; a collision among the few million keys has probability ~1e-6).

    ``keyed``: every context also holds a per-window key (e.g. the vehicle), so the counts are
    ``c(key, context, next)``; windows with a negative key are not counted, and lookups with a
    negative key find nothing. Beside the counts, every context stores its number of distinct
    continuations ``N1+(ctx, .)`` (``ctx_types``), for the discounted estimates of
    :meth:`discounted_logp`.
    """

    def __init__(
        self,
        n_segments: int,
        order: int,
        extra: tuple[tuple[int, ...], ...] = (),
        *,
        keyed: bool = False,
    ) -> None:
        self.n_segments = n_segments
        self.keyed = keyed
        self.order = max(1, order)
        self.patterns: list[tuple[int, ...]] = contiguous_patterns(self.order) + [
            tuple(p) for p in extra
        ]
        self.unigram = np.zeros(n_segments, np.float64)
        self.gram_keys: dict[int, npt.NDArray[np.uint64]] = {}
        self.gram_counts: dict[int, npt.NDArray[np.float64]] = {}
        self.ctx_keys: dict[int, npt.NDArray[np.uint64]] = {}
        self.ctx_counts: dict[int, npt.NDArray[np.float64]] = {}
        self.ctx_types: dict[int, npt.NDArray[np.float64]] = {}
        # hash indexes of the key arrays, built on the first lookup (see :meth:`_positions`)
        self._index: dict[int, tuple[npt.NDArray[np.uint64], pd.Index]] = {}

    @property
    def n_tables(self) -> int:
        return len(self.patterns)

    # ------------------------------------------------------------------ building
    def ctx_hash(
        self, j: int, cols: npt.NDArray[np.int64], key: npt.NDArray[np.int64] | None = None
    ) -> npt.NDArray[np.uint64]:
        """Hash of the contexts ``cols [M, len(pattern)]`` of table ``j`` (1-based)."""
        h = np.full(cols.shape[0], np.uint64(j), np.uint64)
        if key is not None:
            h = _mix(h ^ _C2, np.asarray(key, np.int64))
        for i in range(cols.shape[1]):
            h = _mix(h, cols[:, i])
        return h

    @staticmethod
    def gram_hash(
        ctx: npt.NDArray[np.uint64], nxt: npt.NDArray[np.int64]
    ) -> npt.NDArray[np.uint64]:
        return _mix(ctx ^ _C3, nxt)

    def _set(
        self, j: int, ctx: npt.NDArray[np.uint64], gram: npt.NDArray[np.uint64], w: Any = None
    ) -> None:
        if w is None:
            gk, gfirst, gc = np.unique(gram, return_index=True, return_counts=True)
            ck, cc = np.unique(ctx, return_counts=True)
        else:
            gk, gfirst, gi = np.unique(gram, return_index=True, return_inverse=True)
            gc = np.bincount(gi.ravel(), weights=w, minlength=len(gk))
            ck, ci = np.unique(ctx, return_inverse=True)
            cc = np.bincount(ci.ravel(), weights=w, minlength=len(ck))
        # distinct continuations of each context: one per distinct gram, at its context
        ct = np.bincount(np.searchsorted(ck, ctx[gfirst]), minlength=len(ck))
        self._index.clear()
        self.gram_keys[j], self.gram_counts[j] = gk, np.asarray(gc, np.float64)
        self.ctx_keys[j], self.ctx_counts[j] = ck, np.asarray(cc, np.float64)
        self.ctx_types[j] = np.asarray(ct, np.float64)

    @classmethod
    def from_windows(
        cls,
        seqs: npt.NDArray[np.int64],
        n_segments: int,
        order: int,
        extra: tuple[tuple[int, ...], ...] = (),
        *,
        key: npt.NDArray[np.int64] | None = None,
    ) -> NgramCounts:
        """Count ``seqs [N, L]``; with ``key [N]`` keyed (rows with ``key < 0`` are left out)."""
        self = cls(n_segments, order, extra, keyed=key is not None)
        seqs = np.asarray(seqs, dtype=np.int64)
        if key is not None:
            key = np.asarray(key, np.int64)
            seqs, key = seqs[key >= 0], key[key >= 0]
        length = seqs.shape[1] if seqs.ndim == 2 else 0
        if len(seqs):
            self.unigram = np.bincount(seqs.ravel(), minlength=n_segments).astype(np.float64)
        for j, pat in enumerate(self.patterns, start=1):
            span = max(pat)
            if span >= length or not len(seqs):
                continue
            ctx = np.concatenate(
                [self.ctx_hash(j, seqs[:, [p - d for d in pat]], key) for p in range(span, length)]
            )
            nxt = seqs[:, span:].T.ravel()  # the same position order as ctx
            self._set(j, ctx, self.gram_hash(ctx, nxt))
        return self

    @classmethod
    def from_grams(
        cls,
        n_segments: int,
        order: int,
        unigram: npt.NDArray[np.float64],
        grams: dict[int, tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]],
    ) -> NgramCounts:
        """From :class:`MarkovChain`'s state: ``grams[k] = (rows [G, k + 1], counts)``."""
        self = cls(n_segments, order)
        self.unigram = np.asarray(unigram, np.float64)
        for k, (rows, cnt) in grams.items():
            if k > self.order or len(rows) == 0:
                continue
            ctx = self.ctx_hash(k, rows[:, :k])
            self._set(k, ctx, self.gram_hash(ctx, rows[:, k]), np.asarray(cnt, np.float64))
        return self

    # ------------------------------------------------------------------ (de)serialising
    def state(self) -> dict[str, npt.NDArray[Any]]:
        width = max(len(p) for p in self.patterns)
        pats = np.zeros((len(self.patterns), width), np.int64)
        for i, p in enumerate(self.patterns):
            pats[i, : len(p)] = p
        out: dict[str, npt.NDArray[Any]] = {
            "unigram": self.unigram,
            "meta": np.array([self.n_segments, self.order, int(self.keyed)], np.int64),
            "patterns": pats,
        }
        for j in self.gram_keys:
            out[f"gram_keys{j}"] = self.gram_keys[j].view(np.int64)
            out[f"gram_counts{j}"] = self.gram_counts[j]
            out[f"ctx_keys{j}"] = self.ctx_keys[j].view(np.int64)
            out[f"ctx_counts{j}"] = self.ctx_counts[j]
            out[f"ctx_types{j}"] = self.ctx_types[j]
        return out

    @classmethod
    def from_state(cls, st: dict[str, npt.NDArray[Any]]) -> NgramCounts:
        meta = [int(x) for x in np.asarray(st["meta"])]
        n, order = meta[0], meta[1]
        keyed = len(meta) > 2 and bool(meta[2])  # saved before keyed tables: never keyed
        pats = [tuple(int(d) for d in row if d > 0) for row in np.asarray(st["patterns"])]
        self = cls(n, order, tuple(pats[order:]), keyed=keyed)
        self.unigram = np.asarray(st["unigram"], np.float64)
        for j in range(1, self.n_tables + 1):
            if f"gram_keys{j}" in st:
                self.gram_keys[j] = np.asarray(st[f"gram_keys{j}"], np.int64).view(np.uint64)
                self.gram_counts[j] = np.asarray(st[f"gram_counts{j}"], np.float64)
                self.ctx_keys[j] = np.asarray(st[f"ctx_keys{j}"], np.int64).view(np.uint64)
                self.ctx_counts[j] = np.asarray(st[f"ctx_counts{j}"], np.float64)
                # saved before distinct continuations were stored: zeros (only the 'smooth'
                # features of the successor model read them, and those models are newer)
                self.ctx_types[j] = np.asarray(
                    st.get(f"ctx_types{j}", np.zeros(len(self.ctx_keys[j]))), np.float64
                )
        return self

    # ------------------------------------------------------------------ lookups
    def _positions(
        self, keys: npt.NDArray[np.uint64], q: npt.NDArray[np.uint64]
    ) -> npt.NDArray[np.intp]:
        """Position of each query ``q`` in the unique ``keys``, ``-1`` where absent.

        A hash lookup (pandas' ``UInt64`` hash table behind ``Index.get_indexer``), built once
        per key array: 3-4x faster than a binary search of the sorted keys on the decoding
        path, where every step looks up every candidate in every table. Below
        :data:`HASH_MIN_QUERIES` queries (a served request: one window, a few candidates) the
        two pandas ``Index`` objects per call cost more than they save, and the binary search
        of the sorted keys answers instead (the same positions: the keys are unique).
        """
        if len(keys) == 0:
            return np.full(q.shape, -1, np.intp)
        if q.size < HASH_MIN_QUERIES:
            pos = np.minimum(np.searchsorted(keys, q), len(keys) - 1)
            return np.where(keys[pos] == q, pos, -1).astype(np.intp, copy=False)
        cached = self._index.get(id(keys))
        if cached is None or cached[0] is not keys:
            cached = (keys, pd.Index(keys, copy=False))
            self._index[id(keys)] = cached
        return np.asarray(cached[1].get_indexer(pd.Index(q, copy=False)))

    def build_index(self) -> NgramCounts:
        """Build the hash indexes of every table now (else on the first lookup of each): a
        model does it once when loaded, not in its first decoding."""
        for keys in (*self.gram_keys.values(), *self.ctx_keys.values()):
            self._positions(keys, keys[:1])
        return self

    def _find(
        self,
        keys: npt.NDArray[np.uint64],
        values: npt.NDArray[np.float64],
        q: npt.NDArray[np.uint64],
    ) -> npt.NDArray[np.float64]:
        pos = self._positions(keys, q)
        return np.where(pos >= 0, values[pos], 0.0) if len(keys) else np.zeros(q.shape)

    def lookup(
        self, seq: npt.NDArray[np.int64], cand: npt.NDArray[np.int64]
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """Counts for the candidates ``cand [M, C]`` after the paths ``seq [M, T]``.

        Returns ``(gram [J, M, C], ctx [J, M])`` for the ``J`` patterns: ``c(ctx_j, cand)`` and
        ``c(ctx_j)`` (zeros where the path is shorter than the pattern or it was not counted).
        """
        m, c = cand.shape
        row = np.repeat(np.arange(m), c)
        gram, ctxc = self.lookup_flat(seq, row, np.maximum(cand, 0).ravel())
        return gram.reshape(self.n_tables, m, c), ctxc

    def lookup_flat(
        self,
        seq: npt.NDArray[np.int64],
        row: npt.NDArray[np.int64],
        cand: npt.NDArray[np.int64],
        *,
        key: npt.NDArray[np.int64] | None = None,
        types: bool = False,
    ) -> Any:
        """:meth:`lookup` for flat pairs: candidate ``cand[i]`` after path ``seq[row[i]]``.

        Returns ``(gram [J, P], ctx [J, M])``, and ``types [J, M]`` (distinct continuations of
        each context) with ``types=True``. A keyed table needs ``key [M]`` (one per path).
        """
        if self.keyed and key is None:
            raise ValueError("a keyed NgramCounts needs key= (one per path) for lookups")
        gram = np.zeros((self.n_tables, len(cand)), np.float64)
        ctxc = np.zeros((self.n_tables, seq.shape[0]), np.float64)
        ctxt = np.zeros((self.n_tables, seq.shape[0]), np.float64)
        t_len = seq.shape[1]
        k = np.asarray(key, np.int64) if self.keyed and key is not None else None
        for j, pat in enumerate(self.patterns, start=1):
            if max(pat) > t_len or j not in self.gram_keys:
                continue
            ck = self.ctx_hash(j, seq[:, [t_len - d for d in pat]], k)
            keys = self.ctx_keys[j]
            if types and len(keys):  # one search for both the counts and the types
                pos = self._positions(keys, ck)
                hit = pos >= 0
                ctxc[j - 1] = np.where(hit, self.ctx_counts[j][pos], 0.0)
                ctxt[j - 1] = np.where(hit, self.ctx_types[j][pos], 0.0)
            else:
                ctxc[j - 1] = self._find(keys, self.ctx_counts[j], ck)
            gram[j - 1] = self._find(
                self.gram_keys[j], self.gram_counts[j], self.gram_hash(ck[row], cand)
            )
        if k is not None:  # unknown keys find nothing (a hash of -1 could collide)
            gram[:, k[row] < 0] = 0.0
            ctxc[:, k < 0] = 0.0
            ctxt[:, k < 0] = 0.0
        return (gram, ctxc, ctxt) if types else (gram, ctxc)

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

        ``gram`` / ``ctxc`` from :meth:`lookup` (``ctxc [K, M]`` with ``gram [K, M, C]``) or of
        the same shape as ``gram``. Orders whose context was seen each add
        ``log alpha`` to the scores of the orders below them, as in ``MarkovChain.decode_step``.
        """
        order = min(order, self.order)
        if ctxc.ndim == gram.ndim - 1:
            ctxc = ctxc[..., None]
        la = math.log(alpha)
        n_tot = self.unigram.sum() + self.n_segments
        out = np.log((self.unigram[np.maximum(cand, 0)] + 1.0) / n_tot)
        seen = ctxc[:order] > 0  # [k, M, 1] or [k, ...] like gram
        n_seen = seen.sum(axis=0)
        out = out + n_seen * la
        for k in range(1, order + 1):  # higher orders override lower ones
            above = seen[k:].sum(axis=0)  # seen orders above k
            g = gram[k - 1]
            hit = (g > 0) & seen[k - 1]
            with np.errstate(divide="ignore"):
                lp = np.log(g / np.maximum(ctxc[k - 1], 1.0)) + above * la
            out = np.where(hit, lp, out)
        return out


def discounted_logp(
    gram: npt.NDArray[np.float64],
    ctxc: npt.NDArray[np.float64],
    types: npt.NDArray[np.float64],
    n_cand: npt.NDArray[np.float64],
    *,
    discount: float = 0.75,
) -> npt.NDArray[np.float64]:
    """``log P_k(cand | ctx_k)`` for ``k = 1..K``: interpolated absolute discounting.

    ``gram [K, P]``, ``ctxc [K, P]`` and ``types [K, P]`` (distinct continuations) of the
    contiguous orders ``1..K`` per candidate, ``n_cand [P]`` the number of candidates of its
    row. ``P_0`` is uniform over the candidates and
    ``P_k = (max(c(ctx_k, w) - D, 0) + D N1+(ctx_k, .) P_{k-1}) / c(ctx_k)`` where the context
    was seen, else ``P_{k-1}`` (Kneser-Ney's interpolation with raw lower-order counts and a
    uniform base over the successors; written out here because it runs on the hashed count
    tables, which no language-model library reads).
    """
    p = 1.0 / np.maximum(n_cand, 1.0)
    out = np.zeros(gram.shape, np.float64)
    for k in range(gram.shape[0]):
        c = ctxc[k]
        seen = c > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            pk = (np.maximum(gram[k] - discount, 0.0) + discount * types[k] * p) / c
        p = np.where(seen, pk, p)
        out[k] = np.log(np.maximum(p, 1e-12))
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
