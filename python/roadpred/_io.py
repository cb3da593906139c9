"""Small I/O helpers shared by every stage: atomic writes and JSON."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block succeeds.

    Works for files and for directories (whatever the block creates at the yielded path). A crash
    inside the block leaves no half-written artifact at ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    target = tmp / path.name
    try:
        yield target
        if not target.exists():
            raise FileNotFoundError(f"nothing was written to {target}")
        if path.is_dir() and not path.is_symlink():
            old = path.with_name(f".{path.name}.old-{os.getpid()}")
            path.rename(old)
            target.rename(path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            target.replace(path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def write_json(path: str | Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON, atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=False, default=str) + "\n")


def read_json(path: str | Path) -> Any:
    return json.loads(Path(path).read_text())


def read_versioned(
    path: Path,
    *,
    want: dict[str, Any],
    error: type[Exception],
    missing: str,
    rebuild: str,
    read: Callable[[Path], Any] = read_json,
) -> Any:
    """Read a stored artifact and check that it is the kind and version this code writes.

    ``path`` must be a file (else ``error(missing)``); every key of ``want`` must hold its value
    in what ``read(path)`` returns (else ``error`` naming the found and the wanted values, then
    ``rebuild``: how to make a current one).
    """
    if not path.is_file():
        raise error(missing)
    obj = read(path)
    got = {k: obj.get(k) for k in want}
    if got != want:
        found = " ".join(f"{k} {v!r}" for k, v in got.items())
        wanted = " ".join(f"{k} {v!r}" for k, v in want.items())
        raise error(f"{path}: {found} is not {wanted}; {rebuild}")
    return obj
