"""STATVTPred: spatio-temporal attention over road-segment sequences (paper section III).

Segment embeddings feed two branches: a spatial one (graph attention over each input segment's
local directed graph in the road network) and a temporal one (a Transformer encoder over the
input sequence).  Their aggregate goes through a further Transformer encoder; a Transformer
decoder with a causal mask emits the ``L_out`` next segments one at a time, and a Linear layer
scores every segment of the network.  Softmax lives in the loss, and the connectivity Filter is a
decoding option of the shared decoding code, so "STATVTPred" and "STATVTPred without Filter"
(Table VII) are the same module.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from roadpred._errors import NetworkError
from roadpred.config import check, option
from roadpred.dataset import DatasetConfig
from roadpred.models.base import ModelConfig, Seq2SeqModel, register_model
from roadpred.nn.graph import (
    LocalGraphAttention,
    csr_to_tensors,
    local_graph,
)
from roadpred.nn.transformer import (
    decoder_cache,
    decoder_step,
    sinusoidal_positions,
    transformer_decoder,
    transformer_encoder,
)
from roadpred.segment_graph import predecessors_csr

__all__ = ["GraphCSR", "STATVTPred", "StatvtpredConfig"]

#: segments per graph-attention call when :meth:`STATVTPred.decoding` precomputes them
SPATIAL_CHUNK = 8192


class GraphCSR(Protocol):
    """What STATVTPred needs of a road network: its successor CSR (and, when it has one, its
    predecessor CSR ``pred_offsets``, ``pred``; otherwise that is derived from the successors).

    :class:`roadpred.network.RoadNetwork` satisfies it.
    """

    @property
    def succ_offsets(self) -> npt.NDArray[np.integer]: ...
    @property
    def succ(self) -> npt.NDArray[np.integer]: ...


#: the shared defaults the architecture's defaults come from (the paper's Table I)
_MODEL, _DATA = ModelConfig(), DatasetConfig()


@dataclass
class StatvtpredConfig:
    """Architecture of STATVTPred (the training schedule lives in the training config).

    Derived from the shared :class:`ModelConfig` by :meth:`from_model_config` (what
    ``build_model`` does); its defaults are that mapping of the shared defaults.
    """

    n_segments: int = option(0, "number of road segments in the network (the vocabulary size V)")
    d_model: int = option(_MODEL.d_model, "segment feature dimension M (embedding and every layer)")
    heads: int = option(_MODEL.n_heads, "attention heads of the Transformer encoders and decoder")
    gat_heads: int = option(_MODEL.gat_heads, "attention heads of each graph attention layer")
    gat_layers: int = option(_MODEL.gat_layers, "graph attention layers in the spatial branch")
    edge_dim: int = option(_MODEL.edge_dim, "width of the learned edge-type embedding")
    temporal_layers: int = option(
        max(1, _MODEL.n_layers // 2), "Transformer encoder layers of the temporal branch"
    )
    fusion_layers: int = option(
        max(1, _MODEL.n_layers - _MODEL.n_layers // 2),
        "Transformer encoder layers after aggregating both branches",
    )
    decoder_layers: int = option(_MODEL.n_layers, "Transformer decoder layers")
    d_ff: int = option(_MODEL.d_ff, "hidden width of the Transformer feed-forward sublayers")
    dropout: float = option(_MODEL.dropout, "dropout probability (paper Table I: 0.1)")
    l_in: int = option(_DATA.l_in, "input length L_in the model is trained for")
    l_out: int = option(_DATA.l_out, "output length L_out the model is trained for")

    def validate(self) -> None:
        check(self.n_segments >= 1, "n_segments", self.n_segments, "must be >= 1")
        check(self.d_model >= 1, "d_model", self.d_model, "must be >= 1")
        for name in ("heads", "gat_heads"):
            h = getattr(self, name)
            check(
                h >= 1 and self.d_model % h == 0,
                name,
                h,
                f"must be >= 1 and divide d_model = {self.d_model}",
            )
        for name in ("gat_layers", "temporal_layers", "fusion_layers", "decoder_layers"):
            check(getattr(self, name) >= 1, name, getattr(self, name), "must be >= 1")
        check(self.edge_dim >= 1, "edge_dim", self.edge_dim, "must be >= 1")
        check(self.d_ff >= 1, "d_ff", self.d_ff, "must be >= 1")
        check(0.0 <= self.dropout < 1.0, "dropout", self.dropout, "must be in [0, 1)")
        check(self.l_in >= 1, "l_in", self.l_in, "must be >= 1")
        check(self.l_out >= 1, "l_out", self.l_out, "must be >= 1")

    @classmethod
    def from_model_config(cls, mc: ModelConfig) -> StatvtpredConfig:
        """The architecture for the shared :class:`ModelConfig` of ``roadpred train``.

        ``n_heads`` and ``d_ff`` go to every Transformer stack.  ``n_layers`` is the
        Transformer baseline's encoder depth and decoder depth: the decoder gets ``n_layers``
        and the encoder side is split into ``n_layers // 2`` temporal and the rest fusion
        layers (at least one each), so STATVTPred and the Transformer have the same depth and
        differ by the graph branch.
        """
        return cls(
            n_segments=mc.n_segments,
            d_model=mc.d_model,
            heads=mc.n_heads,
            gat_heads=mc.gat_heads,
            gat_layers=mc.gat_layers,
            edge_dim=mc.edge_dim,
            temporal_layers=max(1, mc.n_layers // 2),
            fusion_layers=max(1, mc.n_layers - mc.n_layers // 2),
            decoder_layers=mc.n_layers,
            d_ff=mc.d_ff,
            dropout=mc.dropout,
            l_in=mc.l_in,
            l_out=mc.l_out,
        )


@register_model("statvtpred")
class STATVTPred(Seq2SeqModel):
    r"""STATVTPred (paper section III): GAT spatial branch + Transformer temporal branch,
    fused, Transformer encoder-decoder, Linear over all segments.

    .. math::
        E = \mathrm{Emb}(v_{1..L_{in}}), \quad
        S = \mathrm{GAT}_2(\mathrm{local\ graph}(v_i))\big|_{v_i}, \quad
        T = \mathrm{Enc}_t(\sqrt{M}E + \mathrm{PE}), \\
        H = \mathrm{Enc}_f(W_a [T \Vert \mathrm{LN}(S)] + b_a), \quad
        \hat y_{t+1} = W_o \, \mathrm{Dec}(\sqrt{M}\,\mathrm{Emb}([v_{L_{in}}, y_{1..t}])
        + \mathrm{PE}, H)_{t}

    Choices the paper leaves open, and what this implementation does:

    * **Embedding** — one table over *every* segment of the network (not only those seen in
      training), so a rarely driven segment still gets a spatial feature from its neighbours.
      The temporal branch and the decoder scale it by :math:`\sqrt{M}` (as Vaswani et al.);
      the graph branch takes it unscaled.
    * **Local graph** — for each input segment: the segment, its *network* predecessors and
      successors (from the CSR, not only segments present in the window), as a star with edges
      both ways plus self loops, each edge typed by direction (see :mod:`roadpred.nn.graph`).
      Two-way messages let the centre hear its successors; the edge types keep the driving
      direction.
    * **Batching** — the spatial feature of a segment depends only on the segment (the network
      is static), so each batch builds the local graphs of its *distinct* input segments once,
      as one disjoint-union graph with one ``edge_index`` (vectorised from the CSR), runs one
      GAT call, and gathers the centre rows back to ``[B, L_in, M]``.
    * **GAT** — ``gat_layers = 2`` layers of ``GATConv`` with ``gat_heads = 4`` concatenated
      heads of width ``M / gat_heads``, ELU between layers; its output is layer-normalised.
    * **Aggregation** ("simple aggregation" in the paper) — concatenation of the temporal and
      spatial features followed by a Linear :math:`2M \to M` (a learned mix; a plain sum would
      force both branches onto one scale).
    * **Transformers** — PyTorch's post-norm layers with ReLU (Table I), ``heads = 8``,
      ``d_ff = 4M``; 1 temporal + 1 fusion encoder layer and 2 decoder layers: the same layers
      and the same depth as the Transformer baseline (2 + 2), so that the ablation differs by
      the graph branch and the aggregation only (``temporal_layers`` / ``fusion_layers`` make
      each stack deeper).
      The decoder reads the last input segment (in place of a start token) and then the
      embeddings of the decoded (in training: the true) previous segments, with sinusoidal
      positions continuing the encoder's.
    * **Output** — a Linear :math:`M \to V` (not tied to the embedding); the Softmax is in the
      cross-entropy loss, and the Filter is applied by the shared decoding code.
    * **Lengths** — any ``L_in`` and any number of decoding steps work; ``config.l_in`` /
      ``l_out`` record what the model was trained for.

    Parameters
    ----------
    config
        The architecture (validated here), or the shared :class:`ModelConfig` that
        ``roadpred train`` builds models from (mapped by
        :meth:`StatvtpredConfig.from_model_config`; ``self.config`` keeps what was given, so
        checkpoints rebuild the model from it, and ``self.arch`` holds the architecture).
    graph
        The road network's successor / predecessor CSR (``uint32``, as :class:`RoadNetwork`
        exposes it); it must have ``config.n_segments`` segments.

    Shapes
    ------
    - **encode:** ``src`` :math:`(B, L_{in})` int64 :math:`\to` memory :math:`(B, L_{in}, M)`
    - **decode_step:** memory, ``src``, ``prefix`` :math:`(B, t)` :math:`\to` logits
      :math:`(B, V)` of output position :math:`t`
    - **decode_hidden:** memory, ``src``, ``prefix`` :math:`(B, t)` :math:`\to`
      :math:`(B, t + 1, M)`; **project:** :math:`(\ldots, M) \to (\ldots, V)`
    - **forward** (teacher forcing): ``src`` :math:`(B, L_{in})`, ``tgt``
      :math:`(B, L_{out})` :math:`\to` hidden states :math:`(B, L_{out}, M)`
    """

    succ_offsets: torch.Tensor
    succ: torch.Tensor
    pred_offsets: torch.Tensor
    pred: torch.Tensor

    def __init__(self, config: StatvtpredConfig | ModelConfig, graph: GraphCSR) -> None:
        super().__init__(config)  # type: ignore[arg-type]
        arch = (
            config
            if isinstance(config, StatvtpredConfig)
            else StatvtpredConfig.from_model_config(config)
        )
        arch.validate()
        self.arch = arch
        succ_offsets, succ = csr_to_tensors(graph.succ_offsets, graph.succ)
        if hasattr(graph, "pred_offsets") and hasattr(graph, "pred"):
            pred_offsets, pred = csr_to_tensors(graph.pred_offsets, graph.pred)
        else:
            pred_offsets, pred = csr_to_tensors(*predecessors_csr(graph.succ_offsets, graph.succ))
        for name, off in (("successor", succ_offsets), ("predecessor", pred_offsets)):
            if off.numel() - 1 != arch.n_segments:
                raise NetworkError(
                    f"the network's {name} CSR has {off.numel() - 1} segments but the model "
                    f"config has n_segments = {arch.n_segments}; build the config from the "
                    "same network"
                )
        for name, tgt in (("successor", succ), ("predecessor", pred)):
            if tgt.numel() and int(tgt.max()) >= arch.n_segments:
                raise NetworkError(
                    f"the network's {name} CSR names segment {int(tgt.max())} >= n_segments = "
                    f"{arch.n_segments}"
                )
        # The graph is an input of the model, not a learned weight: kept out of the state_dict
        # (checkpoints tie themselves to the network by its fingerprint instead).
        self.register_buffer("succ_offsets", succ_offsets, persistent=False)
        self.register_buffer("succ", succ, persistent=False)
        self.register_buffer("pred_offsets", pred_offsets, persistent=False)
        self.register_buffer("pred", pred, persistent=False)

        m = arch.d_model
        self.embedding = nn.Embedding(arch.n_segments, m)
        self.gat = LocalGraphAttention(
            m,
            heads=arch.gat_heads,
            layers=arch.gat_layers,
            edge_dim=arch.edge_dim,
            dropout=arch.dropout,
        )
        self.spatial_norm = nn.LayerNorm(m)
        stack = (m, arch.heads, arch.d_ff, arch.dropout)
        self.temporal = transformer_encoder(*stack, arch.temporal_layers)
        self.aggregate = nn.Linear(2 * m, m)
        self.fusion = transformer_encoder(*stack, arch.fusion_layers)
        self.decoder = transformer_decoder(*stack, arch.decoder_layers)
        self.dropout = nn.Dropout(arch.dropout)
        self.head = nn.Linear(m, arch.n_segments)
        nn.init.normal_(self.embedding.weight, std=m**-0.5)
        self._spatial_table: torch.Tensor | None = None  # set inside decoding()

    # ---- spatial / temporal branches -------------------------------------------------------

    def spatial(self, src: torch.Tensor) -> torch.Tensor:
        """Spatial feature of every input position, ``[B, L_in] -> [B, L_in, M]``."""
        if self._spatial_table is not None:  # inside decoding(): computed once
            return self._spatial_table[src]
        uniq, inverse = torch.unique(src, return_inverse=True)
        g = local_graph(uniq, self.succ_offsets, self.succ, self.pred_offsets, self.pred)
        h = self.gat(self.embedding(g.segment), g)[g.center]
        return self.spatial_norm(h)[inverse]

    @contextlib.contextmanager
    def decoding(self, src: torch.Tensor) -> Iterator[None]:
        """Decode with the spatial features of the distinct segments of ``src [N, L_in]``
        computed once (they depend on the segment only, not on the window), in chunks of
        :data:`SPATIAL_CHUNK` segments; rows of other segments stay zero, so ``src`` must hold
        every window decoded inside. Only in eval mode (dropout would make them random)."""
        if self.training:
            yield
            return
        uniq = torch.unique(src.to(self.succ.device))
        table = self.embedding.weight.new_zeros(self.arch.n_segments, self.arch.d_model)
        for chunk in uniq.split(SPATIAL_CHUNK):
            table[chunk] = self.spatial(chunk.unsqueeze(0))[0]
        self._spatial_table = table
        try:
            yield
        finally:
            self._spatial_table = None

    def _positions(self, x: torch.Tensor, start: int = 0) -> torch.Tensor:
        pe = sinusoidal_positions(start + x.shape[1], x.shape[2], device=x.device)
        return x + pe[start:]

    def encode(self, src: torch.Tensor) -> torch.Tensor:
        """Memory ``[B, L_in, M]`` of the input segments ``src [B, L_in]``."""
        self._check_src(src)
        scale = math.sqrt(self.arch.d_model)
        temporal = self.temporal(self.dropout(self._positions(self.embedding(src) * scale)))
        fused = self.aggregate(torch.cat([temporal, self.spatial(src)], dim=-1))
        out: torch.Tensor = self.fusion(self.dropout(fused))
        return out

    # ---- decoder ---------------------------------------------------------------------------

    def decode_hidden(
        self, memory: torch.Tensor, src: torch.Tensor, prefix: torch.Tensor
    ) -> torch.Tensor:
        """Hidden states ``[B, t + 1, M]``; position ``j`` predicts output ``j`` from ``src``
        and ``prefix[:, :j]``.

        The decoder reads ``[src[:, -1], prefix]`` (the last input segment stands in for a
        start token), at positions continuing the encoder's (``L_in - 1, L_in, ...``).
        """
        inp = torch.cat([src[:, -1:], prefix], dim=1)
        t = inp.shape[1]
        x = self.embedding(inp) * math.sqrt(self.arch.d_model)
        x = self.dropout(self._positions(x, start=src.shape[1] - 1))
        mask = nn.Transformer.generate_square_subsequent_mask(t, device=x.device, dtype=x.dtype)
        out: torch.Tensor = self.decoder(x, memory, tgt_mask=mask, tgt_is_causal=True)
        return out

    def decoder_start(self, memory: torch.Tensor, src: torch.Tensor) -> dict[str, Any]:
        return {"layers": decoder_cache(self.decoder, memory), "start": src.shape[1] - 1}

    def decoder_step(
        self, state: dict[str, Any], token: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, Any]]:
        """One decoder position from the key / value cache
        (:func:`roadpred.nn.transformer.decoder_step`)."""
        t = state["layers"][0]["self_k"].shape[2]  # positions decoded so far
        x = self.embedding(token.unsqueeze(1)) * math.sqrt(self.arch.d_model)
        x = self.dropout(self._positions(x, start=state["start"] + t))[:, 0]
        out, layers = decoder_step(self.decoder, x, state["layers"])
        return out, {**state, "layers": layers}

    # ---- helpers ---------------------------------------------------------------------------

    def _check_src(self, src: torch.Tensor) -> None:
        if src.ndim != 2 or src.dtype != torch.int64:
            raise ValueError(
                "src must be an int64 tensor [B, L_in]; "
                f"got {src.dtype} of shape {tuple(src.shape)}"
            )

    def __repr__(self) -> str:
        c = self.arch
        return (
            f"{type(self).__name__}(n_segments={c.n_segments}, d_model={c.d_model}, "
            f"heads={c.heads}, gat_heads={c.gat_heads}, gat_layers={c.gat_layers}, "
            f"layers=({c.temporal_layers}, {c.fusion_layers}, {c.decoder_layers}), "
            f"l_in={c.l_in}, l_out={c.l_out})"
        )
