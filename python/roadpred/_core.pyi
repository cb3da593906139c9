"""Type stub of the Rust extension module (checked with mypy.stubtest in the test command)."""

import os
from collections.abc import Callable
from typing import Any, TypedDict, final, type_check_only

import numpy as np
import numpy.typing as npt

__all__ = [
    "MATCH_OPTIONS",
    "Network",
    "OnlineMatcher",
    "OnlineSession",
    "Ubodt",
    "__version__",
    "match_batch",
]

__version__: str

@final
class Network:
    """A road-segment graph with its spatial index, in metric coordinates."""

    def __new__(
        cls,
        n_nodes: int,
        u: npt.NDArray[np.uint32],
        v: npt.NDArray[np.uint32],
        length_m: npt.NDArray[np.float64],
        geom_offsets: npt.NDArray[np.uint32],
        xy: npt.NDArray[np.float64],
        *,
        drop_uturns: bool = False,
    ) -> Network: ...
    @property
    def n_segments(self) -> int: ...
    @property
    def n_nodes(self) -> int: ...
    def successors_csr(self) -> tuple[npt.NDArray[np.uint32], npt.NDArray[np.uint32]]: ...
    def predecessors_csr(self) -> tuple[npt.NDArray[np.uint32], npt.NDArray[np.uint32]]: ...
    def nearest(
        self,
        x: npt.NDArray[np.float64],
        y: npt.NDArray[np.float64],
        *,
        k: int,
        radius_m: float,
    ) -> tuple[
        npt.NDArray[np.uint32],
        npt.NDArray[np.uint32],
        npt.NDArray[np.float64],
        npt.NDArray[np.float64],
        npt.NDArray[np.float64],
        npt.NDArray[np.float64],
    ]: ...
    def route_costs(
        self,
        sources: npt.NDArray[np.uint32],
        target_offsets: npt.NDArray[np.uint64],
        targets: npt.NDArray[np.uint32],
        bounds: npt.NDArray[np.float64],
        *,
        turn_cost_m: float,
    ) -> npt.NDArray[np.float64]: ...
    def turn_angles(
        self, a: npt.NDArray[np.uint32], b: npt.NDArray[np.uint32]
    ) -> npt.NDArray[np.float64]: ...

@final
class Ubodt:
    """Upper-bounded origin-destination table (heap or memory-mapped file), or on-demand rows."""

    @staticmethod
    def build(network: Network, *, delta_m: float, fingerprint: str, threads: int) -> Ubodt: ...
    @staticmethod
    def build_file(
        network: Network,
        path: str | os.PathLike[str],
        *,
        delta_m: float,
        fingerprint: str,
        threads: int,
    ) -> Ubodt: ...
    @staticmethod
    def on_demand(network: Network, *, delta_m: float, fingerprint: str) -> Ubodt: ...
    @staticmethod
    def estimate(
        network: Network, *, delta_m: float, samples: int, threads: int
    ) -> tuple[float, float, float]: ...
    @staticmethod
    def load(
        network: Network,
        path: str | os.PathLike[str],
        *,
        fingerprint: str | None = None,
        delta_m: float | None = None,
    ) -> Ubodt: ...
    def save(self, path: str | os.PathLike[str]) -> None: ...
    def verify(self) -> None: ...
    @property
    def mode(self) -> str: ...
    @property
    def mapped(self) -> bool: ...
    @property
    def delta_m(self) -> float: ...
    @property
    def fingerprint(self) -> str: ...
    @property
    def n_rows(self) -> int: ...
    @property
    def n_sources(self) -> int: ...
    @property
    def n_nodes(self) -> int: ...
    @property
    def memory_bytes(self) -> int: ...
    def get(self, source: int, target: int) -> tuple[float, int] | None: ...
    def path(self, network: Network, source: int, target: int) -> list[int] | None: ...

@type_check_only
class MatchOptions(TypedDict):
    """The matcher's options (``options=`` of :func:`match_batch` and :class:`OnlineMatcher`):
    exactly the keys of :data:`MATCH_OPTIONS`; built by ``roadpred.matching.core_match_options``."""

    k: int
    radius_m: float
    gps_error_m: float
    reverse_tolerance_m: float
    max_speed_mps: float
    fallback_delta_m: float
    transition_beta_m: float
    heading_weight: float
    uturn_penalty: float
    speed_weight: float
    route_time_weight: float
    route_time_min_gap_m: float
    transition_beta_gap: float
    transition_beta_min_gap_m: float
    transition_beta_max_gap_m: float
    transition_beta_min_dt_s: float
    transition_beta_per_s: float
    heading_max_gap_m: float
    class_prior_weight: float
    sparse_k: int
    sparse_radius_m: float
    sparse_gap_m: float
    turn_cost_m: float
    posterior_temperature: float
    emission_huber_m: float
    junction_penalty: float
    route_shape_weight: float
    min_step_m: float
    road_speed_mps: npt.NDArray[np.float64] | None

#: The keys of :class:`MatchOptions`, as the binding reads them.
MATCH_OPTIONS: tuple[str, ...]

def match_batch(
    network: Network,
    ubodt: Ubodt,
    x: npt.NDArray[np.float64],
    y: npt.NDArray[np.float64],
    offsets: npt.NDArray[np.uint64],
    t: npt.NDArray[np.float64] | None = None,
    *,
    options: MatchOptions,
    route_cache_bytes: int,
    threads: int,
    progress: Callable[[int], object] | None = None,
    chunk: int,
) -> dict[str, Any]: ...

@final
class OnlineMatcher:
    """Online (incremental Viterbi) matching options over one network; opens sessions."""

    def __new__(
        cls,
        network: Network,
        ubodt: Ubodt,
        *,
        options: MatchOptions,
        lag: int,
        keep_segments: int,
    ) -> OnlineMatcher: ...
    def session(self) -> OnlineSession: ...
    @property
    def lag(self) -> int: ...

@final
class OnlineSession:
    """The online matching state of one vehicle."""

    def push(
        self,
        x: npt.NDArray[np.float64],
        y: npt.NDArray[np.float64],
        t: npt.NDArray[np.float64] | None = None,
    ) -> npt.NDArray[np.uint8]: ...
    def current(self) -> tuple[npt.NDArray[np.uint32], int]: ...
    def finish(self) -> dict[str, npt.NDArray[Any]]: ...
    @property
    def n_points(self) -> int: ...
    @property
    def forced(self) -> int: ...
    @property
    def window_len(self) -> int: ...
