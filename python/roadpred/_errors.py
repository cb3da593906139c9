"""Project errors. Each subclasses a builtin so callers can catch it the usual way."""

from __future__ import annotations


class RoadpredError(Exception):
    """Base class of every error roadpred raises on purpose (the CLI prints these in one line)."""


class NetworkError(RoadpredError, ValueError):
    """A road network input is missing, malformed or unusable."""


class GPSError(RoadpredError, ValueError):
    """A GPS input is malformed (raised only in strict mode or when nothing is readable)."""


class MatchError(RoadpredError, ValueError):
    """Map matching was given inconsistent inputs (network/UBODT mismatch, bad options)."""


class DatasetError(RoadpredError, ValueError):
    """A window dataset cannot be built or does not fit the model / network it is used with."""


class ConfigError(RoadpredError, ValueError):
    """An option has a value outside its allowed range."""
