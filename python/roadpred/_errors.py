"""Project errors. Each subclasses a builtin so callers can catch it the usual way."""

from __future__ import annotations

from typing import Any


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
    """An option has a value outside its allowed range.

    Made by :meth:`invalid` it also carries the option's config ``field``, its ``value`` and the
    ``rule`` it breaks, so the command line can name the flag the user typed instead of the
    field (``roadpred.cli.main``).
    """

    def __init__(
        self, message: str, *, field: str | None = None, value: Any = None, rule: str = ""
    ) -> None:
        super().__init__(message)
        self.field, self.value, self.rule = field, value, rule

    @classmethod
    def invalid(cls, field: str, value: Any, rule: str) -> ConfigError:
        """``field = value is invalid: rule``, with the parts kept."""
        return cls(f"{field} = {value!r} is invalid: {rule}", field=field, value=value, rule=rule)

    def __reduce__(self) -> tuple[Any, ...]:  # keep the parts through pickling (Dask workers)
        return (_config_error, (str(self), self.field, self.value, self.rule))


def _config_error(message: str, field: str | None, value: Any, rule: str) -> ConfigError:
    return ConfigError(message, field=field, value=value, rule=rule)
