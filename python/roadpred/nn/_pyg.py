"""torch_geometric imports, in one place.

torch_geometric 2.8 still calls ``torch.jit.script`` at import time, which torch >= 2.10 reports
with a ``FutureWarning`` (the test suite turns warnings into errors). The warning is about
torch_geometric's internals, not about anything roadpred does, so it is silenced here only.
"""

from __future__ import annotations

import warnings

with warnings.catch_warnings():
    warnings.filterwarnings("ignore", message=r".*torch\.jit\.script.*", category=FutureWarning)
    from torch_geometric.nn import GATConv

__all__ = ["GATConv"]
