"""Online map matching: GPS fixes one at a time -> the vehicle's ``cpath`` so far.

The Rust core keeps, per vehicle, the Viterbi lattice of the last ``lag + 1`` fixes and does one
Viterbi step per new fix (``roadpred-core``'s ``online`` module). A fix is decided when every
candidate of the newest fix descends from one of its candidates (then it is exactly what the
batch matcher of :mod:`roadpred.matching` chooses), or at the latest when it is ``lag`` fixes
old; only decisions of the second kind (``OnlineTrace.forced``) can make the online path differ
from the batch path, and only within ``lag`` fixes of the fix that forced them.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import numpy.typing as npt

from roadpred import _core
from roadpred._errors import MatchError
from roadpred.config import check, option
from roadpred.matching import MatchConfig, NetworkLike, core_match_options

__all__ = ["OnlineConfig", "OnlineMatcher", "OnlineTrace"]


@dataclasses.dataclass
class OnlineConfig:
    """Options of online matching (on top of :class:`roadpred.matching.MatchConfig`)."""

    lag: int = option(8, "Fixes kept undecided behind the newest (the lattice window is lag + 1).")
    keep_segments: int = option(
        64, "Decided cpath segments kept per vehicle (0 = all; a model needs only L_in)."
    )

    def validate(self) -> None:
        check(1 <= self.lag <= 4096, "lag", self.lag, "must be between 1 and 4096")
        check(self.keep_segments >= 0, "keep_segments", self.keep_segments, ">= 0 (0 = all)")


class OnlineTrace:
    """The online state of one vehicle (a thin wrapper of ``_core.OnlineSession``)."""

    def __init__(self, net: NetworkLike, session: _core.OnlineSession) -> None:
        self._net = net
        self._s = session

    def push(
        self,
        lon: npt.ArrayLike,
        lat: npt.ArrayLike,
        t: npt.ArrayLike | None = None,
    ) -> npt.NDArray[np.uint8]:
        """Add fixes (lon/lat degrees, or metric x/y on a planar network; ``t`` in seconds).
        Returns the status code of each fix (:data:`roadpred.matching.POINT_STATUS`)."""
        x, y = self._net.to_metric(lon, lat)
        x = np.ascontiguousarray(np.atleast_1d(x), dtype=np.float64)
        y = np.ascontiguousarray(np.atleast_1d(y), dtype=np.float64)
        tt = None if t is None else np.ascontiguousarray(np.atleast_1d(t), dtype=np.float64)
        try:
            return self._s.push(x, y, tt)
        except ValueError as e:
            raise MatchError(str(e)) from e

    def cpath(self) -> tuple[npt.NDArray[np.int64], int]:
        """The current piece's dense segment indices and how many leading ones are decided."""
        cp, decided = self._s.current()
        return cp.astype(np.int64), decided

    def finish(self) -> dict[str, npt.NDArray[Any]]:
        """Decide every fix; all pieces as flat columns (``match_batch``'s names, one trip)."""
        return self._s.finish()

    @property
    def n_points(self) -> int:
        return self._s.n_points

    @property
    def forced(self) -> int:
        """Fixes decided by the lag bound instead of by convergence."""
        return self._s.forced

    def __repr__(self) -> str:
        return repr(self._s)


class OnlineMatcher:
    """Opens :class:`OnlineTrace` s over one network with one set of options.

    Parameters
    ----------
    net
        The road network (:class:`roadpred.network.RoadNetwork`).
    ubodt
        Its UBODT (:func:`roadpred.matching.ubodt_cached`).
    config, online
        Matching options (as the batch matcher) and the online window options.
    """

    def __init__(
        self,
        net: NetworkLike,
        ubodt: _core.Ubodt,
        *,
        config: MatchConfig | None = None,
        online: OnlineConfig | None = None,
    ) -> None:
        self.config = config or MatchConfig()
        self.online = online or OnlineConfig()
        self.config.validate()
        self.online.validate()
        if ubodt.fingerprint != net.fingerprint:
            raise MatchError("the UBODT was built for another network; rebuild it")
        self.net = net
        try:
            self._m = _core.OnlineMatcher(
                net.core,
                ubodt,
                lag=self.online.lag,
                keep_segments=self.online.keep_segments,
                options=core_match_options(self.config, net),
            )
        except ValueError as e:
            raise MatchError(str(e)) from e

    def trace(self) -> OnlineTrace:
        """A new, empty vehicle state."""
        return OnlineTrace(self.net, self._m.session())

    def __repr__(self) -> str:
        return f"OnlineMatcher(lag={self.online.lag}, keep_segments={self.online.keep_segments})"
