"""The successor model's small-request path (issue 12): a served request's search.

A request of at most :data:`roadpred.candidates.SMALL_MAX_WINDOWS` windows (one served trace)
spends its time in the per-call overhead of the batch step's small numpy calls, not in its
rows. :class:`SmallStep` answers the same rows per path for
:func:`roadpred.candidates._small_search` (the hypotheses in plain Python, one step call per
position over the distinct paths of both searches, MBR's pick as the batch's):

* for a model whose groups are all in :data:`ROW_GROUPS` (the served Beijing run's:
  ``counts,geom,road,fourier,context``), :class:`ContextRows` keeps each context's rows (the
  last eight segments of a path: every column of those groups depends on them and the
  candidate only, but for a few) as ``features`` computed them, and computes per path only the
  columns of :meth:`SuccessorModel.path_layout` (the step's one-hot, the bearing from the
  origin, the step along / across it, whether the candidate is on the path, the context MLP's
  distance input) with the batch's own functions: bit-identical features (with the scorer
  checked once per search, the served forecast's CPU x 0.75 of the code before it:
  docs/benchmarks.md, "Ninth session");
* otherwise every feature group is computed by :meth:`SuccessorModel.features`, the batch
  code, over the distinct ``(path, window)`` pairs of the position (the top-1 search and the
  beams carried along share most paths), so a group added there is served alike, with the two
  caches below;
* except the ``counts`` group's columns, which depend only on the last segments of a path (the
  longest count pattern) and the candidate: :class:`CountColumns` keeps them per context
  (bounded), so a context once looked up costs a dict lookup afterwards, and looks a new one up
  in :class:`MergedCounts` (every count table in one sorted array, every pattern hashed at
  once: the values of :meth:`NgramCounts.lookup_flat` in ~30 numpy calls instead of ~250).
  With ``smooth`` (which shares their lookups) ``features`` looks the counts up itself,
  uncached;
* and the columns that depend only on the previous segment and the candidate (``geom``'s turn
  and U-turn flag, ``road``, ``fourier``: :meth:`SuccessorModel.segment_columns`):
  :class:`SegmentColumns` computes them once for every (segment, successor) pair of the network
  (Beijing: 125,041 pairs x 48 columns, 24 MB of float32) when the first small request comes;
* and the scores are :meth:`SuccessorModel.score`'s, computed by :class:`NumpyScorer` (the MLPs
  in numpy on the weights' own memory, the log-softmax of each path's few candidates in Python:
  torch's values to float32 rounding, not bit for bit; a model with an ``id`` embedding or a
  ``gru`` is scored by ``score``).

The rows are those of the batch step (tested: every window of a dataset one request at a time
against the batch search, the same paths and the scores to 1e-6, for the groups of
:data:`SMALL_GROUPS`; a model with another group is searched by the batch path); bigger
searches (``roadpred evaluate``, ``/v1/predict/batch``) stay vectorised and never touch the
caches.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from roadpred.candidates import SmallRows
from roadpred.features import NgramCounts, _mix

if TYPE_CHECKING:
    from roadpred.models.successor import Features, Side, SuccessorModel

#: the feature groups the small path is tested with (tests/test_successor_small.py): a model
#: with any other group (``speed``, or one added later) is searched by the batch path
SMALL_GROUPS = frozenset(
    ("counts", "geom", "road", "fourier", "context", "id", "vehicle", "time", "smooth", "gru",
     "ahead"),
)  # fmt: skip


def serves(model: SuccessorModel) -> bool:
    """Whether the small path may search for ``model`` (all its groups in :data:`SMALL_GROUPS`)."""
    return set(model.groups) <= SMALL_GROUPS


#: contexts kept by :class:`CountColumns` (then it starts again empty); a context of the
#: Beijing run (8 count patterns, ~2.5 candidates) takes ~1 KiB, so ~30 MB at most
CACHE_LIMIT = 30_000


class MergedCounts:
    """:meth:`NgramCounts.lookup_flat` (unkeyed, without ``types``) for a few paths: the
    context of every pattern hashed in one pass over the pattern positions, the contexts and
    the grams of all tables each looked up in one sorted array of all tables' keys (with the
    table of each key, so a key of another table never answers). The same values."""

    def __init__(self, counts: NgramCounts) -> None:
        if counts.keyed:
            raise ValueError("MergedCounts: keyed counts are not supported")
        self.counts = counts
        pats = counts.patterns
        width = max(len(p) for p in pats)
        self.dist = np.zeros((width, len(pats)), np.int64)  # right-aligned, 0 = none
        for j, p in enumerate(pats):
            self.dist[width - len(p) :, j] = p
        self.span = np.array([max(p) for p in pats], np.int64)
        self.have = np.array([j + 1 in counts.gram_keys for j in range(len(pats))])
        self.ctx = self._merge(counts.ctx_keys, counts.ctx_counts)
        self.gram = self._merge(counts.gram_keys, counts.gram_counts)

    def _merge(
        self, keys: dict[int, npt.NDArray[np.uint64]], values: dict[int, npt.NDArray[np.float64]]
    ) -> tuple[npt.NDArray[np.uint64], npt.NDArray[np.float64], npt.NDArray[np.int64]]:
        js = sorted(keys)
        k = np.concatenate([np.zeros(0, np.uint64), *(keys[j] for j in js)])
        v = np.concatenate([np.zeros(0), *(values[j] for j in js)])
        t = np.repeat(np.array(js, np.int64), [len(keys[j]) for j in js])
        order = np.argsort(k, kind="stable")
        return k[order], v[order], t[order]

    @staticmethod
    def _find(
        table: tuple[npt.NDArray[np.uint64], npt.NDArray[np.float64], npt.NDArray[np.int64]],
        q: npt.NDArray[np.uint64],
        tab: npt.NDArray[np.int64],
    ) -> npt.NDArray[np.float64]:
        keys, vals, tabs = table
        if not len(keys):
            return np.zeros(q.shape)
        pos = np.minimum(np.searchsorted(keys, q), len(keys) - 1)
        # a run of equal keys (of several tables): the query's table is among them
        hit = keys[pos] == q
        out = np.where(hit & (tabs[pos] == tab), vals[pos], 0.0)
        more = hit & (tabs[pos] != tab)
        if more.any():  # equal hashes in two tables: look along the run
            for i in zip(*np.nonzero(more), strict=True):
                p = int(pos[i])
                while p < len(keys) and keys[p] == q[i]:
                    if tabs[p] == tab[i]:
                        out[i] = vals[p]
                        break
                    p += 1
        return out

    def lookup(
        self, seq: npt.NDArray[np.int64], row: npt.NDArray[np.int64], cand: npt.NDArray[np.int64]
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """``(gram [J, P], ctx [J, M])`` as ``counts.lookup_flat(seq, row, cand)``."""
        m, t_len = seq.shape
        j_n = len(self.span)
        valid = self.have & (self.span <= t_len)
        h = np.broadcast_to(np.arange(1, j_n + 1, dtype=np.uint64), (m, j_n)).copy()
        for d in self.dist:  # one position of every pattern, oldest first
            on = d > 0
            x = seq[:, np.clip(t_len - d, 0, t_len - 1)]
            h = np.where(on, _mix(h, x), h)
        ck = h.T  # [J, M]
        tab = np.broadcast_to(np.arange(1, j_n + 1)[:, None], ck.shape)
        ctxc = np.where(valid[:, None], self._find(self.ctx, ck, tab), 0.0)
        gq = NgramCounts.gram_hash(ck[:, row], cand[None, :])
        tab_g = np.broadcast_to(np.arange(1, j_n + 1)[:, None], gq.shape)
        gram = np.where(valid[:, None], self._find(self.gram, gq, tab_g), 0.0)
        return gram, ctxc


class _PerContext:
    """What :class:`CountColumns` and :class:`ContextRows` share: values kept per context (the
    last ``span`` segments of a path; a shorter path is its own context), at most ``limit`` of
    them (then it starts again empty); ``hits`` / ``misses`` count the contexts looked up."""

    span: int

    def __init__(self, limit: int) -> None:
        if limit < 1:
            raise ValueError(f"limit = {limit} is invalid: must be >= 1")
        self.limit = limit
        self._kept: dict[tuple[int, ...], Any] = {}
        self.hits = self.misses = 0

    def __len__(self) -> int:
        return len(self._kept)

    def clear(self) -> None:
        self._kept.clear()

    def _contexts(
        self, seq: npt.NDArray[np.int64]
    ) -> tuple[list[tuple[int, ...]], npt.NDArray[np.int64], list[tuple[int, ...]]]:
        """The context of each path of ``seq [M, T]``, and the tails and keys of the contexts
        not kept yet (each once, in first-seen order), counted as hits and misses."""
        if len(self._kept) >= self.limit:
            self._kept.clear()
        tails = seq[:, -self.span :] if seq.shape[1] >= self.span else seq
        keys = [tuple(t) for t in tails.tolist()]
        new = {k: i for i, k in enumerate(keys) if k not in self._kept}
        self.misses += len(new)
        self.hits += len(keys) - len(new)
        return keys, tails[list(new.values())], list(new)


class CountColumns(_PerContext):
    """The columns of :meth:`SuccessorModel.count_columns` per context (the last ``span``
    segments of a path, ``span`` the longest count pattern; a shorter path is its own context),
    for ``features(..., count_cache=...)``. At most ``limit`` contexts are kept (then it starts
    again empty); ``hits`` / ``misses`` count the contexts looked up."""

    def __init__(self, model: SuccessorModel, *, limit: int = CACHE_LIMIT) -> None:
        super().__init__(limit)
        self.model, self.counts = model, model.counts
        self.merged = MergedCounts(model.counts)
        self.span = max(max(p) for p in model.counts.patterns)

    def __call__(
        self, seq: npt.NDArray[np.int64], row: npt.NDArray[np.int64], cf: npt.NDArray[np.int64]
    ) -> npt.NDArray[np.float32]:
        """The columns ``[P, W]`` of the candidates ``cf`` after the paths ``seq [M, T]``
        (``row``: each candidate's path, as ``features`` lays them out)."""
        if not len(seq):
            raise ValueError("CountColumns needs at least one path")
        keys, sub, new = self._contexts(seq)
        known = self._kept
        if new:
            r = np.nonzero(self.model._cand[sub[:, -1]] >= 0)[0]
            block = self.compute(sub, r)
            ends = np.cumsum(np.bincount(r, minlength=len(sub)))
            for k, b in zip(new, np.split(block, ends[:-1]), strict=True):
                known[k] = b
        return np.concatenate([known[k] for k in keys])

    def compute(
        self, seq: npt.NDArray[np.int64], row: npt.NDArray[np.int64], *_: Any
    ) -> npt.NDArray[np.float32]:
        """The columns ``[P, W]`` of every candidate after the paths ``seq [M, T]`` (``row``:
        each candidate's path, as ``features`` lays them out), looked up anew (not cached)."""
        m = self.model
        prev = seq[:, -1]
        c = max(int(m._deg[prev].max()), 1)
        cand = m._cand[prev, :c]
        r, colix = np.nonzero(cand >= 0)
        cn = cand[r, colix]
        gram, ctxr = self.merged.lookup(seq, r, cn)
        parts = m.count_columns(self.counts, gram, ctxr[:, r], r, colix, cn, len(seq), c)
        return np.concatenate(parts, axis=1).astype(np.float32, copy=False)


class SegmentColumns:
    """The columns of :meth:`SuccessorModel.segment_columns` (``geom``'s turn and U-turn flag,
    ``road``, ``fourier``) of every (segment, candidate) pair of the network, computed once, for
    ``features(..., segment_cache=...)``."""

    def __init__(self, model: SuccessorModel) -> None:
        self.attrs = model.attrs
        row, colix = np.nonzero(model._cand >= 0)  # every segment's candidates, column order
        parts = model.segment_columns(model._cand[row, colix], row)
        self.table = (
            np.concatenate(parts, axis=1).astype(np.float32, copy=False)
            if parts
            else np.zeros((len(row), 0), np.float32)
        )
        n = np.bincount(row, minlength=len(model._cand))
        self.offsets = np.concatenate([[0], np.cumsum(n)]).tolist()

    def __call__(self, prev: npt.NDArray[np.int64]) -> npt.NDArray[np.float32]:
        """The columns ``[P, W]`` of the candidates after each previous segment ``prev [M]``."""
        o, t = self.offsets, self.table
        return np.concatenate([t[o[p] : o[p + 1]] for p in prev.tolist()])


#: the groups whose every column :class:`ContextRows` serves: each depends on the path's last
#: :data:`~roadpred.models.successor.CTX_LAST` segments and the candidate, except those of
#: :meth:`SuccessorModel.path_layout`, computed per path
ROW_GROUPS = frozenset(("counts", "geom", "road", "fourier", "context"))


class ContextRows(_PerContext):
    """:meth:`SuccessorModel.features` of a few paths from rows kept per context (the last
    ``span`` segments of a path, ``span`` the longest look-back of the model's groups; a shorter
    path is its own context), for a model whose groups are all in :data:`ROW_GROUPS`.

    A new context's rows are computed by ``features`` itself (the batch code, with the small
    path's count lookups and pair table) over the contexts alone; a path's rows are its
    context's, with the columns of :meth:`SuccessorModel.path_layout` (the step's one-hot, the
    bearing from the path's origin, its step along and across it, whether the candidate is on
    the path, the context MLP's distance input) computed per path by the batch's functions.
    The same values bit for bit (tested). At most ``limit`` contexts are kept (then it starts
    again empty); ``hits`` / ``misses`` count the contexts looked up."""

    def __init__(
        self,
        model: SuccessorModel,
        counts: CountColumns,
        segments: SegmentColumns,
        *,
        limit: int = CACHE_LIMIT,
    ) -> None:
        from roadpred.models.successor import CTX_LAST

        super().__init__(limit)
        if not set(model.groups) <= ROW_GROUPS:
            raise ValueError(
                f"ContextRows serves the groups {sorted(ROW_GROUPS)}, not "
                f"{sorted(set(model.groups) - ROW_GROUPS)}"
            )
        self.model, self.counts, self.segments = model, counts, segments
        self.layout = model.path_layout()
        self.span = max(counts.span, CTX_LAST, 4)  # counts, context, geom's last four
        self.geom, self.context = "geom" in model.groups, "context" in model.groups

    def _add(self, tails: npt.NDArray[np.int64], keys: list[tuple[int, ...]]) -> None:
        from roadpred.models.successor import Side

        m = self.model
        f = m.features(
            tails,
            m.counts,
            Side.unknown(len(tails)),
            count_cache=self.counts.compute,
            segment_cache=self.segments,
        )
        f.feats[:, self.layout["step"]] = 0.0  # set per path
        ends = np.cumsum(np.bincount(f.row, minlength=len(tails)))[:-1].tolist()
        for k, b, c in zip(keys, np.split(f.feats, ends), np.split(f.ctx, len(keys)), strict=True):
            self._kept[k] = (b, c)  # c: [1, Fc], for one concatenate per call

    def __call__(self, seq: npt.NDArray[np.int64]) -> Features:
        """``features(seq, model.counts)`` of the paths ``seq [M, T]`` (``T >= l_in``)."""
        from roadpred.models.successor import GRU_IN, Features

        m, lay = self.model, self.layout
        n, t_len = seq.shape
        if not n:
            raise ValueError("ContextRows needs at least one path")
        keys, sub, new = self._contexts(seq)
        if new:
            self._add(sub, new)
        got = [self._kept[k] for k in keys]
        prev = seq[:, -1]
        cand = m._cand[prev, : max(int(m._deg[prev].max()), 1)]
        row, colix = np.nonzero(cand >= 0)
        cf = cand[row, colix]
        feats = np.concatenate([b for b, _ in got])
        feats[:, lay["step"].start + min(t_len - m.config.l_in, m.config.l_out - 1)] = 1.0
        if self.geom or self.context:
            pe, dvec, dist = m.origin(seq)
        if self.geom:
            per = m.origin_columns(seq, row, cf, pe, dvec, dist)
            feats[:, lay["bearing"]] = per[:, 0:2]
            feats[:, lay["along"]] = per[:, 2:4]
            feats[:, lay["on_path"]] = per[:, 4:5]
        if self.context:
            ctx = np.concatenate([c for _, c in got])
            ctx[:, lay["ctx_dist"]] = (np.log1p(dist) / 10.0)[:, None]
        else:
            ctx = np.zeros((n, 0), np.float32)
        return Features(cand, row, colix, feats, ctx, np.zeros((n, 0, GRU_IN), np.float32))


def caches(model: SuccessorModel) -> tuple[CountColumns, SegmentColumns]:
    """The model's caches, made again when its counts or segment attributes were replaced
    (``fit``, a loaded checkpoint)."""
    got: tuple[CountColumns, SegmentColumns] | None = getattr(model, "_small_caches", None)
    if got is None or got[0].counts is not model.counts or got[1].attrs is not model.attrs:
        got = (CountColumns(model), SegmentColumns(model))
        model._small_caches = got  # type: ignore[assignment]
        model._context_rows = None  # type: ignore[assignment]
    return got


def context_rows(model: SuccessorModel) -> ContextRows | None:
    """The model's :class:`ContextRows` (made with :func:`caches`' tables, again when they
    are), or None when a group of the model is not in :data:`ROW_GROUPS`."""
    if not set(model.groups) <= ROW_GROUPS:
        return None
    counts, segments = caches(model)
    got: ContextRows | None = getattr(model, "_context_rows", None)
    if got is None or got.counts is not counts or got.segments is not segments:
        got = ContextRows(model, counts, segments)
        model._context_rows = got  # type: ignore[assignment]
    return got


def _linears(module: Any) -> list[Any] | None:
    """The ``Linear`` layers of an ``nn.Sequential`` of ``Linear`` / ``ReLU`` / ``Dropout``
    layers, a ReLU after every Linear but the last (the successor model's MLPs); None for any
    other module."""
    from torch import nn

    if not isinstance(module, nn.Sequential):
        return None
    kinds, out = [], []
    for layer in module:
        if type(layer) is nn.Linear and layer.bias is not None:
            kinds.append("linear")
            out.append(layer)
        elif type(layer) is nn.ReLU:
            kinds.append("relu")
        elif type(layer) is not nn.Dropout:
            return None
    return out if out and kinds == ["linear", "relu"] * (len(out) - 1) + ["linear"] else None


_Layer = tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]


class NumpyScorer:
    """:meth:`SuccessorModel.score` of a few rows in numpy: a served request's step scores ~8
    rows, where torch's ~20 calls of 5-15 us each are the cost, not the arithmetic. The MLPs
    are the same float32 operations in numpy, the log-softmax over a path's few candidates
    (and the heads' mean probability) is computed in Python floats: the values are torch's up
    to float32 rounding (a matrix product may sum in another order; tested to 1e-6), not bit
    for bit.

    The arrays are views of the parameters' own memory (``Tensor.numpy()``, no copy), so
    weights changed in place (a step of training, ``load_state_dict``) are seen as they are;
    :meth:`of` makes the scorer again when a parameter was replaced or moved, and gives None
    for a model this class does not cover (an ``id`` embedding or ``gru`` group, parameters
    not float32 on the CPU, a module in training mode), which ``score`` then serves."""

    def __init__(self, model: SuccessorModel, seqs: list[Any], linears: list[list[Any]]) -> None:
        self.model, self.seqs = model, seqs
        self.layers = [tuple(s._modules.values()) for s in seqs]
        self.tensors = [(lin, lin.weight, lin.bias) for ls in linears for lin in ls]
        self.ptrs = [(w.data_ptr(), b.data_ptr()) for _, w, b in self.tensors]
        mlps: list[list[_Layer]] = [
            [(lin.weight.detach().numpy().T, lin.bias.detach().numpy()) for lin in ls]
            for ls in linears
        ]  # W.T as a view of the weight: BLAS reads it transposed
        self.ctx = mlps[0] if model.ctx_mlp is not None else None
        self.heads = mlps[1:] if model.ctx_mlp is not None else mlps

    @staticmethod
    def _seqs(model: SuccessorModel) -> list[Any]:
        ms = model._modules  # direct lookups: this runs on every step
        more = ms["more_scorers"]
        assert more is not None
        ctx = [ms["ctx_mlp"]] if ms.get("ctx_mlp") is not None else []
        return [*ctx, ms["scorer"], *more._modules.values()]

    @classmethod
    def of(cls, model: SuccessorModel) -> NumpyScorer | None:
        """The model's scorer (kept on the model while :meth:`valid`), or None."""
        got: NumpyScorer | None = getattr(model, "_numpy_scorer", None)
        if got is not None and got.valid():
            return got
        import torch

        if model.training or model.emb is not None or model.gru is not None:
            return None
        seqs = cls._seqs(model)
        linears = [_linears(s) for s in seqs]
        if any(ls is None for ls in linears) or any(s.training for s in seqs):
            return None
        lins = [lin for ls in linears for lin in ls or []]
        params = [t for lin in lins for t in (lin.weight, lin.bias)]
        if any(t.device.type != "cpu" or t.dtype != torch.float32 for t in params):
            return None
        got = cls(model, seqs, [ls for ls in linears if ls is not None])
        model._numpy_scorer = got  # type: ignore[assignment]
        return got

    def valid(self) -> bool:
        """Whether the model still is in eval mode with the parameters this scorer views (and
        without an embedding or a GRU)."""
        m = self.model
        if m.training or m.emb is not None or m.gru is not None:
            return False
        seqs = self._seqs(m)
        if len(seqs) != len(self.seqs) or any(
            a is not b for a, b in zip(seqs, self.seqs, strict=True)
        ):
            return False  # an MLP replaced
        for seq, layers in zip(seqs, self.layers, strict=True):
            if seq.training or tuple(seq._modules.values()) != layers:
                return False  # in training mode, or a layer replaced
        for (lin, w, b), (pw, pb) in zip(self.tensors, self.ptrs, strict=True):
            ps = lin._parameters
            if ps["weight"] is not w or ps["bias"] is not b:
                return False
            if w.data_ptr() != pw or b.data_ptr() != pb:
                return False
        return True

    @staticmethod
    def _mlp(layers: list[_Layer], x: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        last = len(layers) - 1
        for i, (wt, b) in enumerate(layers):
            x = x @ wt
            x += b
            if i < last:
                np.maximum(x, 0, out=x)
        return x

    def rows(self, f: Features) -> list[tuple[list[int], list[float]]]:
        """Per path of ``f``, its candidates and their log-probabilities under ``score(f)``
        (the valid entries of its rows, in column order; a path without candidates: two empty
        lists, where ``score`` gives ``nan``). The MLPs run in numpy float32; the log-softmax
        over each path's few candidates (and the heads' mean) in Python floats."""
        x = f.feats
        if self.ctx is not None:
            x = np.concatenate([x, self._mlp(self.ctx, f.ctx)[f.row]], axis=1)
        zs = [self._mlp(head, x)[:, 0].tolist() for head in self.heads]
        rows = f.row.tolist()
        cands = f.cand[f.row, f.col].tolist()
        out: list[tuple[list[int], list[float]]] = [([], []) for _ in range(len(f.cand))]
        ix: list[list[int]] = [[] for _ in out]
        for i, (r, c) in enumerate(zip(rows, cands, strict=True)):
            out[r][0].append(c)
            ix[r].append(i)
        for (_, vs), js in zip(out, ix, strict=True):
            if not js:
                continue
            per_head = [_log_softmax([z[j] for j in js]) for z in zs]
            if len(per_head) == 1:
                vs.extend(per_head[0])
            else:
                vs.extend(_log_mean_exp(col) for col in zip(*per_head, strict=True))
        return out


def _log_softmax(z: list[float]) -> list[float]:
    m = max(z)
    lse = m + math.log(sum(math.exp(v - m) for v in z))
    return [v - lse for v in z]


def _log_mean_exp(v: tuple[float, ...]) -> float:
    m = max(v)
    if m == -math.inf:
        return m
    return m + math.log(sum(math.exp(x - m) for x in v) / len(v))


class SmallStep(SmallRows):
    """The successor model's step per path (:class:`roadpred.candidates.SmallRows`) for the
    windows of one search, ``side`` their vehicles / times / fixes; ``batch`` the model's
    vectorised :data:`roadpred.candidates.LiveStepFn` over the same windows."""

    live = True

    def __init__(self, model: SuccessorModel, side: Side, batch: Any) -> None:
        self.model, self.side, self._batch = model, side, batch
        # the scorer, looked up (and checked, NumpyScorer.valid) once per search: the model
        # does not change between the steps of one search
        self._scorer: NumpyScorer | bool | None = False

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
        rows = context_rows(m)
        if rows is not None:  # none of its groups reads the side
            f = rows(seq)
        else:
            counts, segments = caches(m)
            win = np.array([w for _, w in uniq], np.int64)
            f = m.features(
                seq, m.counts, self.side.take(win), count_cache=counts, segment_cache=segments
            )
        if self._scorer is False:
            self._scorer = NumpyScorer.of(m)
        scorer = self._scorer
        if isinstance(scorer, NumpyScorer):
            out = scorer.rows(f)
        else:
            logp = m.score(f).cpu().tolist()  # float32 -> Python floats, as through float64
            out = []
            for cr, lr in zip(f.cand.tolist(), logp, strict=True):
                ok = [j for j, v in enumerate(lr) if v > -math.inf]
                out.append(([cr[j] for j in ok], [lr[j] for j in ok]))
        return [out[uniq[key]] for key in zip(paths, wins, strict=True)]


__all__ = [
    "CACHE_LIMIT",
    "ROW_GROUPS",
    "SMALL_GROUPS",
    "ContextRows",
    "CountColumns",
    "MergedCounts",
    "NumpyScorer",
    "SegmentColumns",
    "SmallStep",
    "caches",
    "context_rows",
    "serves",
]
