"""The one typed config of every model (torch-free, so the CLI builds its options fast).

A model is a function of this config and the road network:
``roadpred.models.base.build_model(config, graph)`` builds the model ``config.kind``.
Re-exported by :mod:`roadpred.models.base`; see there for how models use it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from roadpred._errors import ConfigError
from roadpred.config import check, option

__all__ = ["ModelConfig"]


@dataclass
class ModelConfig:
    """Hyperparameters of every model (one config; a model ignores the fields it does not use).

    Defaults are the paper's Table I (feature dimension 256, dropout 0.1, ReLU, ``L_in = 8``,
    ``L_out = 4``). ``n_segments``, ``l_in`` and ``l_out`` are taken from the dataset
    (:meth:`resolved`; 0 until then) and are not options.
    """

    kind: str = option(
        "transformer",
        "model: markov | lstm | transformer | statvtpred | successor",
        aliases=("--model",),
    )
    n_segments: int = option(0, "vocabulary size = network segments (from the dataset)", cli=False)
    l_in: int = option(0, "input length L_in (from the dataset)", cli=False)
    l_out: int = option(0, "output length L_out (from the dataset)", cli=False)
    d_model: int = option(256, "feature dimension (paper: 256)")
    dropout: float = option(0.1, "dropout probability (paper: 0.1)")
    n_heads: int = option(8, "attention heads (Transformer / STATVTPred)")
    n_layers: int = option(2, "encoder and decoder layers (LSTM / Transformer / STATVTPred)")
    d_ff: int = option(1024, "feed-forward width of the Transformer layers (ReLU)")
    markov_order: int = option(3, "Markov chain order k (backs off to k-1 .. 1, then unigram)")
    markov_backoff: float = option(
        0.4, "Markov back-off weight per dropped order (stupid back-off)"
    )
    gat_heads: int = option(4, "attention heads of each graph attention layer (STATVTPred)")
    gat_layers: int = option(2, "graph attention layers (STATVTPred; paper: 2)")
    edge_dim: int = option(16, "width of the learned edge-type embedding in graph attention")
    # the successor-scoring model (roadpred.models.successor, issue 11)
    succ_network: str = option("", "successor: network directory for segment attributes")
    succ_groups: str = option(
        "counts,geom,road,fourier,context",
        "successor: feature groups (optional: id, vehicle, time, smooth, gru, ahead, speed, route, "
        "prefix)",
    )
    succ_orders: int = option(6, "successor: count features of the orders 1..k")
    succ_skipgrams: bool = option(True, "successor: also skip-gram counts (8,1) and (5,1)")
    succ_hidden: int = option(64, "successor: width of the candidate MLP")
    succ_id_dim: int = option(16, "successor: id embedding size (with the 'id' group)")
    succ_epochs: int = option(3, "successor: epochs over the training windows")
    succ_batch: int = option(1024, "successor: windows per batch")
    succ_lr: float = option(3e-3, "successor: peak AdamW learning rate")
    succ_folds: int = option(5, "successor: folds over trips for out-of-fold counts")
    succ_vehicle_orders: int = option(
        2, "successor: vehicle-conditioned counts of the orders 1..k (the 'vehicle' group)"
    )
    succ_ahead_orders: int = option(
        3, "successor: lookahead counts of the orders 1..k (the 'ahead' group)"
    )
    succ_heads: int = option(
        1, "successor: candidate MLPs in the ensemble (probabilities averaged)"
    )
    succ_decoder: str = option("mbr", "successor: greedy | beam | mbr")
    succ_beam: int = option(8, "successor: beam width of beam / mbr decoding")

    def validate(self) -> None:
        from roadpred.models.base import model_names

        names = model_names()
        check(self.kind in names, "kind", self.kind, f"must be one of {names}")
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
        check(self.gat_heads >= 1, "gat_heads", self.gat_heads, "must be >= 1")
        check(self.gat_layers >= 1, "gat_layers", self.gat_layers, "must be >= 1")
        check(self.edge_dim >= 1, "edge_dim", self.edge_dim, "must be >= 1")
        check(
            self.succ_vehicle_orders >= 1,
            "succ_vehicle_orders",
            self.succ_vehicle_orders,
            "must be >= 1",
        )
        check(self.succ_heads >= 1, "succ_heads", self.succ_heads, "must be >= 1")
        check(
            self.succ_ahead_orders >= 1,
            "succ_ahead_orders",
            self.succ_ahead_orders,
            "must be >= 1",
        )
        decoders = ("greedy", "beam", "mbr")
        check(
            self.succ_decoder in decoders, "succ_decoder", self.succ_decoder, " | ".join(decoders)
        )

    def resolved(self, *, n_segments: int, l_in: int, l_out: int) -> ModelConfig:
        """A copy with the dataset's sizes filled in (a non-zero value that disagrees: error)."""
        for name, value in (("n_segments", n_segments), ("l_in", l_in), ("l_out", l_out)):
            mine = getattr(self, name)
            if mine not in (0, value):
                raise ConfigError(f"{name} = {mine} does not match the dataset's {name} = {value}")
        return dataclasses.replace(self, n_segments=n_segments, l_in=l_in, l_out=l_out)
