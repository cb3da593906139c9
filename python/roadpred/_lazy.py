"""Deferred imports of heavy modules, so that ``roadpred --help`` and commands that do not need
them start fast (pandas and scipy take about a second to import)."""

from __future__ import annotations

import importlib
from types import ModuleType
from typing import Any


class LazyModule(ModuleType):
    """A stand-in that imports the named module on first attribute access."""

    def __init__(self, name: str) -> None:
        super().__init__(name)
        self._lazy_name = name

    def __getattr__(self, attr: str) -> Any:
        module = importlib.import_module(self._lazy_name)
        return getattr(module, attr)
