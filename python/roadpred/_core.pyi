"""Type stub of the Rust extension module (checked with mypy.stubtest in the test command)."""

from typing import final

import numpy as np
import numpy.typing as npt

__all__ = ["Network", "__version__"]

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
        k: int = 8,
        radius: float = 300.0,
    ) -> tuple[
        npt.NDArray[np.uint32],
        npt.NDArray[np.uint32],
        npt.NDArray[np.float64],
        npt.NDArray[np.float64],
        npt.NDArray[np.float64],
        npt.NDArray[np.float64],
    ]: ...
