"""Local directed graphs of road segments, batched for one sparse graph-attention call.

STATVTPred (paper section III-C) gives every input segment a spatial feature computed by graph
attention over "the road section and its direct neighbours" in the road network.  This module
builds those local graphs for any set of centre segments at once, with vectorised tensor ops
over the network's successor / predecessor CSR (no Python loop over samples or segments), and
returns them as one disjoint-union graph: one ``edge_index`` for the whole batch, which
torch_geometric layers consume in a single call.

The local graph of centre segment ``c`` (a star, built identically for every centre):

* nodes, in this order: ``c`` itself, then its network predecessors ``pred(c)`` (in CSR order),
  then its network successors ``succ(c)`` (in CSR order).  A segment that is both a predecessor
  and a successor (the reverse twin of a two-way street) appears twice, once per role.
* edges (``source -> target``, torch_geometric's ``flow="source_to_target"``), each with a type:

  ====  =====================  ==========================================
  type  edge                   meaning
  ====  =====================  ==========================================
  0     ``p -> c``             a predecessor ``p`` tells the centre
  1     ``c -> p``             the centre tells a predecessor
  2     ``s -> c``             a successor ``s`` tells the centre
  3     ``c -> s``             the centre tells a successor
  4     ``i -> i``             self loop on every node
  ====  =====================  ==========================================

Edges go both ways so that the centre hears its successors (the road it may take next), which a
graph following only the driving direction would hide from it; the edge type keeps the
direction, so attention can weigh "comes from" and "leads to" differently.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import torch

from roadpred.nn._pyg import GATConv

N_EDGE_TYPES = 5
"""Number of distinct edge types in a local graph (see the module docstring)."""

EDGE_PRED_TO_CENTER, EDGE_CENTER_TO_PRED, EDGE_SUCC_TO_CENTER, EDGE_CENTER_TO_SUCC, EDGE_SELF = (
    range(N_EDGE_TYPES)
)


@dataclass(frozen=True)
class LocalGraph:
    """A batch of local graphs as one disjoint-union graph.

    Attributes
    ----------
    segment
        ``int64 [N]``: the network segment (dense index) each node stands for.
    edge_index
        ``int64 [2, E]``: ``source, target`` node rows (torch_geometric convention).
    edge_type
        ``int64 [E]``: the type of each edge (0..4, see :mod:`roadpred.nn.graph`).
    center
        ``int64 [C]``: the node row of each centre segment, in the order the centres were given.
    """

    segment: torch.Tensor
    edge_index: torch.Tensor
    edge_type: torch.Tensor
    center: torch.Tensor

    @property
    def num_nodes(self) -> int:
        return int(self.segment.numel())


def csr_to_tensors(
    offsets: npt.NDArray[np.integer] | torch.Tensor, targets: npt.NDArray[np.integer] | torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """A CSR pair (numpy ``uint32``, as :class:`RoadNetwork` has it) as ``int64`` tensors."""
    off = torch.as_tensor(np.asarray(offsets, dtype=np.int64))
    tgt = torch.as_tensor(np.asarray(targets, dtype=np.int64))
    if off.ndim != 1 or off.numel() < 1 or int(off[0]) != 0 or int(off[-1]) != tgt.numel():
        raise ValueError(
            f"CSR offsets must be 1-D, start at 0 and end at len(targets) = {tgt.numel()}; "
            f"got shape {tuple(off.shape)}, first {off[:1].tolist()}, last {off[-1:].tolist()}"
        )
    if off.numel() > 1 and bool((off[1:] < off[:-1]).any()):
        raise ValueError("CSR offsets must be non-decreasing")
    return off, tgt


def _ragged_gather(
    centers: torch.Tensor, offsets: torch.Tensor, targets: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Neighbours of every centre, concatenated: ``(neighbour [K], owner [K])``.

    ``owner[k]`` is the position in ``centers`` whose neighbour list ``neighbour[k]`` belongs to;
    lists keep their CSR order.  Vectorised "ragged arange": ``start[owner] + (k - first[owner])``.
    """
    start = offsets[centers]
    deg = offsets[centers + 1] - start
    owner = torch.repeat_interleave(torch.arange(centers.numel(), device=centers.device), deg)
    first = torch.cumsum(deg, 0) - deg
    within = torch.arange(owner.numel(), device=centers.device) - first[owner]
    return targets[start[owner] + within], owner


def local_graph(
    centers: torch.Tensor,
    succ_offsets: torch.Tensor,
    succ: torch.Tensor,
    pred_offsets: torch.Tensor,
    pred: torch.Tensor,
) -> LocalGraph:
    """Build the local graphs of ``centers`` as one batched graph (vectorised, no Python loop).

    Parameters
    ----------
    centers
        ``int64 [C]`` dense segment indices (any shape is flattened; repeats are allowed and each
        gets its own copy of the local graph).
    succ_offsets, succ, pred_offsets, pred
        The network's successor and predecessor CSR as ``int64`` tensors on the same device
        (see :func:`csr_to_tensors`).

    Returns
    -------
    LocalGraph
        Node ``j`` of centre ``i`` lives at row ``node_offset[i] + j``, where each centre owns
        ``1 + |pred(c)| + |succ(c)|`` consecutive rows: centre, predecessors, successors.
    """
    centers = centers.reshape(-1).to(torch.int64)
    dev = centers.device
    n_pred = pred_offsets[centers + 1] - pred_offsets[centers]
    n_succ = succ_offsets[centers + 1] - succ_offsets[centers]
    size = 1 + n_pred + n_succ
    base = torch.cumsum(size, 0) - size  # row of each centre node

    p_seg, p_owner = _ragged_gather(centers, pred_offsets, pred)
    s_seg, s_owner = _ragged_gather(centers, succ_offsets, succ)
    # Row of each neighbour in its owner's block: predecessors after the centre, then successors.
    p_first = torch.cumsum(n_pred, 0) - n_pred
    s_first = torch.cumsum(n_succ, 0) - n_succ
    p_row = base[p_owner] + 1 + (torch.arange(p_seg.numel(), device=dev) - p_first[p_owner])
    s_row = (
        base[s_owner]
        + 1
        + n_pred[s_owner]
        + (torch.arange(s_seg.numel(), device=dev) - s_first[s_owner])
    )

    n_nodes = int(size.sum())
    segment = torch.empty(n_nodes, dtype=torch.int64, device=dev)
    segment[base] = centers
    segment[p_row] = p_seg
    segment[s_row] = s_seg

    p_c = base[p_owner]
    s_c = base[s_owner]
    every = torch.arange(n_nodes, device=dev)
    src = torch.cat([p_row, p_c, s_row, s_c, every])
    dst = torch.cat([p_c, p_row, s_c, s_row, every])

    def typed(t: int, n: int) -> torch.Tensor:
        return torch.full((n,), t, dtype=torch.int64, device=dev)

    edge_type = torch.cat(
        [
            typed(EDGE_PRED_TO_CENTER, p_row.numel()),
            typed(EDGE_CENTER_TO_PRED, p_row.numel()),
            typed(EDGE_SUCC_TO_CENTER, s_row.numel()),
            typed(EDGE_CENTER_TO_SUCC, s_row.numel()),
            typed(EDGE_SELF, n_nodes),
        ]
    )
    return LocalGraph(
        segment=segment,
        edge_index=torch.stack([src, dst]),
        edge_type=edge_type,
        center=base,
    )


class LocalGraphAttention(torch.nn.Module):
    r"""Multi-head graph attention over batched local graphs (STATVTPred, paper eqs. 4–8).

    Each layer is a torch_geometric :class:`~torch_geometric.nn.conv.GATConv` with ``heads``
    heads whose outputs are concatenated (the paper's :math:`\Vert_{m=1}^{M}`), so the width
    stays ``channels``:

    .. math::
        h_i' = \Big\Vert_{m=1}^{H} \sum_{j \in \mathcal{N}(i) \cup \{i\}}
               \alpha^m_{ij} W^m h_j, \qquad
        \alpha^m_{ij} = \operatorname{softmax}_j\big(\operatorname{LeakyReLU}(
               a^{m\top} [W^m h_i \Vert W^m h_j \Vert W^m_e e_{ij}])\big)

    with an ELU between layers (as in the GAT paper) and a learned embedding :math:`e_{ij}` of
    the edge type (predecessor / successor, towards / away from the centre, self loop), which
    keeps the driving direction visible to the attention although messages flow both ways.

    Parameters
    ----------
    channels
        Node feature width (in and out); must be divisible by ``heads``.
    heads
        Attention heads per layer.
    layers
        Number of GAT layers (the paper uses 2).
    edge_dim
        Width of the learned edge-type embedding fed to the attention.
    dropout
        Dropout on node features before each layer and on attention coefficients.

    Shapes
    ------
    - **input:** node features :math:`(|\mathcal{V}|, F)`, a :class:`LocalGraph`
    - **output:** node features :math:`(|\mathcal{V}|, F)`
    """

    def __init__(
        self,
        channels: int,
        *,
        heads: int = 4,
        layers: int = 2,
        edge_dim: int = 16,
        dropout: float = 0.1,
    ) -> None:
        super().__init__()
        if channels % heads:
            raise ValueError(f"channels = {channels} must be divisible by heads = {heads}")
        self.channels, self.heads, self.layers = channels, heads, layers
        self.edge_embedding = torch.nn.Embedding(N_EDGE_TYPES, edge_dim)
        self.convs = torch.nn.ModuleList(
            GATConv(
                channels,
                channels // heads,
                heads=heads,
                concat=True,
                dropout=dropout,
                add_self_loops=False,  # LocalGraph carries explicit, typed self loops
                edge_dim=edge_dim,
            )
            for _ in range(layers)
        )
        self.dropout = torch.nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, graph: LocalGraph) -> torch.Tensor:
        edge_attr = self.edge_embedding(graph.edge_type)
        h = x
        for k, conv in enumerate(self.convs):
            h = conv(self.dropout(h), graph.edge_index, edge_attr)
            if k < len(self.convs) - 1:
                h = torch.nn.functional.elu(h)
        return h

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}({self.channels}, heads={self.heads}, layers={self.layers}, "
            f"edge_dim={self.edge_embedding.embedding_dim})"
        )
