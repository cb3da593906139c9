"""LSTM encoder–decoder baseline (the paper's "LSTM-ED", Tables IV, V and VII).

An LSTM encodes the ``L_in`` input segments; its final ``(h, c)`` starts a second LSTM that
decodes the ``L_out`` outputs autoregressively, fed the last input segment and then its own
previous output (teacher forcing in training). Embeddings are ``d_model`` wide, dropout on the
embeddings and on the decoder output, a linear head over every segment.

Shapes
------
* ``src [B, L_in]`` -> memory ``(h, c)``, each ``[B, n_layers, d_model]``
* ``decode_hidden(memory, src, prefix [B, t]) -> [B, t + 1, d_model]``
* ``decoder_step((h, c), token [B]) -> ([B, d_model], (h, c))``: one step (decoding)
"""

from __future__ import annotations

import torch
from torch import nn

from roadpred.models.base import ModelConfig, SegmentGraph, Seq2SeqModel, register_model


@register_model("lstm")
class LSTMSeq2Seq(Seq2SeqModel):
    """LSTM encoder–decoder over dense segment indices."""

    def __init__(self, config: ModelConfig, graph: SegmentGraph | None = None) -> None:
        super().__init__(config)
        d, n = config.d_model, config.n_layers
        inner = config.dropout if n > 1 else 0.0
        self.embed = nn.Embedding(config.n_segments, d)
        self.encoder = nn.LSTM(d, d, num_layers=n, batch_first=True, dropout=inner)
        self.decoder = nn.LSTM(d, d, num_layers=n, batch_first=True, dropout=inner)
        self.drop = nn.Dropout(config.dropout)
        self.head = nn.Linear(d, config.n_segments)

    def encode(self, src: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        _, (h, c) = self.encoder(self.drop(self.embed(src)))
        return h.transpose(0, 1).contiguous(), c.transpose(0, 1).contiguous()

    def decode_hidden(
        self, memory: tuple[torch.Tensor, torch.Tensor], src: torch.Tensor, prefix: torch.Tensor
    ) -> torch.Tensor:
        h, c = memory
        inp = torch.cat([src[:, -1:], prefix], dim=1)
        state = (h.transpose(0, 1).contiguous(), c.transpose(0, 1).contiguous())
        out, _ = self.decoder(self.drop(self.embed(inp)), state)
        return self.drop(out)

    def decoder_start(
        self, memory: tuple[torch.Tensor, torch.Tensor], src: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return memory

    def decoder_step(
        self, state: tuple[torch.Tensor, torch.Tensor], token: torch.Tensor
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """One LSTM step from the carried ``(h, c)`` (``[B, n_layers, d]`` each)."""
        h, c = state
        x = self.drop(self.embed(token.unsqueeze(1)))
        out, (h2, c2) = self.decoder(
            x, (h.transpose(0, 1).contiguous(), c.transpose(0, 1).contiguous())
        )
        return self.drop(out[:, 0]), (h2.transpose(0, 1), c2.transpose(0, 1))
