"""Transformer building blocks shared by the Transformer baseline and STATVTPred.

* :func:`sinusoidal_positions` / :class:`PositionalEncoding` — the fixed encoding of Vaswani et
  al. (2017): ``PE[p, 2i] = sin(p / 10000^(2i/d))``, ``PE[p, 2i + 1] = cos(p / 10000^(2i/d))``.
* :func:`transformer_encoder` / :func:`transformer_decoder` — PyTorch's post-norm layers with
  ReLU feed-forward sublayers (paper Table I), batch dimension first.

Shapes: ``x [B, T, d]`` throughout.
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = [
    "PositionalEncoding",
    "sinusoidal_positions",
    "transformer_decoder",
    "transformer_encoder",
]


def sinusoidal_positions(
    length: int, d_model: int, *, device: torch.device | None = None
) -> torch.Tensor:
    """The Transformer's fixed sinusoidal positional encoding, ``[length, d_model]``."""
    pos = torch.arange(length, device=device, dtype=torch.float32)[:, None]
    i = torch.arange(0, d_model, 2, device=device, dtype=torch.float32)
    angle = pos * torch.exp(-math.log(10000.0) * i / d_model)
    pe = torch.zeros(length, d_model, device=device)
    pe[:, 0::2] = torch.sin(angle)
    pe[:, 1::2] = torch.cos(angle[:, : d_model // 2])
    return pe


class PositionalEncoding(nn.Module):
    """Adds :func:`sinusoidal_positions` from position ``start`` on.

    Shapes: ``x [B, T, d]`` and ``start`` -> ``x + PE[start : start + T]``.
    """

    pe: torch.Tensor

    def __init__(self, d_model: int, max_len: int) -> None:
        super().__init__()
        self.register_buffer("pe", sinusoidal_positions(max_len, d_model), persistent=False)

    def forward(self, x: torch.Tensor, start: int = 0) -> torch.Tensor:
        return x + self.pe[start : start + x.shape[1]].unsqueeze(0)

    def extra_repr(self) -> str:
        return f"d_model={self.pe.shape[1]}, max_len={self.pe.shape[0]}"


def transformer_encoder(
    d_model: int, heads: int, d_ff: int, dropout: float, n_layers: int
) -> nn.TransformerEncoder:
    """``n_layers`` post-norm encoder layers with ReLU feed-forward, batch first."""
    layer = nn.TransformerEncoderLayer(
        d_model, heads, d_ff, dropout, activation="relu", batch_first=True
    )
    return nn.TransformerEncoder(layer, n_layers, enable_nested_tensor=False)


def transformer_decoder(
    d_model: int, heads: int, d_ff: int, dropout: float, n_layers: int
) -> nn.TransformerDecoder:
    """``n_layers`` post-norm decoder layers with ReLU feed-forward, batch first."""
    layer = nn.TransformerDecoderLayer(
        d_model, heads, d_ff, dropout, activation="relu", batch_first=True
    )
    return nn.TransformerDecoder(layer, n_layers)
