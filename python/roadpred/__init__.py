"""roadpred: predict where a vehicle drives next on a road network.

The pipeline: OpenStreetMap (or an edge table) -> :class:`RoadNetwork` -> GPS trips ->
map matching (Rust core) -> segment-sequence windows -> STATVTPred and baselines -> DE / AMR.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

from roadpred._errors import RoadpredError

try:
    __version__ = version("roadpred")
except PackageNotFoundError:  # pragma: no cover - running from a source tree without install
    __version__ = "0.0.0+unknown"

__all__ = ["RoadpredError", "__version__"]
