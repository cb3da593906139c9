"""roadpred: predict where a vehicle drives next on a road network.

The pipeline, one function per stage (each with its typed config)::

    import roadpred as rp

    net = rp.default_network()                   # or rp.network_build("city.osm.pbf")
    net.save("net")
    rp.simulate(net, "sim", config=rp.SimConfig(vehicles=8, hours=0.5))  # or rp.gps_import(...)
    trips, report = rp.clean_trips(rp.read_trips("sim/trips.parquet"))
    rp.match_trips(net, trips, rp.MatchConfig(), cache_dir="net").to_parquet("matched.parquet")
    rp.dataset_build("matched.parquet", net, out_dir="data")
    rp.train("data", out_dir="run", model_config=rp.ModelConfig(kind="markov", markov_order=2))
    print(rp.evaluate_run("run")["amr"])     # AMR in % on the test split

The names below are imported on first use (PEP 562), so ``import roadpred`` and the CLI stay fast;
torch, pandas and the Rust core load only when a stage that needs them is called.
"""

from __future__ import annotations

import importlib
from importlib.metadata import PackageNotFoundError, version
from typing import TYPE_CHECKING, Any

from roadpred._errors import (
    ConfigError,
    DatasetError,
    GPSError,
    MatchError,
    NetworkError,
    RoadpredError,
)

try:
    __version__ = version("roadpred")
except PackageNotFoundError:  # pragma: no cover - running from a source tree without install
    __version__ = "0.0.0+unknown"

# public name -> the module that defines it (one place per concept)
_API: dict[str, str] = {
    # road network
    "RoadNetwork": "network",
    "NetworkConfig": "network",
    "TableConfig": "network",
    "network_build": "network",
    "network_load": "network",
    "network_from_osm": "network",
    "network_from_graphml": "network",
    "network_from_table": "network",
    "default_network": "network",
    "export_geojson": "network",
    # GPS: readers, the trips table, cleaning, the simulated default fleet
    "ImportConfig": "readers",
    "gps_import": "readers",
    "read_gps": "readers",
    "read_trips": "trips",
    "trips_schema": "trips",
    "CleanConfig": "cleaning",
    "clean_trips": "cleaning",
    "gps_clean": "cleaning",
    "SimConfig": "simulate",
    "simulate": "simulate",
    "simulate_fleet": "simulate",
    "read_truth": "simulate",
    "matching_accuracy": "simulate_eval",
    # map matching
    "MatchConfig": "matching",
    "MatchResult": "matching",
    "MatchedPiece": "matching",
    "match_trips": "matching",
    # windows
    "DatasetConfig": "dataset",
    "WindowDataset": "dataset",
    "dataset_build": "dataset",
    "dataset_load": "dataset",
    # models, training, evaluation
    "ModelConfig": "models.config",
    "build_model": "models.base",
    "TrainConfig": "train",
    "train": "train",
    "load_run": "train",
    "EvalConfig": "evaluate",
    "evaluate_run": "evaluate",
    "amr": "metrics",
    "de": "metrics",
    "predict": "decode",
    # presets: the demo and the paper's experiments
    "DemoConfig": "demo",
    "run_demo": "demo",
    "ExperimentConfig": "experiments",
    "run_experiment": "experiments",
}

__all__ = [
    "ConfigError",
    "DatasetError",
    "GPSError",
    "MatchError",
    "NetworkError",
    "RoadpredError",
    "__version__",
    *_API,
]


def __getattr__(name: str) -> Any:
    module = _API.get(name)
    if module is None:
        raise AttributeError(f"module 'roadpred' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"roadpred.{module}"), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(__all__)


if TYPE_CHECKING:  # the static view of the lazy names, for mypy and editors
    from roadpred.cleaning import CleanConfig, clean_trips, gps_clean
    from roadpred.dataset import DatasetConfig, WindowDataset, dataset_build, dataset_load
    from roadpred.decode import predict
    from roadpred.demo import DemoConfig, run_demo
    from roadpred.evaluate import EvalConfig, evaluate_run
    from roadpred.experiments import ExperimentConfig, run_experiment
    from roadpred.matching import MatchConfig, MatchedPiece, MatchResult, match_trips
    from roadpred.metrics import amr, de
    from roadpred.models.base import build_model
    from roadpred.models.config import ModelConfig
    from roadpred.network import (
        NetworkConfig,
        RoadNetwork,
        TableConfig,
        default_network,
        export_geojson,
        network_build,
        network_from_graphml,
        network_from_osm,
        network_from_table,
        network_load,
    )
    from roadpred.readers import ImportConfig, gps_import, read_gps
    from roadpred.simulate import SimConfig, read_truth, simulate, simulate_fleet
    from roadpred.simulate_eval import matching_accuracy
    from roadpred.train import TrainConfig, load_run, train
    from roadpred.trips import read_trips, trips_schema
