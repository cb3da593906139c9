"""The output check shared by every CLI command that writes (``roadpred.cli`` and
``roadpred.serve.cli``): the ``--force`` option and :func:`output`."""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Annotated

import typer

from roadpred._io import allow_replace, check_output, read_json

Force = Annotated[
    bool,
    typer.Option(
        "--force", help="replace the output even if it is a directory roadpred did not write"
    ),
]


def output(
    out: Path | None, *inputs: Path | None, kind: str, force: bool = False
) -> contextlib.AbstractContextManager[None]:
    """Check ``out`` before any work (never an input, never a foreign directory or special
    file); the returned context lets ``--force`` replace a foreign directory."""
    if out is None:
        return contextlib.nullcontext()
    check_output(out, inputs=inputs, force=force, kind=kind)
    return allow_replace(out) if force else contextlib.nullcontext()


def run_inputs(run: Path) -> list[Path]:
    """What a run was made from, for the output check of a command that reads the run: its
    dataset directory and the matched file the windows were cut from (an ``-o`` onto that file
    replaced it with predictions). Unreadable parts are left out: loading the run says why."""
    found: list[Path] = []
    with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
        data = Path(read_json(run / "config.json")["dataset_dir"])
        found.append(data)
        found.append(Path(read_json(data / "manifest.json")["input"]))
    return found
