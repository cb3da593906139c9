"""The interface every sequence model implements, so that the Filter, greedy and beam decoding,
training and evaluation are written once for all of them.

A model maps ``L_in`` input segments to scores over the next segment, one output position at a
time (autoregressive, as the paper's Transformer decoder).

Shapes: ``src`` is ``[B, L_in]`` (dense segment indices, ``int64``), ``prefix`` is ``[B, t]``
(the already decoded outputs, ``t = 0 .. L_out - 1``), logits are over all ``V = n_segments``.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import torch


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
