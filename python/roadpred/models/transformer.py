"""Transformer encoder–decoder baseline (the paper's "Transformer", Tables IV, V and VII).

Segment embeddings (scaled by ``sqrt(d_model)``) plus sinusoidal positional encoding, a
Transformer encoder over the ``L_in`` inputs and a decoder with a causal mask over
``[last input segment, outputs so far]``; ReLU feed-forward layers, a linear head over every
segment. Decoder positions continue the encoder's (the decoder's first input sits at position
``L_in - 1``, the segment it repeats).

Shapes
------
* ``src [B, L_in]`` -> memory ``[B, L_in, d_model]``
* ``decode_hidden(memory, src, prefix [B, t]) -> [B, t + 1, d_model]``
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import nn

from roadpred.models.base import ModelConfig, SegmentGraph, Seq2SeqModel, register_model
from roadpred.nn.transformer import (
    PositionalEncoding,
    decoder_cache,
    decoder_step,
    transformer_decoder,
    transformer_encoder,
)


@register_model("transformer")
class TransformerSeq2Seq(Seq2SeqModel):
    """Transformer encoder–decoder over dense segment indices."""

    def __init__(self, config: ModelConfig, graph: SegmentGraph | None = None) -> None:
        super().__init__(config)
        d = config.d_model
        self.embed = nn.Embedding(config.n_segments, d)
        self.pos = PositionalEncoding(d, config.l_in + config.l_out)
        self.drop = nn.Dropout(config.dropout)
        stack = (d, config.n_heads, config.d_ff, config.dropout, config.n_layers)
        self.encoder = transformer_encoder(*stack)
        self.decoder = transformer_decoder(*stack)
        self.head = nn.Linear(d, config.n_segments)
        self._scale = math.sqrt(d)

    def encode(self, src: torch.Tensor) -> torch.Tensor:
        x = self.drop(self.pos(self.embed(src) * self._scale))
        out: torch.Tensor = self.encoder(x)
        return out

    def decode_hidden(
        self, memory: torch.Tensor, src: torch.Tensor, prefix: torch.Tensor
    ) -> torch.Tensor:
        inp = torch.cat([src[:, -1:], prefix], dim=1)
        t = inp.shape[1]
        x = self.drop(self.pos(self.embed(inp) * self._scale, start=self.config.l_in - 1))
        mask = nn.Transformer.generate_square_subsequent_mask(t, device=src.device, dtype=x.dtype)
        out: torch.Tensor = self.decoder(x, memory, tgt_mask=mask, tgt_is_causal=True)
        return out

    def decoder_start(self, memory: torch.Tensor, src: torch.Tensor) -> list[dict[str, Any]]:
        return decoder_cache(self.decoder, memory)

    def decoder_step(
        self, state: list[dict[str, Any]], token: torch.Tensor
    ) -> tuple[torch.Tensor, list[dict[str, Any]]]:
        """One decoder position from the key / value cache
        (:func:`roadpred.nn.transformer.decoder_step`)."""
        t = state[0]["self_k"].shape[2]  # positions decoded so far
        x = self.embed(token.unsqueeze(1)) * self._scale
        x = self.drop(self.pos(x, start=self.config.l_in - 1 + t))[:, 0]
        return decoder_step(self.decoder, x, state)
