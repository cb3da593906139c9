"""A small, self-contained sample deployment: a lon/lat grid network, a simulated fleet on it,
the matched paths, windows and a trained Markov chain. Tests, the serving benchmark and the
README's first steps use it; it builds in seconds on one core.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from roadpred.network import RoadNetwork

__all__ = ["SampleRun", "build_sample_run", "sample_format", "sample_network"]


def sample_format() -> str:
    """The formats a sample is stored in (network, dataset, checkpoint), e.g. ``n1-d3-c1``: a
    sample built with other formats cannot be loaded (a cache directory can be keyed by it)."""
    from roadpred.dataset import FORMAT_VERSION as DATASET
    from roadpred.network import FORMAT_VERSION as NETWORK
    from roadpred.train import CHECKPOINT_FORMAT

    return f"n{NETWORK}-d{DATASET}-c{CHECKPOINT_FORMAT}"


def sample_network(
    nx: int = 8,
    ny: int = 8,
    *,
    spacing_m: float = 150.0,
    lon0: float = 24.93,
    lat0: float = 60.165,
) -> RoadNetwork:
    """A two-way ``nx x ny`` street grid in lon/lat (near Helsinki), ``spacing_m`` blocks."""
    from roadpred.network import network_from_arrays

    dlon = spacing_m / (111_320.0 * math.cos(math.radians(lat0)))
    dlat = spacing_m / 110_540.0
    pairs = []
    for j in range(ny):
        for i in range(nx):
            a = j * nx + i
            if i + 1 < nx:
                pairs += [(a, a + 1), (a + 1, a)]
            if j + 1 < ny:
                pairs += [(a, a + nx), (a + nx, a)]
    uv = np.array(pairs, dtype=np.int64)
    node_ll = np.stack(
        [lon0 + (np.arange(nx * ny) % nx) * dlon, lat0 + (np.arange(nx * ny) // nx) * dlat], 1
    )
    coords = np.empty((2 * len(uv), 2))
    coords[0::2], coords[1::2] = node_ll[uv[:, 0]], node_ll[uv[:, 1]]
    return network_from_arrays(
        edge_id=np.arange(1, len(uv) + 1, dtype=np.int64) * 10,
        u=uv[:, 0] + 100,
        v=uv[:, 1] + 100,
        geom_offsets=np.arange(0, 2 * len(uv) + 1, 2),
        coords=coords,
        highway=["residential"] * len(uv),
        source="sample grid",
    )


@dataclass
class SampleRun:
    """Where :func:`build_sample_run` put things."""

    root: Path
    network_dir: Path
    trips: Path  # simulated GPS fixes (trips schema)
    truth: Path  # true paths per trip
    run_dir: Path


def build_sample_run(
    out: str | Path,
    *,
    seed: int = 0,
    vehicles: int = 8,
    network: RoadNetwork | None = None,
) -> SampleRun:
    """Build (or reuse) the sample deployment under ``out``; returns its paths. ``network``
    replaces the grid (e.g. :func:`roadpred.network.default_network`, Helsinki).

    A sample is reused only when its ``sample.json`` names this code's formats
    (:func:`sample_format`); one of other formats (or from before ``sample.json``) is refused
    with a :class:`~roadpred._errors.ConfigError`, never used nor deleted.
    """
    import json

    import pandas as pd

    from roadpred._errors import ConfigError
    from roadpred._io import atomic_path
    from roadpred.dataset import DatasetConfig, dataset_build
    from roadpred.matching import MatchConfig, match_trips
    from roadpred.models.config import ModelConfig
    from roadpred.simulate import SimConfig, simulate_fleet
    from roadpred.train import TrainConfig, train

    root = Path(out)
    res = SampleRun(
        root,
        root / "network",
        root / "trips.parquet",
        root / "truth.parquet",
        root / "run",
    )
    stamp = root / "sample.json"
    fmt = sample_format()
    if (res.run_dir / "best.pt").exists() and res.truth.exists():
        try:
            got = json.loads(stamp.read_text()).get("format")
        except (OSError, ValueError, AttributeError):
            got = None
        if got == fmt:
            return res
        raise ConfigError(
            f"{root}: holds a sample of format {got or 'unknown (no sample.json)'}, not {fmt} "
            "(built by another roadpred); delete it or build the sample in another directory"
        )
    root.mkdir(parents=True, exist_ok=True)
    net = network if network is not None else sample_network()
    net.save(res.network_dir)
    sim = simulate_fleet(
        net,
        SimConfig(
            vehicles=vehicles,
            hours=0.5,
            interval_s=10.0,
            trip_minutes=4.0,
            break_minutes=1.0,
            min_leg_m=400.0,
            zone_radius_m=150.0,
            seed=seed,
            outlier_prob=0.0,
            dropout_prob=0.0,
            duplicate_prob=0.0,
        ),
    )
    sim.trips.to_parquet(res.trips, index=False)
    truth = pd.DataFrame(
        {
            "trip_id": sim.paths["trip_id"].to_numpy(),
            "vehicle_id": sim.paths["vehicle_id"].to_numpy(),
            "path": pd.Series([[int(s) for s in p] for p in sim.paths["path"]], dtype=object),
        }
    )
    truth.to_parquet(res.truth, index=False)
    matched = match_trips(net, sim.trips, MatchConfig(radius_m=100.0, gps_error_m=15.0))
    matched.to_parquet(root / "matched.parquet")
    dataset_build(
        root / "matched.parquet",
        net,
        out_dir=root / "data",
        config=DatasetConfig(l_in=8, l_out=4),
    )
    train(
        root / "data",
        out_dir=res.run_dir,
        config=TrainConfig(epochs=1, progress=False, threads=1),
        model_config=ModelConfig(kind="markov"),
    )
    with atomic_path(stamp) as tmp:
        tmp.write_text(json.dumps({"format": fmt}))
    return res
