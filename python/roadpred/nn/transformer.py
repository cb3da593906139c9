"""Transformer building blocks shared by the Transformer baseline and STATVTPred.

* :func:`sinusoidal_positions` / :class:`PositionalEncoding` — the fixed encoding of Vaswani et
  al. (2017): ``PE[p, 2i] = sin(p / 10000^(2i/d))``, ``PE[p, 2i + 1] = cos(p / 10000^(2i/d))``.
* :func:`transformer_encoder` / :func:`transformer_decoder` — PyTorch's post-norm layers with
  ReLU feed-forward sublayers (paper Table I), batch dimension first.
* :func:`decoder_cache` / :func:`decoder_step` — incremental decoding with such a decoder: one
  new position per call from cached self-attention keys / values (inference).

Shapes: ``x [B, T, d]`` throughout.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import nn

__all__ = [
    "PositionalEncoding",
    "decoder_cache",
    "decoder_step",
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


# --------------------------------------------------------------------------- incremental decoding


def decoder_cache(decoder: nn.TransformerDecoder, memory: torch.Tensor) -> list[dict[str, Any]]:
    """The state of :func:`decoder_step` before the first step: per layer the cross-attention
    keys / values of ``memory [B, L, d]`` (computed once) and empty self-attention caches.

    Every tensor holds the batch first (``[B, H, ·, d / H]``), so beam search reorders the
    state with :func:`roadpred.models.base.select_batch`.
    """
    out = []
    b = memory.shape[0]
    for layer in decoder.layers:
        attn = layer.multihead_attn
        h = attn.num_heads
        d = attn.embed_dim
        _, w_k, w_v = attn.in_proj_weight.chunk(3)
        b_k = b_v = None
        if attn.in_proj_bias is not None:
            _, b_k, b_v = attn.in_proj_bias.chunk(3)
        empty = memory.new_zeros((b, h, 0, d // h))
        # contiguous: beam search reorders them at every step, ~2x slower from the transposed view
        out.append(
            {
                "cross_k": _heads(torch.nn.functional.linear(memory, w_k, b_k), h).contiguous(),
                "cross_v": _heads(torch.nn.functional.linear(memory, w_v, b_v), h).contiguous(),
                "self_k": empty,
                "self_v": empty,
            }
        )
    return out


def _heads(x: torch.Tensor, h: int) -> torch.Tensor:
    """``[B, T, d] -> [B, H, T, d / H]``."""
    b, t, d = x.shape
    return x.view(b, t, h, d // h).transpose(1, 2)


def _attend(
    attn: nn.MultiheadAttention, q_in: torch.Tensor, k: torch.Tensor, v: torch.Tensor
) -> torch.Tensor:
    """One query position ``q_in [B, 1, d]`` against keys / values ``[B, H, T, d / H]``."""
    d, h = attn.embed_dim, attn.num_heads
    w_q = attn.in_proj_weight[:d]
    b_q = attn.in_proj_bias[:d] if attn.in_proj_bias is not None else None
    q = _heads(torch.nn.functional.linear(q_in, w_q, b_q), h)  # [B, H, 1, d / H]
    # one query: broadcast products, not a batched matmul of B x H tiny matrices (which
    # scaled_dot_product_attention runs ~20x slower on CPU at B = 2000)
    score = (q * k).sum(-1) * (d // h) ** -0.5  # [B, H, T]
    # the softmax written out: torch.softmax over a last dimension of T <= ~12 is ~4x slower
    w = (score - score.amax(-1, keepdim=True)).exp_()
    w = w / w.sum(-1, keepdim=True)
    o = (w.unsqueeze(-1) * v).sum(2)  # [B, H, d / H]
    out: torch.Tensor = attn.out_proj(o.reshape(q_in.shape[0], 1, d))
    return out


def decoder_step(
    decoder: nn.TransformerDecoder, x: torch.Tensor, cache: list[dict[str, Any]]
) -> tuple[torch.Tensor, list[dict[str, Any]]]:
    """The output ``[B, d]`` of the next decoder position for its input ``x [B, d]`` (embedded,
    with its positional encoding), and the cache grown by that position.

    The same function as running ``decoder`` over all positions so far with a causal mask
    (tested), at the cost of the new position only: with a causal mask the earlier positions'
    outputs do not change, so each layer's self-attention keys / values are kept from the steps
    before, and the cross-attention ones over the memory are computed once
    (:func:`decoder_cache`). Written out here because ``nn.TransformerDecoder`` has no key /
    value cache; it reads the weights of PyTorch's post-norm layers (``norm_first=False``, as
    :func:`transformer_decoder` builds them), inference only (no dropout).
    """
    h = x.unsqueeze(1)  # [B, 1, d]
    new_cache = []
    for layer, c in zip(decoder.layers, cache, strict=True):
        if layer.norm_first:
            raise NotImplementedError("decoder_step is written for post-norm layers")
        sa = layer.self_attn
        d, nh = sa.embed_dim, sa.num_heads
        b_kv = sa.in_proj_bias[d:] if sa.in_proj_bias is not None else None
        kv = torch.nn.functional.linear(h, sa.in_proj_weight[d:], b_kv)
        k_new, v_new = kv.chunk(2, dim=-1)
        k = torch.cat([c["self_k"], _heads(k_new, nh)], dim=2)
        v = torch.cat([c["self_v"], _heads(v_new, nh)], dim=2)
        h = layer.norm1(h + _attend(sa, h, k, v))
        h = layer.norm2(h + _attend(layer.multihead_attn, h, c["cross_k"], c["cross_v"]))
        h = layer.norm3(h + layer.linear2(layer.activation(layer.linear1(h))))
        new_cache.append({**c, "self_k": k, "self_v": v})
    if decoder.norm is not None:
        h = decoder.norm(h)
    return h.squeeze(1), new_cache
