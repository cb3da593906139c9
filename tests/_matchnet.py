"""A minimal stand-in for :class:`roadpred.network.RoadNetwork` used by the matching tests."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from roadpred import _core

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


class TableNet:
    """Planar network from per-segment (id, source, target, polyline) rows."""

    planar = True
    crs_metric = "planar"

    def __init__(self, edge_id: Any, source: Any, target: Any, lines: list[Any]) -> None:
        self.edge_id = np.asarray(edge_id, dtype=np.int64)
        self.node_id, inv = np.unique(np.concatenate([source, target]), return_inverse=True)
        n = len(self.edge_id)
        self.u_idx = inv[:n].astype(np.uint32)
        self.v_idx = inv[n:].astype(np.uint32)
        counts = [len(c) for c in lines]
        self.geom_offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.uint32)
        self.xy = np.concatenate([np.asarray(c, dtype=np.float64) for c in lines])
        seg = np.diff(self.xy, axis=0)
        step = np.hypot(seg[:, 0], seg[:, 1])
        cum = np.concatenate([[0], np.cumsum(step)])
        self.length_m = cum[self.geom_offsets[1:] - 1] - cum[self.geom_offsets[:-1]]
        self.core = _core.Network(
            len(self.node_id), self.u_idx, self.v_idx, self.length_m, self.geom_offsets, self.xy
        )
        h = hashlib.sha256()
        for a in (self.edge_id, self.u_idx, self.v_idx, self.xy):
            h.update(np.ascontiguousarray(a).tobytes())
        self.fingerprint = h.hexdigest()
        self.succ_offsets, self.succ = self.core.successors_csr()

    @property
    def n_segments(self) -> int:
        return len(self.edge_id)

    def successors(self, i: int) -> npt.NDArray[np.uint32]:
        return self.succ[self.succ_offsets[i] : self.succ_offsets[i + 1]]

    def index_of(self, ids: Any) -> npt.NDArray[np.int64]:
        order = np.argsort(self.edge_id)
        return order[np.searchsorted(self.edge_id[order], np.asarray(ids))]

    def to_metric(self, lon: Any, lat: Any) -> tuple[Any, Any]:
        return np.asarray(lon, dtype=np.float64), np.asarray(lat, dtype=np.float64)


def toy_network() -> TableNet:
    """FMM's toy network (edges.shp), ids = the shapefile's ``id`` field."""
    import pyogrio
    import shapely

    df = pyogrio.read_dataframe(SHARED / "fmm_example_data" / "toy_network" / "edges.shp")
    lines = [shapely.get_coordinates(g) for g in df.geometry]
    return TableNet(df["id"].to_numpy(), df["source"].to_numpy(), df["target"].to_numpy(), lines)


def lattice(w: int, h: int, step: float) -> TableNet:
    """A ``w`` x ``h`` grid of two-way streets with ``step`` m blocks (ids 1, 2, ...)."""
    src, dst, lines = [], [], []
    for i in range(h):
        for j in range(w):
            a = i * w + j
            for b in ([a + 1] if j + 1 < w else []) + ([a + w] if i + 1 < h else []):
                for s, t in ((a, b), (b, a)):
                    src.append(s)
                    dst.append(t)
                    lines.append(
                        [[(s % w) * step, (s // w) * step], [(t % w) * step, (t // w) * step]]
                    )
    return TableNet(np.arange(1, len(src) + 1), src, dst, lines)
