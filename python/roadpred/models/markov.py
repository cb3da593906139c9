"""Order-``k`` Markov chain baseline with back-off (the paper's "Markov", Tables IV and V).

Counts ``c(context, next)`` of every order ``1..k`` are taken from the training windows (input
and target together). The score of the next segment ``w`` after the sequence so far is the
"stupid back-off" of Brants et al. (2007)::

    S_k(w) = c(ctx_k, w) / c(ctx_k)      if c(ctx_k, w) > 0
           = alpha * S_{k-1}(w)          otherwise
    S_0(w) = (c(w) + 1) / (N + V)        (add-one unigram, so every segment keeps a score)

with ``ctx_k`` the last ``k`` segments. An order whose context was never seen is skipped.
``decode_step`` returns ``log S`` as logits, so the Filter and the decoders treat the chain like
any other model. The counts travel in ``state_dict`` (as extra state), so checkpoints work as for
the neural models; the chain has no parameters and is not trained by gradient
(``trainable = False``; the training loop calls :meth:`MarkovChain.fit` once).
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from roadpred.models.base import ModelConfig, PredictionModel, SegmentGraph, register_model

#: :meth:`MarkovChain.predict_fast_search` keeps the steps (and their context caches) of at
#: most this many ``(filtered, n_top)`` at once, least recently used dropped first
MAX_CACHED_STEPS = 4


def _pad(x: npt.NDArray[Any], width: int, fill: float) -> npt.NDArray[Any]:
    """``x [M, C]`` padded with ``fill`` to ``width`` columns."""
    if x.shape[1] >= width:
        return x.copy()
    return np.concatenate([x, np.full((len(x), width - x.shape[1]), fill, x.dtype)], axis=1)


@register_model("markov")
class MarkovChain(PredictionModel):
    """Back-off Markov chain over dense segment indices (see the module docstring)."""

    trainable = False
    #: :meth:`predict_fast` also decodes without the Filter (``filtered=False``)
    unfiltered_fast = True

    def __init__(self, config: ModelConfig, graph: SegmentGraph | None = None) -> None:
        super().__init__(config)
        self.order = config.markov_order
        self.alpha = config.markov_backoff
        self._tables: dict[int, dict[tuple[int, ...], tuple[np.ndarray, np.ndarray]]] = {}
        self._unigram = np.full(config.n_segments, 1.0 / max(config.n_segments, 1))
        self._log_unigram32 = np.log(self._unigram).astype(np.float32)
        self._state: dict[str, torch.Tensor] = {}
        self._graph = graph
        self._counts: Any = None  # roadpred.features.NgramCounts, built on first predict_fast
        # built on first predict_fast too (a served request decodes one window: rebuilding
        # them per call cost more than its search): followers, segments by frequency, and
        # the graph's successor table with its degrees and dead ends
        self._fast: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._succ_tables: tuple[Any, np.ndarray, np.ndarray, np.ndarray] | None = None
        # the steps of predict_fast_search with their per-context caches, by (filtered, n_top)
        self._steps: dict[tuple[bool, int], Any] = {}

    # ------------------------------------------------------------------ fitting
    def fit(self, src: npt.NDArray[np.int64], tgt: npt.NDArray[np.int64]) -> None:
        """Count transitions of every order in the training windows (src + tgt)."""
        seq = np.concatenate([np.asarray(src), np.asarray(tgt)], axis=1).astype(np.int64)
        length = seq.shape[1]
        v = self.config.n_segments
        state: dict[str, torch.Tensor] = {}
        counts = np.bincount(seq.ravel(), minlength=v).astype(np.float64)
        state["unigram"] = torch.from_numpy(counts)
        for k in range(1, self.order + 1):
            if k >= length:
                break
            grams = np.concatenate([seq[:, p - k : p + 1] for p in range(k, length)], axis=0)
            uniq, cnt = np.unique(grams, axis=0, return_counts=True)
            state[f"grams{k}"] = torch.from_numpy(uniq.astype(np.int64))
            state[f"counts{k}"] = torch.from_numpy(cnt.astype(np.int64))
        self.set_extra_state(state)

    def get_extra_state(self) -> dict[str, torch.Tensor]:
        return dict(self._state)

    def set_extra_state(self, state: Any) -> None:
        self._state = dict(state)
        v = self.config.n_segments
        uni = self._state.get("unigram")
        if uni is not None:
            c = uni.numpy().astype(np.float64)
            self._unigram = (c + 1.0) / (c.sum() + v)
            self._log_unigram32 = np.log(self._unigram).astype(np.float32)
        self._tables = {}
        self._counts = None
        self._fast = None
        self._steps = {}
        for k in range(1, self.order + 1):
            if f"grams{k}" not in self._state:
                continue
            grams = self._state[f"grams{k}"].numpy()
            cnt = self._state[f"counts{k}"].numpy().astype(np.float64)
            table: dict[tuple[int, ...], tuple[np.ndarray, np.ndarray]] = {}
            if len(grams):
                ctx = grams[:, :k]
                # rows are sorted, so equal contexts are contiguous
                change = np.any(ctx[1:] != ctx[:-1], axis=1)
                starts = np.concatenate([[0], np.nonzero(change)[0] + 1, [len(grams)]])
                for a, b in itertools.pairwise(starts):
                    c = cnt[a:b]
                    logp = np.log(c / c.sum()).astype(np.float32)
                    table[tuple(int(x) for x in ctx[a])] = (grams[a:b, k].copy(), logp)
            self._tables[k] = table

    @property
    def n_contexts(self) -> dict[int, int]:
        """Number of distinct contexts per order (for reports)."""
        return {k: len(t) for k, t in self._tables.items()}

    # ------------------------------------------------------------------ SequenceModel
    def encode(self, src: torch.Tensor) -> torch.Tensor:
        return src

    def select(self, memory: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        return memory.index_select(0, index)

    def decode_step(
        self, memory: torch.Tensor, src: torch.Tensor, prefix: torch.Tensor
    ) -> torch.Tensor:
        seq = torch.cat([src, prefix], dim=1).cpu().numpy()
        b = seq.shape[0]
        log_alpha = float(np.log(self.alpha))
        # In log space every seen order adds log(alpha) to the whole row and then overrides its
        # successors, so a row is log_unigram + (seen orders) * log(alpha) everywhere except the
        # overrides, each shifted by the orders seen above it: one [B, V] pass instead of one per
        # order (the Markov chain decodes a 45k-window test split in seconds, not minutes).
        hits: list[list[tuple[np.ndarray, np.ndarray]]] = []
        for r in range(b):
            row_hits = []
            for k in range(1, self.order + 1):
                table = self._tables.get(k)
                if table is None or k > seq.shape[1]:
                    break
                hit = table.get(tuple(int(x) for x in seq[r, -k:]))
                if hit is not None:
                    row_hits.append(hit)
            hits.append(row_hits)
        n_seen = np.array([len(h) for h in hits], dtype=np.float32)
        scores = self._log_unigram32[None, :] + (n_seen * log_alpha)[:, None]
        for r, row_hits in enumerate(hits):
            for j, (nxt, logp) in enumerate(row_hits):
                scores[r, nxt] = logp + (len(row_hits) - 1 - j) * log_alpha
        return torch.from_numpy(scores).to(device=src.device)

    def predict_fast(
        self,
        src: npt.NDArray[np.int64],
        *,
        l_out: int,
        beam: int = 1,
        top_k: int = 5,
        graph: SegmentGraph | None = None,
        filtered: bool = True,
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
        """Decoding vectorised over candidates: the same scores as :meth:`decode_step` (+ the
        Filter), without a ``[B, V]`` row per window (``roadpred.decode.predict`` uses it).

        With the Filter the candidates are the successors of the previous segment. Without it
        a row differs from ``log unigram + (seen orders) x log alpha`` only at the segments that
        followed the previous segment in training (every higher-order gram ends in one of them),
        so the candidates are those followers and the ``max(beam, top_k)`` most frequent
        segments besides them: no other segment can rank higher. The log-normaliser over all
        ``V`` segments is exact: ``alpha^seen x (1 - unigram mass of the followers)`` plus the
        followers' own scores.
        """
        out = self.predict_fast_search(
            src, l_out=l_out, beam=beam, top_k=top_k, graph=graph, filtered=filtered
        )
        return out.pred, out.topk_first

    def predict_fast_search(
        self,
        src: npt.NDArray[np.int64],
        *,
        l_out: int,
        beam: int = 1,
        top_k: int = 5,
        beams: int = 0,
        graph: SegmentGraph | None = None,
        filtered: bool = True,
    ) -> Any:
        """:meth:`predict_fast` as a :class:`roadpred.candidates.CandidateSearch`: the search
        of width ``beam``, its scores and, with ``beams > 0``, the final beams of a width-
        ``beams`` search run in the same step calls (``roadpred.decode.predict_with_topk``)."""
        from roadpred.candidates import candidate_search

        # the most frequent segments, ties by index (as argmax over a full row breaks them)
        n_top = int(self._fast_tables()[1].max(initial=0)) + max(beam, top_k, beams)
        step = self._search_step(n_top, graph if filtered else None, filtered=filtered)
        return candidate_search(step, src, l_out=l_out, width=beam, top_k=top_k, beams=beams)

    def _search_step(self, n_top: int, graph: SegmentGraph | None, *, filtered: bool) -> Any:
        """The step of :meth:`predict_fast_search` (``n_top`` frequent segments besides the
        followers without the Filter) as a :class:`roadpred.candidates.ContextCache` of the
        last ``order`` segments, built once per state, graph and ``n_top`` (at most
        :data:`MAX_CACHED_STEPS` kept): a served request then finds the rows of the contexts it
        has seen in a dict."""
        from roadpred.candidates import ContextCache, candidate_table, log_softmax_rows

        if filtered:
            graph = graph if graph is not None else self._graph
            if graph is None:
                raise ValueError("predict_fast needs the segment graph")
            if self._succ_tables is None or self._succ_tables[0] is not graph:
                off = np.asarray(graph.succ_offsets, np.int64)
                self._succ_tables = (graph, *candidate_table(graph), off[1:] == off[:-1])
                self._steps = {}
        key = (filtered, n_top)
        if key in self._steps:  # most recently used last
            self._steps[key] = self._steps.pop(key)
            return self._steps[key]
        while len(self._steps) >= MAX_CACHED_STEPS:  # each request's top_k makes its own n_top
            self._steps.pop(next(iter(self._steps)))
        counts = self._ngram_counts()
        fol, n_fol, by_freq = self._fast_tables()
        frequent = by_freq[:n_top]
        log_alpha = float(np.log(self.alpha))

        def step_all(seq: npt.NDArray[np.int64]) -> tuple[Any, Any]:
            prev = seq[:, -1]
            f = fol[prev, : max(int(n_fol[prev].max()), 1)]  # [M, F], -1 = padding
            u = np.broadcast_to(frequent, (len(seq), len(frequent)))
            u = np.where((u[:, :, None] == f[:, None, :]).any(axis=2), -1, u)
            cand = np.concatenate([f, u], axis=1)
            gram, ctxc = counts.lookup(seq, cand)
            s = counts.backoff_scores(
                gram, ctxc, np.maximum(cand, 0), order=self.order, alpha=self.alpha
            )
            s = np.where(cand >= 0, s, -np.inf)
            seen = (ctxc[: self.order] > 0).sum(axis=0)  # [M] orders whose context was seen
            ok = f >= 0
            rest = 1.0 - np.where(ok, self._unigram[np.maximum(f, 0)], 0.0).sum(axis=1)
            z = np.exp(seen * log_alpha) * np.maximum(rest, 0.0)
            z = z + np.where(ok, np.exp(s[:, : f.shape[1]]), 0.0).sum(axis=1)
            return cand, s - np.log(z)[:, None]

        if not filtered:
            self._steps[key] = ContextCache(step_all, self.order)
            return self._steps[key]
        assert self._succ_tables is not None
        _, table, deg, dead_end = self._succ_tables

        def step(seq: npt.NDArray[np.int64]) -> tuple[Any, Any]:
            prev = seq[:, -1]
            cand = table[prev, : int(deg[prev].max())]
            gram, ctxc = counts.lookup(seq, cand)
            s = counts.backoff_scores(
                gram, ctxc, np.maximum(cand, 0), order=self.order, alpha=self.alpha
            )
            logp = log_softmax_rows(np.where(cand >= 0, s, -np.inf))
            dead = np.flatnonzero(dead_end[prev])
            if len(dead):  # the Filter leaves a dead end's row unmasked: every segment
                d_cand, d_logp = step_all(seq[dead])
                width = max(cand.shape[1], d_cand.shape[1])
                cand = _pad(cand, width, -1)
                logp = _pad(logp, width, -np.inf)
                cand[dead], logp[dead] = _pad(d_cand, width, -1), _pad(d_logp, width, -np.inf)
            return cand, logp

        self._steps[key] = ContextCache(step, self.order)
        return self._steps[key]

    def clear_context_cache(self) -> None:
        """Empty the per-context caches of :meth:`predict_fast_search` (they refill as small
        requests come; for measuring the cold path)."""
        for cache in self._steps.values():
            cache.clear()

    def _ngram_counts(self) -> Any:
        """The counts as :class:`roadpred.features.NgramCounts` (built once)."""
        from roadpred.features import NgramCounts

        if self._counts is None:
            grams = {
                k: (self._state[f"grams{k}"].numpy(), self._state[f"counts{k}"].numpy())
                for k in range(1, self.order + 1)
                if f"grams{k}" in self._state
            }
            uni = self._state.get("unigram")
            c = np.zeros(self.config.n_segments) if uni is None else uni.numpy()
            self._counts = NgramCounts.from_grams(self.config.n_segments, self.order, c, grams)
        if self._counts.order < self.order:
            raise NotImplementedError(
                f"order {self.order} > {self._counts.order} packed in 64 bits"
            )
        return self._counts

    def _fast_tables(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`_followers` and the segments by decreasing frequency (ties by index),
        computed once per state."""
        if self._fast is None:
            fol, n_fol = self._followers()
            self._fast = (fol, n_fol, np.argsort(-self._unigram, kind="stable"))
        return self._fast

    def _followers(self) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
        """``(table [V, F], n [V])``: the segments that followed each segment in training
        (ascending, ``-1`` padding) and their number."""
        v = self.config.n_segments
        grams = self._state.get("grams1")
        rows = np.zeros((0, 2), np.int64) if grams is None else grams.numpy()
        n = np.bincount(rows[:, 0], minlength=v).astype(np.int64)
        table = np.full((v, max(int(n.max(initial=0)), 1)), -1, np.int64)
        first = np.concatenate([[0], np.cumsum(n)[:-1]])
        table[rows[:, 0], np.arange(len(rows)) - first[rows[:, 0]]] = rows[:, 1]
        return table, n

    def extra_repr(self) -> str:
        return f"order={self.order}, alpha={self.alpha}, n_segments={self.config.n_segments}"
