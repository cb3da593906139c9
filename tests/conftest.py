from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from synth import FakeNetwork, grid_network


def shared_data() -> Path:
    """``../shared/data`` next to the repository (skips the test when absent)."""
    path = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
    if not path.is_dir():
        pytest.skip("shared data not available")
    return path


@pytest.fixture(scope="session")
def grid() -> FakeNetwork:
    return grid_network(4, 4)
