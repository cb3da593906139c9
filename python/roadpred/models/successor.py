"""Successor scoring: a small model that, at each output step, scores only the successors of the
previous segment (issue 11).

The Filter is structural: the candidates of step ``t`` are the successors of the segment chosen at
step ``t - 1`` (of the last input segment at step 1), the loss is a softmax over those candidates
only, and the cost of a step does not depend on the size of the network. Every candidate gets a
feature vector, in groups that can be switched off one by one (``succ_groups``, the ablation):

* ``counts`` — the counts as inputs: ``log P(cand | context)`` for the last ``k`` segments,
  ``k = 1..succ_orders`` (6), and with ``succ_skipgrams`` for the skip-gram contexts "previous
  segment + the one 8 / 5 back" (:data:`SKIP_PATTERNS`); the gram and context counts, whether
  each context was seen, the highest order with a hit (the back-off level) and the
  stupid-back-off score of the order-2 and order-3 chains. **Training windows see counts
  computed out of fold** (``succ_folds`` folds over trips, or over matched pieces when the caller
  has no trip ids; the counts of a window never include its own trip), validation and test
  windows the counts of all training windows.
* ``geom`` — turn angle between the previous segment's exit and the candidate's entry heading,
  the candidate's heading against the overall bearing of the path so far (first input segment's
  start -> previous segment's end) and against the bearing of the last four segments, the progress
  of the candidate along the overall bearing, U-turn and revisit flags.
* ``road`` — the candidate's road class (one-hot, ``_link``), class change against the previous
  segment, length, speed limit (where known), in- and out-degree, number of candidates.
* ``fourier`` — Fourier features of the candidate's location (metric midpoint scaled to the
  network's bounding box), so a place can have its own preferences without an id.
* ``context`` — a small MLP over the last eight segments of the path (headings relative to the
  previous segment, lengths, classes) whose output joins every candidate's features.
* ``id`` — an optional embedding of the candidate's segment id (``succ_id_dim > 0``).
* ``vehicle`` — vehicle-conditioned counts: ``log P(cand | last k segments, same vehicle)`` for
  ``k = 1..succ_vehicle_orders`` with their gram / context counts, and whether the vehicle is
  known. Out of fold like ``counts`` (the folds are over trips, so a training window sees the
  counts of its vehicle's *other* trips only); a window without a vehicle (-1, e.g. live input
  without an id, or a vehicle with no training trips) gets zeros: "no vehicle history".
* ``time`` — time of day and day of week (UTC, cyclic) of the window's last input segment, and
  whether it is known.
* ``smooth`` — interpolated absolute-discounting (Kneser-Ney style) probabilities of the orders
  ``1..succ_orders`` (:func:`roadpred.features.discounted_logp`) and the number of distinct
  continuations of each context.
* ``gru`` — a GRU over the last eight segments (relative heading, length, class, location) whose
  final state joins every candidate's features (beside or instead of ``context``).
* ``speed`` — the vehicle's recent speed from its real fixes (the dataset's ``fix`` columns,
  :data:`roadpred.dataset.FIX_FIELDS`: the last fix at or before the last input segment and
  the one before it, nothing later, so nothing leaks from the future as a speed from the
  interpolated ``time`` would): whether it is known, the speed, the fix interval, the metres
  the path has gone past the last fix (the predicted steps included), the speed against the
  candidate's speed limit, and the speed times the turn onto the candidate.
* ``prefix`` — the trip so far beyond the window (the dataset's ``prefix`` columns,
  :data:`roadpred.dataset.PREFIX_FIELDS`: the matched piece up to the last input segment,
  nothing later): the candidate's heading against the bearing from the piece's first segment
  to the previous segment's end and from the segments 16 and 32 back from the last input one,
  the candidate's progress along / across the long bearing, how straight the path has been
  (straight-line metres / path metres, the predicted steps included), the path's length in
  metres and segments, and its age in seconds; each anchor with a flag "known".
* ``ahead`` — lookahead: what can follow the candidate ``c``. For the contexts "the last
  ``k - 1`` segments + ``c``", ``k = 1..succ_ahead_orders``, the best ``log P(n | context)`` over
  ``c``'s successors ``n`` (how surely the path goes on from ``c``), the context's count, whether
  it was seen, and how many successors were seen after it; and the geometry one step further:
  the straightest turn from ``c`` to a successor, the best progress along the overall bearing
  after it, ``c``'s dead end / U-turn-only flags. The counts are the same tables as ``counts``
  (out of fold for training windows).
* ``route`` — route optimality: drivers take near-least-cost routes (and the matched paths of
  sparse fixes are least-cost routes between fixes by construction), so a candidate that makes
  the path a detour is unlikely. For the anchors :data:`ROUTE_BACK` (the input segments 2, 4
  and 8 back from the last input one), the least network cost from the end of the anchor to the
  end of the candidate against the cost along the path so far (the predicted steps included)
  and the candidate (any route to the candidate's end node counts, whichever segment enters it,
  so a U-turn or a loop back shows as a detour): the detour (log metres), the ratio least /
  along, and whether the path via the candidate is a least-cost route to there; each with the
  cost as plain length and as length + the matcher's turn cost (``MatchConfig.turn_cost_m`` per
  radian, the network's own heading tables). One bounded search per (path, anchor, cost),
  directed at the candidates and bounded by the cost along the path
  (``roadpred._core.Network.route_costs``). Needs ``succ_network``;
  the graph (nodes, lengths, the first and last two vertices of each segment) travels in the
  checkpoint.

Scoring: an MLP per candidate (``succ_heads`` of them: an ensemble over the same features,
each trained on its own loss, their probabilities averaged); decoding: greedy, beam search over
candidates, or minimum Bayes risk over the final beam (the hypothesis maximising the sum over
positions of the posterior probability that the position is right, which is what AMR counts):
``succ_decoder``.

Segment attributes come from the network directory ``succ_network`` (from ``network build``); with
none, the geometric and road features are zero and only degrees and counts remain. The model is
fitted by :meth:`SuccessorModel.fit` (``trainable = False`` for the generic training loop, like the
Markov chain: the counts and the gradient steps both happen in ``fit``); attributes and counts
travel in the checkpoint (extra state).
"""

from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F
from torch import nn

from roadpred._errors import ConfigError
from roadpred.candidates import candidate_table, log_softmax_rows
from roadpred.dataset import FIX_FIELDS, PREFIX_FIELDS
from roadpred.features import (
    N_CLASSES,
    NgramCounts,
    SegmentAttributes,
    chain_groups,
    discounted_logp,
    fold_of_rows,
    graph_attributes,
    segment_attributes,
)
from roadpred.models.base import (
    ModelConfig,
    PredictionModel,
    SegmentGraph,
    eval_mode,
    register_model,
    sequential_forward,
)

GROUPS = (
    "counts", "geom", "road", "fourier", "context", "id", "vehicle", "time", "smooth", "gru",
    "ahead", "speed", "route", "prefix",
)  # fmt: skip
#: the ``route`` group's anchors: the input segments this many back from the last input one
ROUTE_BACK = (2, 4, 8)
#: its columns: per anchor and cost (plain, turn-priced) the detour, the ratio, the flag
N_ROUTE = 3 * 2 * len(ROUTE_BACK)
#: the ``speed`` group's columns; speeds are clipped to 0..SPEED_MAX m/s (a matcher's detour
#: between two fixes can give any figure)
N_SPEED = 8
SPEED_MAX = 40.0
#: the ``prefix`` group's columns (:meth:`SuccessorModel._prefix`)
N_PREFIX = 18
GRU_IN = 6
GRU_DIM = 32
N_FREQ = 6
CTX_LAST = 8
#: the ``geom`` columns of :meth:`SuccessorModel.segment_columns` (the turn onto the candidate
#: as cosine and sine, the U-turn flag): they depend on the previous segment and the candidate
PAIR_GEOM = 3
#: skip-gram contexts (distances back, oldest first) counted beside the contiguous orders
SKIP_PATTERNS = ((8, 1), (5, 1))


def _gram_columns(g: npt.NDArray[Any], cx: npt.NDArray[Any]) -> list[npt.NDArray[Any]]:
    """The five feature columns of one count table, from each candidate's gram count ``g`` and
    its context's count ``cx``: ``log P`` (0 where unseen) / 5, seen, ``log1p`` of both / 5,
    context seen."""
    with np.errstate(divide="ignore", invalid="ignore"):
        lp = np.where(g > 0, np.log(g / np.maximum(cx, 1.0)), 0.0)
    return [lp / 5.0, g > 0, np.log1p(g) / 5.0, np.log1p(cx) / 5.0, cx > 0]


@dataclass
class Features:
    """Candidates after each path and their features (flat over the valid candidates)."""

    cand: npt.NDArray[np.int64]  # [M, C], -1 = padding
    row: npt.NDArray[np.int64]  # [P] row of each valid candidate
    col: npt.NDArray[np.int64]  # [P] its column in cand
    feats: npt.NDArray[np.float32]  # [P, F]
    ctx: npt.NDArray[np.float32]  # [M, Fc] per-path context inputs
    path: npt.NDArray[np.float32]  # [M, CTX_LAST, GRU_IN] per-segment inputs of the GRU


@dataclass
class Side:
    """What is known about each path beside its segments (one entry per path)."""

    vehicle: npt.NDArray[np.int64]  # [M] vehicle number of the dataset, -1 = unknown
    time: npt.NDArray[np.float64]  # [M] seconds since 1970-01-01 UTC, NaN = unknown
    fix: npt.NDArray[np.float64]  # [M, 4] the dataset's FIX_FIELDS, NaN = unknown
    #: [M, 6] the dataset's PREFIX_FIELDS, NaN = unknown
    prefix: npt.NDArray[np.float64]

    @classmethod
    def unknown(cls, m: int) -> Side:
        return cls(
            np.full(m, -1, np.int64),
            np.full(m, np.nan, np.float64),
            np.full((m, len(FIX_FIELDS)), np.nan, np.float64),
            np.full((m, len(PREFIX_FIELDS)), np.nan, np.float64),
        )

    @classmethod
    def of(
        cls, m: int, vehicle: Any = None, time: Any = None, fix: Any = None, prefix: Any = None
    ) -> Side:
        s = cls.unknown(m)
        if vehicle is not None:
            s.vehicle = np.asarray(vehicle, np.int64).reshape(m)
        if time is not None:
            s.time = np.asarray(time, np.float64).reshape(m)
        if fix is not None:
            s.fix = np.asarray(fix, np.float64).reshape(m, len(FIX_FIELDS))
        if prefix is not None:
            s.prefix = np.asarray(prefix, np.float64).reshape(m, len(PREFIX_FIELDS))
        return s

    def take(self, rows: npt.NDArray[np.int64]) -> Side:
        return Side(self.vehicle[rows], self.time[rows], self.fix[rows], self.prefix[rows])


def _matcher_turn_cost() -> float:
    """The matcher's turn cost (metres per radian), the one default of ``MatchConfig``."""
    from roadpred.matching import MatchConfig

    return float(MatchConfig().turn_cost_m)


def parse_groups(spec: str) -> tuple[str, ...]:
    groups = tuple(g.strip() for g in spec.split(",") if g.strip())
    bad = [g for g in groups if g not in GROUPS]
    if bad:
        raise ConfigError.invalid("succ_groups", spec, f"unknown {bad}, known {GROUPS}")
    return groups


def _hstack(parts: list[npt.NDArray[Any]], p: int, block: int = 2048) -> npt.NDArray[np.float32]:
    """``np.concatenate(parts, axis=1).astype(np.float32)``, ``block`` rows at a time.

    The same values, 2x faster on the decoding path: most parts are single ``[P, 1]`` columns,
    and one ``concatenate`` over all ``P`` rows writes each of them down a strided column of the
    whole ``[P, F]`` array (one cache line per value), where a block of rows stays in cache.
    """
    out = np.empty((p, sum(x.shape[1] for x in parts)), np.float32)
    if not parts:
        return out
    for i in range(0, p, block):
        out[i : i + block] = np.concatenate([x[i : i + block] for x in parts], axis=1)
    return out


def _angle_feats(a: npt.NDArray[np.float32]) -> list[npt.NDArray[np.float32]]:
    return [np.cos(a), np.sin(a)]


@register_model("successor")
class SuccessorModel(PredictionModel):
    """Candidate scoring over successors (see the module docstring)."""

    trainable = False  # the generic loop calls fit(), which trains by itself
    structural_filter = True  # only successors are ever scored: decoded over candidates

    def __init__(self, config: ModelConfig, graph: SegmentGraph) -> None:
        super().__init__(config)
        self.graph = graph
        self.groups = parse_groups(config.succ_groups)
        if config.succ_decoder not in ("greedy", "beam", "mbr"):
            raise ConfigError.invalid("succ_decoder", config.succ_decoder, "greedy | beam | mbr")
        v = graph.n_segments
        deg = graph.out_degree()
        self._cand, self._deg = candidate_table(graph)
        self.c_max = self._cand.shape[1]
        rows = np.repeat(np.arange(v), deg)
        self._succ_keys = rows.astype(np.int64) * v + graph.succ  # sorted (CSR rows sorted)
        self.attrs: SegmentAttributes = graph_attributes(graph)
        self.n_orders = config.succ_orders
        self.skips = SKIP_PATTERNS if config.succ_skipgrams else ()
        self.counts = NgramCounts(v, self.n_orders, self.skips)
        self.v_orders = config.succ_vehicle_orders
        self.vcounts = NgramCounts(v, self.v_orders, keyed=True)
        self.ahead_orders = min(config.succ_ahead_orders, self.n_orders)
        self._route_graph: dict[str, Any] = {}
        self._route_net: Any = None

        self.n_feat = self._n_features()
        h = config.succ_hidden
        self.ctx_dim = 32 if "context" in self.groups else 0
        self.ctx_mlp = (
            nn.Sequential(nn.Linear(CTX_LAST * 4 + 1, 64), nn.ReLU(), nn.Linear(64, self.ctx_dim))
            if self.ctx_dim
            else None
        )
        self.id_dim = config.succ_id_dim if "id" in self.groups else 0
        self.emb = nn.Embedding(v, self.id_dim) if self.id_dim else None
        self.gru_dim = GRU_DIM if "gru" in self.groups else 0
        self.gru = nn.GRU(GRU_IN, GRU_DIM, batch_first=True) if self.gru_dim else None
        n_in = self.n_feat + self.ctx_dim + self.id_dim + self.gru_dim

        def mlp() -> nn.Sequential:
            return nn.Sequential(
                nn.Linear(n_in, h),
                nn.ReLU(),
                nn.Dropout(config.dropout),
                nn.Linear(h, h),
                nn.ReLU(),
                nn.Linear(h, 1),
            )

        self.scorer = mlp()
        # succ_heads > 1: an ensemble of candidate MLPs over the same features (each trained on
        # its own loss, their probabilities averaged); the first stays `scorer` so checkpoints
        # of one head load as before
        self.more_scorers = nn.ModuleList(mlp() for _ in range(max(config.succ_heads, 1) - 1))

    # ------------------------------------------------------------------ features
    def _n_features(self) -> int:
        n = self.config.l_out  # step one-hot
        if "counts" in self.groups:
            n += self._count_width()
        if "geom" in self.groups:
            n += 10
        if "road" in self.groups:
            n += N_CLASSES + 9
        if "fourier" in self.groups:
            n += 2 * 2 * N_FREQ
        if "vehicle" in self.groups:
            n += 5 * self.v_orders + 1
        if "time" in self.groups:
            n += 5
        if "smooth" in self.groups:
            n += 2 * self.n_orders
        if "ahead" in self.groups:
            n += 4 * self.ahead_orders + 5
        if "speed" in self.groups:
            n += N_SPEED
        if "route" in self.groups:
            n += N_ROUTE
        if "prefix" in self.groups:
            n += N_PREFIX
        return n

    def _count_width(self) -> int:
        """The ``counts`` group's columns: five per table, the two back-off scores, the hit
        level's one-hot, the order-2 probability (:meth:`count_columns`)."""
        return 5 * (self.n_orders + len(self.skips)) + 2 + (self.n_orders + 1) + 1

    def path_layout(self) -> dict[str, slice]:
        """Where :meth:`features` puts the columns that depend on more of a path than its last
        :data:`CTX_LAST` segments and the candidate (the small-request path computes only
        these per path, :class:`roadpred.models.successor_small.ContextRows`): ``step`` (the
        one-hot of the output step), and with ``geom`` ``bearing`` / ``along`` / ``on_path``
        (:meth:`origin_columns`' columns 0-1, 2-3 and 4) in ``feats``; with ``context``
        ``ctx_dist`` in ``ctx``."""
        out = {"step": slice(0, self.config.l_out)}
        g0 = self.config.l_out + (self._count_width() if "counts" in self.groups else 0)
        if "geom" in self.groups:  # turn 2, bearing 2, last-four bearing 2, along 2, U-turn 1
            # the column slices of origin_columns' [P, 5] array
            out |= {
                "bearing": slice(g0 + 2, g0 + 4),
                "along": slice(g0 + 6, g0 + 8),
                "on_path": slice(g0 + 9, g0 + 10),
            }
        if "context" in self.groups:
            out["ctx_dist"] = slice(4 * CTX_LAST, 4 * CTX_LAST + 1)
        return out

    def origin(
        self, seq: npt.NDArray[np.int64]
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """Per path: the end point of its last segment, the vector from its first segment's
        start to there and that vector's length."""
        a = self.attrs
        pe = a.end[seq[:, -1]]
        dvec = pe - a.start[seq[:, 0]]
        return pe, dvec, np.sqrt((dvec**2).sum(axis=1))

    def origin_columns(
        self,
        seq: npt.NDArray[np.int64],
        row: npt.NDArray[np.int64],
        cf: npt.NDArray[np.int64],
        pe: npt.NDArray[np.float32],
        dvec: npt.NDArray[np.float32],
        dist: npt.NDArray[np.float32],
    ) -> npt.NDArray[np.float32]:
        """The ``geom`` columns ``[P, 5]`` of the candidates ``cf [P]`` (of the paths ``row``)
        that depend on the path's origin or all of it (:meth:`path_layout`): the candidate's
        heading against the overall bearing (cos, sin), its step along and across that bearing
        (/ 200 m, clipped to +-5), whether it is on the path already."""
        a = self.attrs
        theta = np.arctan2(dvec[:, 1], dvec[:, 0])
        ang = a.head[cf] - theta[row]
        unit = (dvec / np.maximum(dist, 1.0)[:, None])[row]
        step_vec = a.end[cf] - pe[row]
        out = np.empty((len(cf), 5), np.float32)  # filled by column: no stack calls
        out[:, 0] = np.cos(ang)
        out[:, 1] = np.sin(ang)
        out[:, 2] = (step_vec * unit).sum(-1)
        out[:, 3] = step_vec[:, 0] * unit[:, 1] - step_vec[:, 1] * unit[:, 0]
        out[:, 2:4] = np.minimum(np.maximum(out[:, 2:4] / 200.0, -5), 5)
        out[:, 4] = (seq[row] == cf[:, None]).any(axis=1)
        return out

    def _is_succ(self, a: npt.NDArray[np.int64], b: npt.NDArray[np.int64]) -> npt.NDArray[np.bool_]:
        q = a * self.graph.n_segments + b
        keys = self._succ_keys
        if len(keys) == 0:
            return np.zeros(q.shape, bool)
        pos = np.minimum(np.searchsorted(keys, q), len(keys) - 1)
        return keys[pos] == q

    def features(
        self,
        seq: npt.NDArray[np.int64],
        counts: NgramCounts,
        side: Side | None = None,
        vcounts: NgramCounts | None = None,
        count_cache: Any = None,
        segment_cache: Any = None,
    ) -> Features:
        """Candidates and their features after the paths ``seq [M, T]`` (``T >= l_in``).

        ``side``: vehicle and time of each path (unknown if None); ``vcounts``: the keyed
        vehicle counts to use (default: the model's, of all training windows);
        ``count_cache(seq, row, cf) -> [P, W]``: the ``counts`` group's columns from
        elsewhere (the small-request path's cache, :mod:`roadpred.models.successor_small`;
        not with ``smooth``, which shares their lookups); ``segment_cache(prev) -> [P, W]``:
        the columns of :meth:`segment_columns` from elsewhere (the same path's per-segment
        cache).

        Features are computed for the valid candidates only, flat (``P`` = number of
        (row, candidate) pairs; a padded ``[M, C]`` layout would cost ``C_max / mean degree``,
        about 5x on Beijing, more).
        """
        a = self.attrs
        m, t_len = seq.shape
        side = side if side is not None else Side.unknown(m)
        vcounts = vcounts if vcounts is not None else self.vcounts
        prev = seq[:, -1]
        c = max(int(self._deg[prev].max()) if m else 1, 1)
        cand = self._cand[prev, :c]
        row, colix = np.nonzero(cand >= 0)
        cf = cand[row, colix]
        pv = prev[row]
        p = len(cf)
        parts: list[npt.NDArray[np.float32]] = []

        def col(x: npt.ArrayLike) -> None:
            parts.append(np.asarray(x, np.float32).reshape(p, 1))

        step = min(t_len - self.config.l_in, self.config.l_out - 1)
        onehot = np.zeros((p, self.config.l_out), np.float32)
        onehot[:, step] = 1.0
        parts.append(onehot)

        if count_cache is not None and "smooth" not in self.groups:
            if "counts" in self.groups:  # the small-request path's per-context cache
                parts.append(count_cache(seq, row, cf))
        elif "counts" in self.groups or "smooth" in self.groups:
            if "smooth" in self.groups:
                gram, ctxr, typr = counts.lookup_flat(seq, row, cf, types=True)
            else:
                gram, ctxr = counts.lookup_flat(seq, row, cf)
            ctxc = ctxr[:, row]  # [K, P]
            if "counts" in self.groups:
                parts += self.count_columns(counts, gram, ctxc, row, colix, cf, m, c)

        pe, dvec, dist = self.origin(seq)
        # the columns of (previous segment, candidate) pairs (segment_columns): geom's turn and
        # U-turn flag, then road and fourier
        n_pg = PAIR_GEOM if "geom" in self.groups else 0
        if segment_cache is not None:  # the small-request path's table of every pair
            block = segment_cache(prev)
            turn, uturn, static = [block[:, :2]], [block[:, 2:n_pg]], [block[:, n_pg:]]
        else:
            pair = self.segment_columns(cf, pv)
            turn, uturn, static = pair[:2], pair[2:n_pg], pair[n_pg:]
        if "geom" in self.groups:
            o3 = a.start[seq[:, -min(4, t_len)]]
            d3 = pe - o3
            th3 = np.arctan2(d3[:, 1], d3[:, 0])
            # the candidate's heading against the last four segments' bearing
            ang3 = a.head[cf] - th3[row]
            per = self.origin_columns(seq, row, cf, pe, dvec, dist)
            parts += [
                *turn,  # the turn onto the candidate: cos, sin
                per[:, 0:2],  # against the overall bearing
                np.stack([np.cos(ang3), np.sin(ang3)], axis=1),
                per[:, 2:4],  # along, across
                *uturn,  # the candidate leads straight back into the previous segment
                per[:, 4:5],  # on the path already
            ]
        parts += static
        if "vehicle" in self.groups:
            vg, vc = vcounts.lookup_flat(seq, row, cf, key=side.vehicle)
            for k in range(vcounts.n_tables):
                for column in _gram_columns(vg[k], vc[k][row]):
                    col(column)
            col((side.vehicle >= 0)[row])
        if "time" in self.groups:
            t = side.time[row]
            known = np.isfinite(t)
            t = np.where(known, t, 0.0)
            day = 2.0 * math.pi * np.mod(t, 86400.0) / 86400.0
            week = 2.0 * math.pi * np.mod(t / 86400.0 + 3.0, 7.0) / 7.0  # 0 = Monday (UTC)
            for x in (np.cos(day), np.sin(day), np.cos(week), np.sin(week)):
                col(np.where(known, x, 0.0))
            col(known)
        if "smooth" in self.groups:
            kn = self.n_orders
            typc = typr[:kn][:, row]
            lp = discounted_logp(gram[:kn], ctxc[:kn], typc, self._deg[pv].astype(np.float64))
            for k in range(kn):
                col(np.maximum(lp[k], -25.0) / 5.0)
                col(np.log1p(typc[k]) / 3.0)
        if "ahead" in self.groups:
            parts.append(self._ahead(seq, row, cf, counts, pe, dvec, dist))
        if "speed" in self.groups:
            parts.append(self._speed(seq, row, cf, pv, side))
        if "route" in self.groups:
            parts.append(self._route(seq, row, cf))
        if "prefix" in self.groups:
            parts.append(self._prefix(seq, row, cf, side))
        feats = _hstack(parts, p)

        if "context" in self.groups or "gru" in self.groups:
            # the last CTX_LAST segments (the first repeated on short inputs) and their headings
            # against the previous segment's exit, for the context MLP and the GRU alike
            last = seq[:, -CTX_LAST:]
            if last.shape[1] < CTX_LAST:
                last = np.concatenate(
                    [np.repeat(last[:, :1], CTX_LAST - last.shape[1], axis=1), last], axis=1
                )
            rel = a.head[last] - a.head_out[prev][:, None]
        if "context" in self.groups:
            ctx = np.concatenate(
                [
                    np.cos(rel),
                    np.sin(rel),
                    np.log1p(a.length[last]) / 5.0,
                    a.klass[last] / float(N_CLASSES),
                    (np.log1p(dist) / 10.0)[:, None],
                ],
                axis=1,
            ).astype(np.float32)
        else:
            ctx = np.zeros((m, 0), np.float32)
        if "gru" in self.groups:
            path = np.stack(
                [
                    np.cos(rel),
                    np.sin(rel),
                    np.log1p(a.length[last]) / 5.0,
                    a.klass[last] / float(N_CLASSES),
                    a.loc[last][:, :, 0],
                    a.loc[last][:, :, 1],
                ],
                axis=2,
            ).astype(np.float32)
        else:
            path = np.zeros((m, 0, GRU_IN), np.float32)
        return Features(cand, row, colix, feats, ctx, path)

    def segment_columns(
        self, cf: npt.NDArray[np.int64], pv: npt.NDArray[np.int64]
    ) -> list[npt.NDArray[Any]]:
        """The columns (module docstring) of the candidates ``cf [P]`` after the previous
        segments ``pv [P]`` that depend on those two only: the ``geom`` group's first
        :data:`PAIR_GEOM` (the turn's cosine and sine, the U-turn flag), then the ``road`` and
        ``fourier`` groups' columns; the small-request path keeps them per previous segment (its
        candidates in column order)."""
        a = self.attrs
        p = len(cf)
        parts: list[npt.NDArray[Any]] = []

        def col(x: npt.ArrayLike) -> None:
            parts.append(np.asarray(x, np.float32).reshape(p, 1))

        if "geom" in self.groups:
            turn = a.head_in[cf] - a.head_out[pv]
            col(np.cos(turn))
            col(np.sin(turn))
            col(self._is_succ(cf, pv))
        if "road" in self.groups:
            oh = np.zeros((p, N_CLASSES), np.float32)
            oh[np.arange(p), a.klass[cf]] = 1.0
            parts.append(oh)
            col(a.link[cf])
            col((a.klass[cf] - a.klass[pv]) / 4.0)
            col(a.klass[cf] == a.klass[pv])
            col(np.log1p(a.length[cf]) / 5.0)
            col(a.maxspeed[cf] / 100.0)
            col(a.maxspeed[cf] <= 0)
            col(a.out_deg[cf] / 4.0)
            col(a.in_deg[cf] / 4.0)
            col(self._deg[pv] / 4.0)
        if "fourier" in self.groups:
            freqs = (2.0 ** np.arange(N_FREQ, dtype=np.float32)) * np.float32(math.pi)
            ang = a.loc[cf][:, :, None] * freqs  # [P, 2, N]
            parts.append(np.sin(ang).reshape(p, -1))
            parts.append(np.cos(ang).reshape(p, -1))
        return parts

    def count_columns(
        self,
        counts: NgramCounts,
        gram: npt.NDArray[np.float64],
        ctxc: npt.NDArray[np.float64],
        row: npt.NDArray[np.int64],
        colix: npt.NDArray[np.int64],
        cf: npt.NDArray[np.int64],
        m: int,
        c: int,
    ) -> list[npt.NDArray[Any]]:
        """The ``counts`` group's columns (module docstring) of the candidates ``cf [P]`` (in
        column ``colix`` of path ``row``, ``m`` paths of ``c`` columns) from their lookups
        ``gram [K, P]`` and ``ctxc [K, P]``: they depend on the last segments of each path only
        (the longest pattern), so the small-request path keeps them per context."""
        p, n_tab = len(cf), counts.n_tables
        # every table's five columns at once ([K, P] each), laid out table by table
        five = np.stack(_gram_columns(gram[:n_tab], ctxc[:n_tab]), axis=2)  # [K, P, 5]
        parts: list[npt.NDArray[Any]] = [
            five.astype(np.float32).transpose(1, 0, 2).reshape(p, 5 * n_tab)
        ]

        def col(x: npt.ArrayLike) -> None:
            parts.append(np.asarray(x, np.float32).reshape(p, 1))

        # the highest order whose gram was seen (0: none)
        seen = gram[: self.n_orders] > 0
        hit_level = np.zeros(p, np.int64)
        if len(seen):
            hit_level = np.where(seen.any(axis=0), len(seen) - seen[::-1].argmax(axis=0), 0)
        alpha = self.config.markov_backoff
        s2 = counts.backoff_scores(gram, ctxc, cf, order=2, alpha=alpha)
        s3 = counts.backoff_scores(gram, ctxc, cf, order=3, alpha=alpha)
        col(np.maximum(s2, -25.0) / 5.0)
        col(np.maximum(s3, -25.0) / 5.0)
        lvl = np.zeros((p, self.n_orders + 1), np.float32)
        lvl[np.arange(p), hit_level] = 1.0
        parts.append(lvl)
        full = np.full((m, c), -np.inf)
        full[row, colix] = s2
        col(np.exp(log_softmax_rows(full))[row, colix])
        return parts

    def _ahead(
        self,
        seq: npt.NDArray[np.int64],
        row: npt.NDArray[np.int64],
        cf: npt.NDArray[np.int64],
        counts: NgramCounts,
        pe: npt.NDArray[np.float32],
        dvec: npt.NDArray[np.float32],
        dist: npt.NDArray[np.float32],
    ) -> npt.NDArray[np.float32]:
        """The ``ahead`` group ``[P, 4 * ahead_orders + 5]`` (module docstring): each candidate
        ``cf[i]`` appended to the last ``ahead_orders - 1`` segments of path ``row[i]``, and the
        counts / geometry of its own successors."""
        a = self.attrs
        p = len(cf)
        ko = self.ahead_orders
        out = np.zeros((p, 4 * ko + 5), np.float32)
        if p == 0:
            return out
        # the extended paths: only their last ko columns, so lookup_flat uses the contiguous
        # orders 1..ko and skips every pattern (order or skip-gram) that reaches further back
        tail = seq[row, seq.shape[1] - (ko - 1) :] if ko > 1 else np.zeros((p, 0), np.int64)
        ext = np.concatenate([tail, cf[:, None]], axis=1)
        cn = max(int(self._deg[cf].max()), 1)
        nxt = self._cand[cf, :cn]  # [P, Cn] successors of each candidate, -1 = padding
        r2, c2 = np.nonzero(nxt >= 0)
        nf = nxt[r2, c2]
        gram, ctxc = counts.lookup_flat(ext, r2, nf)
        for k in range(ko):
            g, cx = gram[k], ctxc[k]
            with np.errstate(divide="ignore", invalid="ignore"):
                lp = np.where(g > 0, np.log(g / np.maximum(cx[r2], 1.0)), -np.inf)
            best = np.full(p, -np.inf)
            np.maximum.at(best, r2, lp)
            seen_n = np.bincount(r2, weights=(g > 0).astype(np.float64), minlength=p)
            out[:, 4 * k] = np.where(np.isfinite(best), best, -10.0) / 5.0
            out[:, 4 * k + 1] = np.log1p(cx) / 5.0
            out[:, 4 * k + 2] = cx > 0
            out[:, 4 * k + 3] = seen_n / 4.0
        # one step of geometry further: the straightest continuation, the best progress
        turn = a.head_in[nf] - a.head_out[cf[r2]]
        straight = np.full(p, -1.0)
        np.maximum.at(straight, r2, np.cos(turn))
        unit = dvec / np.maximum(dist, 1.0)[:, None]
        prog = ((a.end[nf] - pe[row[r2]]) * unit[row[r2]]).sum(-1) / 200.0
        best_prog = np.full(p, -5.0)
        np.maximum.at(best_prog, r2, np.clip(prog, -5, 5))
        uturn = self._is_succ(nf, cf[r2])  # n leads straight back into c: c's reverse
        n_fwd = np.bincount(r2, weights=(~uturn).astype(np.float64), minlength=p)
        j = 4 * ko
        out[:, j] = straight
        out[:, j + 1] = best_prog
        dead = a.out_deg[cf] == 0  # (the candidate table gives a dead end itself as successor)
        out[:, j + 2] = dead
        out[:, j + 3] = ~dead & (n_fwd == 0)
        out[:, j + 4] = n_fwd / 4.0
        return out

    def _speed(
        self,
        seq: npt.NDArray[np.int64],
        row: npt.NDArray[np.int64],
        cf: npt.NDArray[np.int64],
        pv: npt.NDArray[np.int64],
        side: Side,
    ) -> npt.NDArray[np.float32]:
        """The ``speed`` group ``[P, N_SPEED]`` (module docstring) from ``side.fix``: the
        fixes at or before the last *input* segment; the output steps so far only add their
        lengths to the metres past the last fix."""
        a = self.attrs
        fix = side.fix
        dt, dist, ahead = fix[:, 1], fix[:, 2], fix[:, 3]
        known = np.isfinite(dt) & np.isfinite(dist) & (np.nan_to_num(dt) > 0)
        speed = np.nan_to_num(dist) / np.where(known, dt, 1.0)
        v = np.where(known, np.clip(speed, 0.0, SPEED_MAX), 0.0)
        past = seq[:, self.config.l_in :]
        gone = np.nan_to_num(ahead) + a.length[past].astype(np.float64).sum(axis=1)
        has_ahead = np.isfinite(ahead)
        out = np.zeros((len(cf), N_SPEED), np.float32)
        if not len(cf):
            return out
        kr, vr = known[row], v[row]
        ms = a.maxspeed[cf].astype(np.float64) / 3.6  # m/s; 0 = unknown
        turn = a.head_in[cf] - a.head_out[pv]
        out[:, 0] = kr
        out[:, 1] = vr / 15.0
        out[:, 2] = np.where(kr, np.log1p(np.nan_to_num(dt)[row]) / 5.0, 0.0)
        out[:, 3] = np.where(has_ahead[row], np.log1p(np.maximum(gone[row], 0.0)) / 7.0, 0.0)
        out[:, 4] = np.where(kr & (ms > 0), np.clip(vr / np.maximum(ms, 1e-3), 0, 3), 0.0)
        out[:, 5] = kr & (ms > 0)
        out[:, 6] = vr / 15.0 * np.cos(turn)
        out[:, 7] = vr / 15.0 * np.abs(np.sin(turn))
        return out

    def _prefix(
        self,
        seq: npt.NDArray[np.int64],
        row: npt.NDArray[np.int64],
        cf: npt.NDArray[np.int64],
        side: Side,
    ) -> npt.NDArray[np.float32]:
        """The ``prefix`` group ``[P, N_PREFIX]`` (module docstring) from ``side.prefix``: the
        piece up to the last *input* segment; the output steps so far move the current position
        (the end of ``seq``'s last segment) and add their lengths and segments."""
        a = self.attrs
        pre = side.prefix
        out = np.zeros((len(cf), N_PREFIX), np.float32)
        if not len(cf):
            return out
        pe = a.end[seq[:, -1]].astype(np.float64)  # [M, 2] where the path is now
        past = seq[:, self.config.l_in :]  # the steps predicted so far
        j = 0
        for i in range(3):  # the anchors: the piece's first segment, 16 and 32 back
            known = np.isfinite(pre[:, i])
            seg = np.where(known, pre[:, i], 0).astype(np.int64)
            d = pe - a.start[seg]
            far = known & (np.hypot(d[:, 0], d[:, 1]) >= 1.0)
            ang = a.head[cf] - np.arctan2(d[:, 1], d[:, 0])[row]
            out[:, j] = known[row]
            out[:, j + 1] = np.where(far[row], np.cos(ang), 0.0)
            out[:, j + 2] = np.where(far[row], np.sin(ang), 0.0)
            j += 3
            if i == 0:  # the long bearing: progress along / across it, straightness
                dist = np.hypot(d[:, 0], d[:, 1])
                unit = (d / np.maximum(dist, 1.0)[:, None])[row]
                step_vec = a.end[cf] - pe[row]
                along = (step_vec * unit).sum(-1)
                across = step_vec[:, 0] * unit[:, 1] - step_vec[:, 1] * unit[:, 0]
                out[:, j] = np.where(far[row], np.clip(along / 200.0, -5, 5), 0.0)
                out[:, j + 1] = np.where(far[row], np.clip(across / 200.0, -5, 5), 0.0)
                metres = pre[:, 4] + a.length[past].astype(np.float64).sum(axis=1)
                has_m = known & np.isfinite(metres)
                path_m = np.where(has_m, metres, 0.0)
                out[:, j + 2] = has_m[row]
                out[:, j + 3] = np.where(
                    has_m, np.clip(dist / np.maximum(path_m, 1.0), 0.0, 1.5), 0.0
                )[row]
                out[:, j + 4] = (np.log1p(path_m) / 10.0)[row]
                out[:, j + 5] = np.where(known, np.log1p(dist) / 10.0, 0.0)[row]
                n_seg = np.where(known, np.nan_to_num(pre[:, 3]) + past.shape[1], 0.0)
                out[:, j + 6] = (np.log1p(n_seg) / 5.0)[row]
                j += 7
        age = pre[:, 5]
        has_age = np.isfinite(age)
        out[:, j] = has_age[row]
        age_s = np.maximum(np.nan_to_num(age), 0.0)
        out[:, j + 1] = np.where(has_age, np.log1p(age_s) / 8.0, 0.0)[row]
        return out

    def _route(
        self, seq: npt.NDArray[np.int64], row: npt.NDArray[np.int64], cf: npt.NDArray[np.int64]
    ) -> npt.NDArray[np.float32]:
        """The ``route`` group ``[P, N_ROUTE]`` (module docstring): only the path ``seq`` (the
        input and the steps predicted so far) and the network, nothing of the targets."""
        net = self._route_core()
        m, t_len = seq.shape
        p = len(cf)
        out = np.zeros((p, N_ROUTE), np.float32)
        if not p:
            return out
        length = self._route_graph["length"]
        u32 = np.uint32
        ang = net.turn_angles(seq[:, :-1].ravel().astype(u32), seq[:, 1:].ravel().astype(u32))
        ang = ang.reshape(m, t_len - 1)
        cang = net.turn_angles(seq[row, -1].astype(u32), cf.astype(u32))
        # metres and radians from the end of position j to the start of the candidate: the
        # segments after j, the turns from j on
        seg_len = length[seq]
        len_after = np.cumsum(seg_len[:, ::-1], axis=1)[:, ::-1] - seg_len  # [M, T]
        turn_from = np.concatenate([np.cumsum(ang[:, ::-1], axis=1)[:, ::-1],
                                    np.zeros((m, 1))], axis=1)  # fmt: skip
        n_per_row = np.bincount(row, minlength=m)
        offsets = np.concatenate([[0], np.cumsum(n_per_row)]).astype(np.uint64)
        targets = cf.astype(u32)
        lc = length[cf]
        col = 0  # the metres below are from the end of the anchor (its own length is in neither)
        for back in ROUTE_BACK:
            j = max(self.config.l_in - back, 0)
            for tc in (0.0, self._route_turn_cost):
                along = len_after[row, j] + lc + tc * (turn_from[row, j] + cang)  # to c's end
                bound = np.zeros(m)
                np.maximum.at(bound, row, along * (1.0 + 1e-9) + 1e-6)
                # the least cost to c's end node, by whichever segment enters it
                least = net.route_costs(
                    seq[:, j].astype(u32), offsets, targets, bound, turn_cost_m=tc
                )
                least = np.minimum(least, along)  # the path itself is a route (float rounding)
                detour = along - least
                out[:, col] = np.log1p(detour) / 7.0
                out[:, col + 1] = least / np.maximum(along, 1e-6)
                out[:, col + 2] = detour <= 1e-3 * along + 0.5
                col += 3
        return out

    def _route_core(self) -> Any:
        """The ``_core.Network`` of the ``route`` group, from the graph kept in the model."""
        if self._route_net is None:
            g = self._route_graph
            if not g:
                raise ConfigError(
                    "succ_groups has 'route', which needs the network: set succ_network "
                    "(`roadpred train --succ-network NET`) before fitting"
                )
            from roadpred import _core

            self._route_net = _core.Network(
                int(g["n_nodes"][0]), g["u"], g["v"], g["length"], g["geom_offsets"], g["xy"],
                drop_uturns=bool(g["drop_uturns"][0]),
            )  # fmt: skip
        return self._route_net

    def _set_route_graph(self, net: Any) -> None:
        """Keep what the ``route`` searches need of ``net`` (a RoadNetwork): nodes, lengths and
        each segment's first two and last two vertices (all its turn angles and straight-line
        bounds need), so that the checkpoint holds the graph."""
        off = np.asarray(net.geom_offsets, np.int64)
        n_v = np.diff(off)
        keep = np.zeros(int(off[-1]), bool)
        for k in (0, 1):
            keep[off[:-1] + k] = True
            keep[off[1:] - 1 - k] = True
        new_off = np.concatenate([[0], np.cumsum(np.minimum(n_v, 4))]).astype(np.uint32)
        self._route_graph = {
            "n_nodes": np.array([len(net.node_id)], np.int64),
            "u": np.array(net.u_idx, np.uint32),
            "v": np.array(net.v_idx, np.uint32),
            "length": np.array(net.length_m, np.float64),
            "geom_offsets": new_off,
            "xy": np.array(np.asarray(net.xy, np.float64)[keep]),
            "drop_uturns": np.array([bool(net.drop_uturns)], np.int64),
            "turn_cost_m": np.array([_matcher_turn_cost()], np.float64),
        }
        self._route_net = None

    @property
    def _route_turn_cost(self) -> float:
        return float(self._route_graph["turn_cost_m"][0])

    def score(self, f: Features, *, per_head: bool = False) -> torch.Tensor:
        """Log-probabilities over the candidates ``[M, C]`` (``-inf`` on padding): with
        ``succ_heads > 1`` the log of the heads' mean probability, or with ``per_head`` each
        head's ``[H, M, C]``."""
        # the scorer's first weight: next(self.parameters()) costs twice as much, per call
        w = self.scorer[0].weight
        assert isinstance(w, torch.Tensor)
        dev = w.device
        x = torch.from_numpy(f.feats).to(dev)
        row = torch.from_numpy(f.row).to(dev)
        pieces = [x]
        if self.ctx_mlp is not None:
            pieces.append(sequential_forward(self.ctx_mlp, torch.from_numpy(f.ctx).to(dev))[row])
        if self.emb is not None:
            pieces.append(self.emb(torch.from_numpy(f.cand[f.row, f.col]).to(dev)))
        if self.gru is not None:
            _, h_n = self.gru(torch.from_numpy(f.path).to(dev))
            pieces.append(h_n[-1][row])
        xin = torch.cat(pieces, dim=1)
        col = torch.from_numpy(f.col).to(dev)
        heads = []
        for scorer in [self.scorer, *self.more_scorers]:
            z = sequential_forward(scorer, xin).squeeze(1)
            full = torch.full(f.cand.shape, float("-inf"), device=dev, dtype=z.dtype)
            heads.append(F.log_softmax(full.index_put((row, col), z), dim=1))
        if per_head:
            return torch.stack(heads)
        if len(heads) == 1:
            return heads[0]
        return torch.logsumexp(torch.stack(heads), dim=0) - math.log(len(heads))

    # ------------------------------------------------------------------ fitting
    def fit(
        self,
        src: npt.NDArray[np.int64],
        tgt: npt.NDArray[np.int64],
        groups: npt.NDArray[np.int64] | None = None,
        *,
        vehicle: npt.NDArray[np.int64] | None = None,
        time: npt.NDArray[np.float64] | None = None,
        fix: npt.NDArray[np.float64] | None = None,
        prefix: npt.NDArray[np.float64] | None = None,
        log: Any = None,
    ) -> None:
        """Count, then train the scorer on out-of-fold counts (see the module docstring).

        ``groups`` (e.g. trip ids per window) define the folds; without them the windows are
        grouped by matched piece (:func:`roadpred.features.chain_groups`). ``vehicle`` /
        ``time`` / ``fix`` / ``prefix``: per training window (the ``vehicle``, ``time``,
        ``speed`` and ``prefix`` groups; unknown if None).
        """
        cfg = self.config
        src = np.asarray(src, np.int64)
        tgt = np.asarray(tgt, np.int64)
        seqs = np.concatenate([src, tgt], axis=1)
        v = self.graph.n_segments
        if cfg.succ_network:
            from roadpred.network import network_load

            net = network_load(cfg.succ_network)
            if net.n_segments != v:
                raise ConfigError(
                    f"succ_network = {cfg.succ_network!r} has {net.n_segments} segments, "
                    f"the dataset {v}"
                )
            self.attrs = segment_attributes(net, self.graph)
            if "route" in self.groups:
                self._set_route_graph(net)
        t0 = _time.perf_counter()
        side = Side.of(len(src), vehicle, time, fix, prefix)
        if "prefix" in self.groups and len(src) and not np.isfinite(side.prefix[:, 0]).any():
            raise ConfigError(
                "succ_groups has 'prefix', but no training window knows its piece so far: build "
                "the dataset with `roadpred dataset build --prefix`"
            )
        if "speed" in self.groups and len(src) and not np.isfinite(side.fix[:, 1]).any():
            raise ConfigError(
                "succ_groups has 'speed', but no training window knows its fixes: build the "
                "dataset with `roadpred dataset build --fixes` (from a matched file with the "
                "t, cpath_index and offsets columns that `roadpred match` writes)"
            )
        if groups is None:
            groups = chain_groups(src, tgt)
        k = max(cfg.succ_folds, 2)
        fold, fold_counts, fold_vcounts = self.count_folds(seqs, np.asarray(groups), side, k)
        if log:
            log(f"counts: {_time.perf_counter() - t0:.1f} s ({k} folds)")

        opt = torch.optim.AdamW(self.parameters(), lr=cfg.succ_lr, weight_decay=1e-4)
        bs = cfg.succ_batch
        fold_rows = [np.flatnonzero(fold == f) for f in range(k)]
        n_batches = sum(math.ceil(len(r) / bs) for r in fold_rows)
        total = n_batches * cfg.succ_epochs
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt,
            lambda s: (
                min(1.0, (s + 1) / max(1, total // 50))
                * 0.5
                * (1 + math.cos(math.pi * min(s, total) / max(total, 1)))
            ),
        )
        rng = np.random.default_rng(torch.initial_seed() % 2**32)  # torch.manual_seed(seed)
        self.train()
        for epoch in range(cfg.succ_epochs):
            t1 = _time.perf_counter()
            batches = []
            for f, r in enumerate(fold_rows):
                p = rng.permutation(r)
                batches += [(f, p[i : i + bs]) for i in range(0, len(p), bs)]
            order = rng.permutation(len(batches))
            tot, nb = 0.0, 0
            for bi in order:
                f, idx = batches[bi]
                loss = self._batch_loss(
                    src[idx], tgt[idx], fold_counts[f], side.take(idx), fold_vcounts[f]
                )
                opt.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(self.parameters(), 1.0)
                opt.step()
                sched.step()
                tot += float(loss.detach())
                nb += 1
            if log:
                log(
                    f"epoch {epoch + 1}/{cfg.succ_epochs}: loss {tot / max(nb, 1):.4f}, "
                    f"{_time.perf_counter() - t1:.1f} s"
                )
        self.eval()
        self.counts.build_index()
        self.vcounts.build_index()

    def count_folds(
        self, seqs: npt.NDArray[np.int64], groups: npt.NDArray[np.int64], side: Side, k: int
    ) -> tuple[npt.NDArray[np.int64], list[NgramCounts], list[NgramCounts]]:
        """Count all windows ``seqs`` (the model's tables) and, for each of ``k`` folds over
        ``groups``, the windows outside the fold: ``(fold [N], counts, vehicle counts)``.

        A training window of fold ``f`` is scored with the tables of fold ``f``, which never
        hold its own group (trip): the vehicle tables then hold its vehicle's other trips only.
        """
        v = self.graph.n_segments
        self.counts = NgramCounts.from_windows(seqs, v, self.n_orders, self.skips)
        use_v = "vehicle" in self.groups
        if use_v:
            self.vcounts = NgramCounts.from_windows(seqs, v, self.v_orders, key=side.vehicle)
        fold = fold_of_rows(groups, k, seed=0)
        fold_counts, fold_vcounts = [], []
        for f in range(k):
            out = fold != f
            fold_counts.append(NgramCounts.from_windows(seqs[out], v, self.n_orders, self.skips))
            fold_vcounts.append(
                NgramCounts.from_windows(seqs[out], v, self.v_orders, key=side.vehicle[out])
                if use_v
                else self.vcounts
            )
        return fold, fold_counts, fold_vcounts

    def _batch_loss(
        self,
        src: npt.NDArray[np.int64],
        tgt: npt.NDArray[np.int64],
        counts: NgramCounts,
        side: Side | None = None,
        vcounts: NgramCounts | None = None,
    ) -> torch.Tensor:
        losses = []
        for t in range(tgt.shape[1]):
            seq = np.concatenate([src, tgt[:, :t]], axis=1)
            f = self.features(seq, counts, side, vcounts)
            hit = f.cand == tgt[:, t : t + 1]
            ok = hit.any(axis=1)
            if not ok.any():
                continue
            logp = self.score(f, per_head=True)[:, torch.from_numpy(ok)]  # [H, M_ok, C]
            target = torch.from_numpy(hit[ok].argmax(axis=1)).to(logp.device)
            h = logp.shape[0]
            losses.append(F.nll_loss(logp.flatten(0, 1), target.repeat(h), reduction="sum") / h)
        n = tgt.size
        return torch.stack(losses).sum() / n

    # ------------------------------------------------------------------ state
    def get_extra_state(self) -> dict[str, Any]:
        st: dict[str, Any] = {}
        for name, val in self.attrs.to_dict().items():
            st[f"attr_{name}"] = torch.as_tensor(np.asarray(val))
        for name, val in self.counts.state().items():
            st[f"count_{name}"] = torch.from_numpy(np.ascontiguousarray(val))
        if "vehicle" in self.groups:
            for name, val in self.vcounts.state().items():
                st[f"vcount_{name}"] = torch.from_numpy(np.ascontiguousarray(val))
        for name, val in self._route_graph.items():
            kind = np.int64 if val.dtype == np.uint32 else val.dtype  # torch has no uint32 math
            st[f"route_{name}"] = torch.from_numpy(np.ascontiguousarray(val, dtype=kind))
        return st

    def set_extra_state(self, state: Any) -> None:
        attrs = {k[5:]: v.numpy() for k, v in state.items() if k.startswith("attr_")}
        if attrs:
            attrs["has_geometry"] = bool(attrs["has_geometry"])
            self.attrs = SegmentAttributes.from_dict(attrs)
        cnt = {k[6:]: v.numpy() for k, v in state.items() if k.startswith("count_")}
        if cnt:
            self.counts = NgramCounts.from_state(cnt)
        route = {k[6:]: v.numpy() for k, v in state.items() if k.startswith("route_")}
        if route:
            for name in ("u", "v", "geom_offsets"):
                route[name] = route[name].astype(np.uint32)
            self._route_graph, self._route_net = route, None
        vcnt = {k[7:]: v.numpy() for k, v in state.items() if k.startswith("vcount_")}
        if vcnt:
            self.vcounts = NgramCounts.from_state(vcnt)
        self.counts.build_index()  # decoding looks every candidate up in them
        self.vcounts.build_index()

    # ------------------------------------------------------------------ decoding
    def encode(self, src: torch.Tensor) -> torch.Tensor:
        return src

    def select(self, memory: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        return memory.index_select(0, index)

    @torch.no_grad()
    def decode_step(
        self, memory: torch.Tensor, src: torch.Tensor, prefix: torch.Tensor
    ) -> torch.Tensor:
        """Log-probabilities ``[B, V]``: the candidates' scores, ``-inf`` elsewhere (so the
        generic decoders and the Filter work; :meth:`predict_fast` is the fast path)."""
        seq = torch.cat([src, prefix], dim=1).cpu().numpy()
        f = self.features(seq, self.counts)
        cand = f.cand
        logp = self.score(f).cpu()
        out = torch.full((len(seq), self.graph.n_segments), float("-inf"))
        rows = torch.arange(len(seq))[:, None].expand_as(logp)
        ok = torch.from_numpy(cand >= 0)
        out[rows[ok], torch.from_numpy(cand)[ok]] = logp[ok]
        return out.to(src.device)

    @torch.no_grad()
    def predict_fast(
        self,
        src: npt.NDArray[np.int64],
        *,
        l_out: int,
        beam: int = 1,
        top_k: int = 5,
        decoder: str | None = None,
        batch_size: int = 4096,
        vehicle: npt.NDArray[np.int64] | None = None,
        time: npt.NDArray[np.float64] | None = None,
        fix: npt.NDArray[np.float64] | None = None,
        prefix: npt.NDArray[np.float64] | None = None,
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
        """Decode ``src [N, L_in]`` over candidates: ``(pred [N, L_out], topk_first [N, top_k])``.

        ``decoder``: ``greedy`` | ``beam`` | ``mbr`` (default: ``succ_decoder``; ``beam > 1``
        with the default greedy means beam search). Beam width: ``beam`` if > 1 else
        ``succ_beam``. ``vehicle`` / ``time`` / ``fix`` / ``prefix``: per window (the
        ``vehicle`` / ``time`` / ``speed`` / ``prefix`` groups; unknown if None).
        """
        out = self.predict_fast_search(
            src, l_out=l_out, beam=beam, top_k=top_k, decoder=decoder, batch_size=batch_size,
            vehicle=vehicle, time=time, fix=fix, prefix=prefix,
        )  # fmt: skip
        return out.pred, out.topk_first

    @torch.no_grad()
    def predict_fast_search(
        self,
        src: npt.NDArray[np.int64],
        *,
        l_out: int,
        beam: int = 1,
        top_k: int = 5,
        beams: int = 0,
        decoder: str | None = None,
        batch_size: int = 4096,
        vehicle: npt.NDArray[np.int64] | None = None,
        time: npt.NDArray[np.float64] | None = None,
        fix: npt.NDArray[np.float64] | None = None,
        prefix: npt.NDArray[np.float64] | None = None,
    ) -> Any:
        """:meth:`predict_fast` as a :class:`roadpred.candidates.CandidateSearch`: its search,
        its scores and, with ``beams > 0``, the final beams of a width-``beams`` beam search run
        in the same step calls (``roadpred.decode.predict_with_topk``). At most
        :data:`roadpred.candidates.SMALL_MAX_WINDOWS` windows (a served request) are searched
        per path with cached columns (:mod:`roadpred.models.successor_small`), the same
        answers."""
        from roadpred.candidates import SMALL_MAX_WINDOWS, candidate_search

        eval_mode(self)
        dec = decoder or self.config.succ_decoder
        if dec == "greedy" and beam > 1:
            dec = "beam"
        width = 1 if dec == "greedy" else (beam if beam > 1 else self.config.succ_beam)
        src = np.asarray(src, np.int64)
        side = Side.of(len(src), vehicle, time, fix, prefix)

        def step(seq: Any, alive: Any, window: Any) -> tuple[Any, Any]:
            if alive is None:  # greedy, and beams once every window fills its beam
                f = self.features(seq, self.counts, side.take(window))
                return f.cand, self.score(f).cpu().numpy().astype(np.float64)
            # the empty beams of windows with fewer continuations than the beam width
            # (most of the second step's rows) are not scored: their hypotheses stay -inf
            rows = np.flatnonzero(alive)
            f = self.features(seq[rows], self.counts, side.take(window[rows]))
            prev = seq[:, -1]
            cand = self._cand[prev, : max(int(self._deg[prev].max()), 1)]
            logp = np.full(cand.shape, -np.inf)
            logp[rows, : f.cand.shape[1]] = self.score(f).cpu().numpy()
            return cand, logp

        from roadpred.models import successor_small as small

        if len(src) <= SMALL_MAX_WINDOWS and small.serves(self):  # a served request
            return candidate_search(
                small.SmallStep(self, side, step), src, l_out=l_out, width=width,
                mbr=dec == "mbr", top_k=top_k, beams=beams,
            )  # fmt: skip
        return candidate_search(
            step, src, l_out=l_out, width=width, mbr=dec == "mbr", top_k=top_k, beams=beams,
            batch_size=batch_size, live=True,
        )  # fmt: skip

    def clear_context_cache(self) -> None:
        """Forget the small-request path's cached contexts (the ``counts`` columns and the rows
        per context, :mod:`roadpred.models.successor_small`; its tables of the network stay)."""
        got = getattr(self, "_small_caches", None)
        if got is not None:
            got[0].clear()
        rows = getattr(self, "_context_rows", None)
        if rows is not None:
            rows.clear()

    def extra_repr(self) -> str:
        return (
            f"groups={','.join(self.groups)}, n_features={self.n_feat}, "
            f"hidden={self.config.succ_hidden}, heads={1 + len(self.more_scorers)}, "
            f"c_max={self.c_max}"
        )
