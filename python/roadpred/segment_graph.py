"""The directed segment graph shared by the dataset, the Filter and the models (numpy only).

Dense index ``i`` is the network's segment index and the models' vocabulary index; the
external id is ``edge_id[i]``. Kept free of torch so that the dataset stage and the CLI load fast.
"""

from __future__ import annotations

import functools
import hashlib
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from roadpred._errors import DatasetError

__all__ = ["SegmentGraph", "predecessors_csr"]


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

    @functools.cached_property
    def _pred_csr(self) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
        return predecessors_csr(self.succ_offsets, self.succ)

    @property
    def pred_offsets(self) -> npt.NDArray[np.int64]:
        """Offsets of the predecessor CSR (built from the successors on first use)."""
        return self._pred_csr[0]

    @property
    def pred(self) -> npt.NDArray[np.int64]:
        """Predecessors of ``i``: ``pred[pred_offsets[i]:pred_offsets[i + 1]]``, sorted."""
        return self._pred_csr[1]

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

    def index_of(self, edge_ids: npt.ArrayLike) -> npt.NDArray[np.int64]:
        """Dense indices of external ids; ``-1`` where an id is not in the network."""
        ids = np.asarray(edge_ids, dtype=np.int64)
        order = np.argsort(self.edge_id, kind="stable")
        sorted_ids = self.edge_id[order]
        pos = np.searchsorted(sorted_ids, ids)
        pos_c = np.minimum(pos, len(sorted_ids) - 1)
        found = (pos < len(sorted_ids)) & (sorted_ids[pos_c] == ids)
        return np.where(found, order[pos_c], -1).astype(np.int64)


def predecessors_csr(
    succ_offsets: npt.NDArray[np.integer], succ: npt.NDArray[np.integer]
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """The predecessor CSR of a successor CSR (for graphs that carry successors only).

    Each predecessor list comes out sorted ascending, as :class:`roadpred.network.RoadNetwork`
    keeps its own (from the Rust core).
    """
    off = np.asarray(succ_offsets, dtype=np.int64)
    nxt = np.asarray(succ, dtype=np.int64)
    n = len(off) - 1
    rows = np.repeat(np.arange(n, dtype=np.int64), np.diff(off))
    order = np.lexsort((rows, nxt))  # by target, then by source
    pred_offsets = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(nxt, minlength=n), out=pred_offsets[1:])
    return pred_offsets, rows[order]
