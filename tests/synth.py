"""Small synthetic networks and matched paths for the dataset / model / training tests."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pandas as pd

from roadpred._core import Network


@dataclass
class FakeNetwork:
    """The attributes of a RoadNetwork the ML stack reads."""

    core: Network
    u: npt.NDArray[np.int64]
    v: npt.NDArray[np.int64]
    edge_id: npt.NDArray[np.int64]
    succ_offsets: npt.NDArray[np.uint32]
    succ: npt.NDArray[np.uint32]
    fingerprint: str

    @property
    def n_segments(self) -> int:
        return len(self.edge_id)


def grid_network(
    nx: int = 4, ny: int = 4, *, spacing_m: float = 100.0, id_base: int = 1000
) -> FakeNetwork:
    """A two-way ``nx x ny`` grid, every street both directions, built with the Rust core."""
    nodes = np.arange(nx * ny).reshape(ny, nx)
    xy = np.stack(
        [np.tile(np.arange(nx), ny) * spacing_m, np.repeat(np.arange(ny), nx) * spacing_m], axis=1
    ).astype(np.float64)
    pairs = []
    for j in range(ny):
        for i in range(nx):
            if i + 1 < nx:
                pairs.append((nodes[j, i], nodes[j, i + 1]))
            if j + 1 < ny:
                pairs.append((nodes[j, i], nodes[j + 1, i]))
    uv = np.array([p for a, b in pairs for p in ((a, b), (b, a))], dtype=np.uint32)
    u, v = uv[:, 0].copy(), uv[:, 1].copy()
    n = len(u)
    geom_offsets = np.arange(0, 2 * n + 1, 2, dtype=np.uint32)
    geom = np.empty((2 * n, 2))
    geom[0::2], geom[1::2] = xy[u], xy[v]
    core = Network(nx * ny, u, v, np.full(n, spacing_m), geom_offsets, geom, drop_uturns=False)
    off, succ = core.successors_csr()
    edge_id = id_base + 7 * np.arange(n, dtype=np.int64)  # external ids differ from indices
    fp = hashlib.sha256(np.concatenate([u, v]).tobytes()).hexdigest()
    return FakeNetwork(core, u.astype(np.int64), v.astype(np.int64), edge_id, off, succ, fp)


def random_walks(
    net: Any,
    *,
    n_trips: int,
    length: int,
    seed: int = 0,
    no_uturn: bool = True,
    n_vehicles: int | None = None,
) -> pd.DataFrame:
    """Random walks as matcher output: ``trip_id``, ``vehicle_id``, ``cpath`` (external ids).

    ``net`` is a :class:`FakeNetwork` or a :class:`roadpred.network.RoadNetwork` (anything with
    ``u``, ``v``, ``succ_offsets``, ``succ``, ``edge_id``). U-turns are avoided where another
    successor exists; a walk ends early at a dead end.
    """
    rng = np.random.default_rng(seed)
    off, succ = net.succ_offsets.astype(np.int64), net.succ.astype(np.int64)
    rows = []
    for t in range(n_trips):
        s = int(rng.integers(net.n_segments))
        path = [s]
        while len(path) < length:
            nxt = succ[off[s] : off[s + 1]]
            if len(nxt) == 0:
                break
            if no_uturn and len(nxt) > 1:
                back = nxt[net.v[nxt] == net.u[s]]
                if len(back) < len(nxt):
                    nxt = nxt[net.v[nxt] != net.u[s]]
            s = int(rng.choice(nxt))
            path.append(s)
        veh = t % n_vehicles if n_vehicles else t
        rows.append({"trip_id": f"t{t}", "vehicle_id": veh, "cpath": net.edge_id[path].tolist()})
    return pd.DataFrame(rows)


def write_matched(df: pd.DataFrame, path: Path) -> Path:
    df.to_parquet(path, index=False)
    return path
