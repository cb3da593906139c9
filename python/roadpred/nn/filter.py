"""The connectivity Filter (paper section III-C) and the successor-restricted training loss.

The paper's Filter multiplies the softmax by the neighbour matrix ``W_c`` (``W_ij = 1`` iff
segment ``j`` follows segment ``i``): at output step 1 only successors of the last input
segment can be chosen, at step ``t`` only successors of the output of step ``t - 1``. Here the
mask is applied to the logits (``-inf`` outside the successors), which gives the same argmax
and a properly renormalised softmax; it is built from a padded successor table, so one step
costs ``O(B * max_out_degree)`` plus one ``[B, V]`` fill, never a dense ``V x V`` matrix.

A segment without successors (a dead end at the network's edge) leaves its row unmasked:
there is no connected choice, and a ``-inf`` row would make the softmax undefined.

Shapes
------
* ``prev``: ``[B]`` dense index of the previous segment.
* ``logits``: ``[B, V]``.
* ``hidden`` (restricted loss): ``[B, T, d]``; ``prev`` and ``target`` then ``[B, T]``.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from roadpred.segment_graph import SegmentGraph


class SuccessorFilter(nn.Module):
    """Connectivity mask over the next-segment logits (paper III-C, the neighbour matrix ``W_c``).

    ``filtered[b, j] = logits[b, j]`` if ``j`` follows ``prev[b]`` in the network, else ``-inf``.

    Parameters
    ----------
    graph
        The segment graph (successor CSR).
    """

    succ_table: torch.Tensor
    dead_end: torch.Tensor

    def __init__(self, graph: SegmentGraph) -> None:
        super().__init__()
        n = graph.n_segments
        deg = graph.out_degree()
        width = max(int(deg.max()) if n else 0, 1)
        # padded successor table [V, D]; padding points at the extra column V, dropped later
        table = np.full((n, width), n, dtype=np.int64)
        rows = np.repeat(np.arange(n), deg)
        cols = np.arange(len(graph.succ)) - np.repeat(graph.succ_offsets[:-1], deg)
        table[rows, cols] = graph.succ
        self.n_segments = n
        self.register_buffer("succ_table", torch.from_numpy(table), persistent=False)
        self.register_buffer(
            "dead_end", torch.from_numpy(deg == 0), persistent=False
        )  # rows left unmasked

    def allowed(self, prev: torch.Tensor) -> torch.Tensor:
        """Boolean ``[B, V]``: which segments may follow ``prev [B]``."""
        cand = self.succ_table[prev]  # [B, D]
        mask = torch.zeros(prev.shape[0], self.n_segments + 1, dtype=torch.bool, device=prev.device)
        mask.scatter_(1, cand, True)
        mask = mask[:, : self.n_segments]
        return mask | self.dead_end[prev].unsqueeze(1)

    def forward(self, logits: torch.Tensor, prev: torch.Tensor) -> torch.Tensor:
        """Logits with every non-successor of ``prev`` set to ``-inf``."""
        return logits.masked_fill(~self.allowed(prev), float("-inf"))

    def extra_repr(self) -> str:
        return f"n_segments={self.n_segments}, max_out_degree={self.succ_table.shape[1]}"


def restricted_loss(
    hidden: torch.Tensor,
    head: nn.Linear,
    prev: torch.Tensor,
    target: torch.Tensor,
    filt: SuccessorFilter,
) -> tuple[torch.Tensor, int]:
    """Cross-entropy over the successors of the previous true segment only.

    The logits of the ``D`` candidates (``D`` = max out-degree, about 2–8 on city networks)
    are ``hidden · W[cand] + b[cand]``: ``O(B T D d)`` instead of the full softmax's
    ``O(B T V d)``. Positions whose target is not a successor of ``prev`` (or whose ``prev`` is
    a dead end) cannot be expressed over successors and are left out of the mean.

    Parameters
    ----------
    hidden
        ``[B, T, d]`` decoder states (teacher forcing).
    head
        The model's output layer ``d -> V``.
    prev, target
        ``[B, T]``: the previous true segment (last input segment for step 1) and the target.
    filt
        Supplies the padded successor table.

    Returns
    -------
    loss, n_skipped
        The mean loss over the usable positions and how many positions were left out.
    """
    v = filt.n_segments
    cand = filt.succ_table[prev]  # [B, T, D], padding == V
    valid = cand < v
    safe = cand.clamp(max=v - 1)
    w = head.weight[safe]  # [B, T, D, d]
    logits = torch.einsum("btd,btkd->btk", hidden, w)
    if head.bias is not None:
        logits = logits + head.bias[safe]
    logits = logits.masked_fill(~valid, float("-inf"))
    hit = (cand == target.unsqueeze(-1)) & valid
    usable = hit.any(-1)
    n_skipped = int((~usable).sum())
    if not bool(usable.any()):
        return hidden.sum() * 0.0, n_skipped
    pos = hit.float().argmax(-1)
    loss = F.cross_entropy(logits[usable], pos[usable])
    return loss, n_skipped
