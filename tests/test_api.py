"""The public API of ``import roadpred``: every name resolves, and the docstring's pipeline runs."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import roadpred


def test_every_public_name_resolves() -> None:
    for name in roadpred.__all__:
        assert getattr(roadpred, name) is not None, name
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        _ = roadpred.nope  # type: ignore[attr-defined]


def test_import_is_light() -> None:
    """``import roadpred`` loads neither torch nor pandas (the CLI's start-up time)."""
    code = "import sys, roadpred; print(sorted({'torch', 'pandas'} & set(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_docstring_pipeline_runs(tmp_path: Path) -> None:
    """The ten-line example in ``roadpred.__doc__`` (and docs/architecture.md) runs as written."""
    doc = roadpred.__doc__ or ""
    block = re.search(r"::\n\n((?:    .*\n|\n)+)", doc)
    assert block is not None
    code = textwrap.dedent(block.group(1))
    assert "rp.evaluate_run" in code
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        env=env,
        timeout=240,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    amr = float(out.stdout.strip().splitlines()[-1])
    assert 0.0 < amr <= 100.0
    assert (tmp_path / "run").is_dir() and (tmp_path / "matched.parquet").is_file()
