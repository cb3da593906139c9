"""The interface every sequence model implements, so that the Filter, greedy and beam decoding,
training and evaluation are written once for all of them.

A model maps ``L_in`` input segments to scores over the next segment, one output position at a
time (autoregressive, as the paper's Transformer decoder).

Shapes: ``src`` is ``[B, L_in]`` (dense segment indices, ``int64``), ``prefix`` is ``[B, t]``
(the already decoded outputs, ``t = 0 .. L_out - 1``), logits are over all ``V = n_segments``.

Three layers of the interface, from the loosest to the most convenient:

* :class:`SequenceModel` — the protocol decoding needs (``encode`` / ``decode_step`` /
  ``select``). Anything that implements it can be decoded greedily or by beam search, with or
  without the Filter (:mod:`roadpred.nn.decode`).
* :class:`Seq2SeqModel` — an ``nn.Module`` base class for the neural models. A subclass writes
  ``encode(src)`` and ``decode_hidden(memory, src, prefix) -> [B, t + 1, d_model]`` and keeps
  its output layer in ``self.head`` (``nn.Linear(d_model, n_segments)``); the base class gives
  ``decode_step``, ``select``, ``project`` and the teacher-forcing ``forward`` the training loop
  calls. Having the hidden states and ``self.head`` apart is what lets the successor-restricted
  loss (:func:`roadpred.nn.filter.restricted_loss`) compute logits only over successors.
* :class:`ModelConfig` + :func:`register_model` / :func:`build_model` — one typed config shared
  by every model (a model ignores the fields it has no use for) and a registry, so that
  ``roadpred train --model NAME`` works for every registered model.

To add a model (STATVTPred does it this way)::

    @register_model("statvtpred")
    class STATVTPred(Seq2SeqModel):
        def __init__(self, config: ModelConfig, graph: SegmentGraph) -> None:
            super().__init__(config)
            ...                                   # graph.edge_index() gives torch_geometric edges
            self.head = nn.Linear(config.d_model, config.n_segments)

        def encode(self, src): ...                # memory, batch dimension first
        def decode_hidden(self, memory, src, prefix): ...   # [B, t + 1, d_model]

The decoder's first input is the last input segment ``src[:, -1]`` (there is no separate BOS
token): position ``j`` of ``decode_hidden`` predicts output ``j`` from ``src`` and
``prefix[:, :j]``. Extra hyperparameters go into :class:`ModelConfig` as new fields with
defaults (they become ``roadpred train`` options automatically).
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar, runtime_checkable

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from roadpred._errors import ConfigError, DatasetError
from roadpred.config import check, option


@runtime_checkable
class SequenceModel(Protocol):
    """What the decoding and training code needs from a model."""

    def encode(self, src: torch.Tensor) -> Any:
        """Encode ``src [B, L_in]`` into whatever state ``decode_step`` needs (the "memory")."""
        ...

    def decode_step(self, memory: Any, src: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        """Logits ``[B, V]`` of the next output position given ``prefix [B, t]``."""
        ...

    def select(self, memory: Any, index: torch.Tensor) -> Any:
        """Reorder / repeat the batch dimension of ``memory`` (used by beam search)."""
        ...


# --------------------------------------------------------------------------- the segment graph


@dataclass(frozen=True)
class SegmentGraph:
    """The directed segment graph a model, the Filter and the dataset need: successors as CSR.

    Segment ``b`` follows ``a`` iff ``v(a) == u(b)``. Dense index ``i`` is the network's segment
    index and the model's vocabulary index; ``edge_id[i]`` is its stable external id.

    Parameters
    ----------
    succ_offsets, succ
        CSR successor lists (``int64``); successors of ``i`` are
        ``succ[succ_offsets[i]:succ_offsets[i + 1]]``, sorted ascending.
    edge_id
        External segment id per dense index (``int64 [V]``).
    fingerprint
        The network's fingerprint (ties datasets and checkpoints to one network).
    """

    succ_offsets: npt.NDArray[np.int64]
    succ: npt.NDArray[np.int64]
    edge_id: npt.NDArray[np.int64]
    fingerprint: str

    def __post_init__(self) -> None:
        n = len(self.edge_id)
        if len(self.succ_offsets) != n + 1 or int(self.succ_offsets[-1]) != len(self.succ):
            raise DatasetError(
                f"successor CSR does not fit {n} segments: len(succ_offsets) = "
                f"{len(self.succ_offsets)}, succ_offsets[-1] = {int(self.succ_offsets[-1])}, "
                f"len(succ) = {len(self.succ)}"
            )
        if len(self.succ) and (self.succ.min() < 0 or self.succ.max() >= n):
            raise DatasetError(f"successor index out of range 0..{n - 1}")

    @classmethod
    def from_csr(
        cls,
        succ_offsets: npt.ArrayLike,
        succ: npt.ArrayLike,
        *,
        edge_id: npt.ArrayLike | None = None,
        fingerprint: str | None = None,
    ) -> SegmentGraph:
        """Build from any CSR (rows are sorted here); ``edge_id`` defaults to ``0..V-1``."""
        off = np.asarray(succ_offsets, dtype=np.int64)
        nxt = np.asarray(succ, dtype=np.int64)
        n = len(off) - 1
        rows = np.repeat(np.arange(n, dtype=np.int64), np.diff(off))
        order = np.lexsort((nxt, rows))
        eid = np.arange(n, dtype=np.int64) if edge_id is None else np.asarray(edge_id, np.int64)
        if fingerprint is None:
            h = hashlib.sha256()
            for a in (off, nxt[order], eid):
                h.update(np.ascontiguousarray(a).tobytes())
            fingerprint = h.hexdigest()
        return cls(off, nxt[order], eid, fingerprint)

    @classmethod
    def from_network(cls, net: Any) -> SegmentGraph:
        """From a :class:`roadpred.network.RoadNetwork` (or anything with ``succ_offsets``,
        ``succ``, ``edge_id`` and ``fingerprint``)."""
        return cls.from_csr(
            net.succ_offsets, net.succ, edge_id=net.edge_id, fingerprint=str(net.fingerprint)
        )

    @property
    def n_segments(self) -> int:
        return len(self.edge_id)

    @property
    def n_links(self) -> int:
        return len(self.succ)

    def successors(self, i: int) -> npt.NDArray[np.int64]:
        return self.succ[self.succ_offsets[i] : self.succ_offsets[i + 1]]

    def out_degree(self) -> npt.NDArray[np.int64]:
        return np.diff(self.succ_offsets)

    def is_successor(self, a: npt.ArrayLike, b: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        """Vectorised ``b in successors(a)`` for equal-length integer arrays."""
        a = np.asarray(a, dtype=np.int64)
        b = np.asarray(b, dtype=np.int64)
        n = self.n_segments
        rows = np.repeat(np.arange(n, dtype=np.int64), self.out_degree())
        keys = rows * n + self.succ  # sorted: rows ascending, successors sorted in each row
        q = a * n + b
        pos = np.searchsorted(keys, q)
        ok = pos < len(keys)
        ok[ok] = keys[pos[ok]] == q[ok]
        return ok

    def edge_index(self) -> torch.Tensor:
        """``[2, E]`` ``int64`` tensor of links ``a -> b`` (torch_geometric's ``edge_index``)."""
        rows = np.repeat(np.arange(self.n_segments, dtype=np.int64), self.out_degree())
        return torch.from_numpy(np.stack([rows, self.succ]))

    def index_of(self, edge_ids: npt.ArrayLike) -> npt.NDArray[np.int64]:
        """Dense indices of external ids; ``-1`` where an id is not in the network."""
        ids = np.asarray(edge_ids, dtype=np.int64)
        order = np.argsort(self.edge_id, kind="stable")
        sorted_ids = self.edge_id[order]
        pos = np.searchsorted(sorted_ids, ids)
        pos_c = np.minimum(pos, len(sorted_ids) - 1)
        found = (pos < len(sorted_ids)) & (sorted_ids[pos_c] == ids)
        return np.where(found, order[pos_c], -1).astype(np.int64)


# --------------------------------------------------------------------------- config + registry


@dataclass
class ModelConfig:
    """Hyperparameters of every model (one config; a model ignores the fields it does not use).

    Defaults are the paper's Table I (feature dimension 256, dropout 0.1, ReLU, ``L_in = 8``,
    ``L_out = 4``). ``n_segments``, ``l_in`` and ``l_out`` are taken from the dataset when 0.
    """

    n_segments: int = option(0, "vocabulary size = network segments (0: from the dataset)")
    l_in: int = option(0, "input length L_in (0: from the dataset)")
    l_out: int = option(0, "output length L_out (0: from the dataset)")
    d_model: int = option(256, "feature dimension (paper: 256)")
    dropout: float = option(0.1, "dropout probability (paper: 0.1)")
    n_heads: int = option(8, "attention heads (Transformer / STATVTPred)")
    n_layers: int = option(2, "encoder and decoder layers (LSTM / Transformer / STATVTPred)")
    d_ff: int = option(1024, "feed-forward width of the Transformer layers (ReLU)")
    markov_order: int = option(3, "Markov chain order k (backs off to k-1 .. 1, then unigram)")
    markov_backoff: float = option(
        0.4, "Markov back-off weight per dropped order (stupid back-off)"
    )

    def validate(self) -> None:
        check(self.n_segments >= 0, "n_segments", self.n_segments, "must be >= 0")
        check(self.l_in >= 0, "l_in", self.l_in, "must be >= 0")
        check(self.l_out >= 0, "l_out", self.l_out, "must be >= 0")
        check(self.d_model > 0, "d_model", self.d_model, "must be > 0")
        check(0.0 <= self.dropout < 1.0, "dropout", self.dropout, "must be in [0, 1)")
        check(self.n_heads > 0, "n_heads", self.n_heads, "must be > 0")
        check(
            self.d_model % self.n_heads == 0,
            "n_heads",
            self.n_heads,
            f"must divide d_model = {self.d_model}",
        )
        check(self.n_layers > 0, "n_layers", self.n_layers, "must be > 0")
        check(self.d_ff > 0, "d_ff", self.d_ff, "must be > 0")
        check(self.markov_order >= 1, "markov_order", self.markov_order, "must be >= 1")
        check(0 < self.markov_backoff <= 1, "markov_backoff", self.markov_backoff, "in (0, 1]")

    def resolved(self, *, n_segments: int, l_in: int, l_out: int) -> ModelConfig:
        """A copy with the dataset's sizes filled in (a non-zero value that disagrees: error)."""
        for name, value in (("n_segments", n_segments), ("l_in", l_in), ("l_out", l_out)):
            mine = getattr(self, name)
            if mine not in (0, value):
                raise ConfigError(f"{name} = {mine} does not match the dataset's {name} = {value}")
        return dataclasses.replace(self, n_segments=n_segments, l_in=l_in, l_out=l_out)


M = TypeVar("M", bound=type)
_REGISTRY: dict[str, type] = {}


def register_model(name: str) -> Callable[[M], M]:
    """Class decorator: make a model buildable by name (``roadpred train --model NAME``).

    The class is called as ``cls(config: ModelConfig, graph: SegmentGraph)``.
    """

    def deco(cls: M) -> M:
        _REGISTRY[name] = cls
        return cls

    return deco


def model_names() -> list[str]:
    """Names of the registered models (importing :mod:`roadpred.models` registers them all)."""
    import roadpred.models  # noqa: F401  (registers the built-in models)

    return sorted(_REGISTRY)


def build_model(name: str, config: ModelConfig, graph: SegmentGraph) -> nn.Module:
    """Build the registered model ``name`` from a resolved ``config`` over ``graph``."""
    names = model_names()
    if name not in _REGISTRY:
        raise ConfigError(f"model = {name!r} is invalid: known models are {names}")
    config.validate()
    if config.n_segments != graph.n_segments:
        raise ConfigError(
            f"n_segments = {config.n_segments} does not match the graph's {graph.n_segments}"
        )
    if config.l_in <= 0 or config.l_out <= 0:
        raise ConfigError("l_in and l_out must be resolved (> 0) before building a model")
    model: nn.Module = _REGISTRY[name](config, graph)
    return model


# --------------------------------------------------------------------------- the neural base class


def select_batch(memory: Any, index: torch.Tensor) -> Any:
    """``index_select`` along dim 0 of every tensor in a (nested) tuple / list / dict."""
    if isinstance(memory, torch.Tensor):
        return memory.index_select(0, index)
    if isinstance(memory, tuple | list):
        return type(memory)(select_batch(m, index) for m in memory)
    if isinstance(memory, dict):
        return {k: select_batch(v, index) for k, v in memory.items()}
    if memory is None:
        return None
    raise TypeError(f"cannot select the batch of a {type(memory).__name__} memory")


class Seq2SeqModel(nn.Module):
    """Base class of the neural encoder–decoder models (see the module docstring).

    Subclasses set ``self.head = nn.Linear(d_model, n_segments)`` and implement
    :meth:`encode` and :meth:`decode_hidden`. ``memory`` must hold its batch dimension first
    (so the default :meth:`select` works); override :meth:`select` otherwise.
    """

    #: trained by gradient descent (the Markov chain sets this to False and is fitted by counts)
    trainable: bool = True
    head: nn.Linear

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config

    def encode(self, src: torch.Tensor) -> Any:
        raise NotImplementedError

    def decode_hidden(self, memory: Any, src: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        """Hidden states ``[B, t + 1, d_model]``; position ``j`` predicts output ``j``."""
        raise NotImplementedError

    def project(self, hidden: torch.Tensor) -> torch.Tensor:
        """Logits over every segment: ``[..., d_model] -> [..., V]``."""
        return self.head(hidden)

    def decode_step(self, memory: Any, src: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        return self.project(self.decode_hidden(memory, src, prefix)[:, -1])

    def select(self, memory: Any, index: torch.Tensor) -> Any:
        return select_batch(memory, index)

    def forward(self, src: torch.Tensor, tgt: torch.Tensor) -> torch.Tensor:
        """Teacher forcing: hidden states ``[B, L_out, d_model]`` for targets ``tgt [B, L_out]``."""
        return self.decode_hidden(self.encode(src), src, tgt[:, :-1])

    def extra_repr(self) -> str:
        c = self.config
        return f"n_segments={c.n_segments}, d_model={c.d_model}, l_in={c.l_in}, l_out={c.l_out}"
