"""Small networks for the matching tests, built through the real network layer."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from roadpred.network import (
    NetworkConfig,
    RoadNetwork,
    TableConfig,
    network_from_arrays,
    network_from_table,
)

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"

#: Keep every segment of the hand-made networks (no strongly-connected-component filter).
ALL = NetworkConfig(keep_largest_scc=False)


def toy_network() -> RoadNetwork:
    """FMM's toy network (edges.shp, planar), external ids = the shapefile's ``id`` field."""
    path = SHARED / "fmm_example_data" / "toy_network" / "edges.shp"
    return network_from_table(path, table=TableConfig(planar=True), config=ALL)


def lattice(w: int, h: int, step: float) -> RoadNetwork:
    """A ``w`` x ``h`` planar grid of two-way streets with ``step`` m blocks (ids 1, 2, ...)."""
    src, dst, coords = [], [], []
    for i in range(h):
        for j in range(w):
            a = i * w + j
            for b in ([a + 1] if j + 1 < w else []) + ([a + w] if i + 1 < h else []):
                for s, t in ((a, b), (b, a)):
                    src.append(s)
                    dst.append(t)
                    coords += [[(s % w) * step, (s // w) * step], [(t % w) * step, (t // w) * step]]
    n = len(src)
    return network_from_arrays(
        edge_id=np.arange(1, n + 1),
        u=np.array(src),
        v=np.array(dst),
        geom_offsets=np.arange(0, 2 * n + 1, 2),
        coords=np.array(coords, dtype=np.float64),
        planar=True,
        config=ALL,
    )
