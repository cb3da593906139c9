"""Small I/O helpers shared by every stage: safe atomic writes, strict JSON, run locks.

Every output a command writes goes through :func:`atomic_path`, which never destroys what the
tool did not write: it replaces a regular file, an empty directory, or a directory that carries
the tool's marker; it refuses a non-empty foreign directory (unless forced with
:func:`allow_replace`, the CLI's ``--force``), any special file (device node, FIFO, socket), and
an output that is also an input of the same command (:func:`check_output`).
"""

from __future__ import annotations

import contextlib
import contextvars
import errno
import json
import math
import os
import shutil
import stat
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

from roadpred._errors import RoadpredError

#: The file that marks a directory as written by roadpred (so a later ``-o`` may replace it).
MARKER = ".roadpred"
#: Hidden ``.NAME.*.tmp`` / ``.NAME.old-*`` leftovers older than this are removed even when
#: their pid looks alive (pids get reused).
STALE_TMP_S = 24 * 3600.0


class OutputError(RoadpredError, FileExistsError):
    """An output path cannot be written without destroying something the tool did not write."""


#: Resolved paths that the current command may replace whatever they hold (``--force``).
_forced: contextvars.ContextVar[frozenset[Path]] = contextvars.ContextVar(
    "roadpred_forced_outputs", default=frozenset()
)


def _is_tool_dir(path: Path) -> bool:
    if (path / MARKER).is_file():
        return True
    if [p.name for p in path.iterdir()] == [".lock"]:  # a run being started (dir_lock)
        return True
    # written before the marker existed: a saved network, a simulation directory
    try:
        meta = json.loads((path / "network.json").read_text())
        if isinstance(meta, dict) and meta.get("format") == "roadpred-network":
            return True
    except (OSError, ValueError):
        pass
    if (path / "windows.npz").is_file() and (path / "manifest.json").is_file():
        return True  # a dataset (`roadpred dataset build`) written before the marker
    if (path / "config.json").is_file() and (
        (path / "truth.parquet").is_file()  # a simulation
        or (path / "last.pt").is_file()  # a training run
    ):
        return True
    # a demo's or an experiment's output
    demo = (path / "report.md").is_file() and (path / "metrics.json").is_file()
    return demo or ((path / "results.json").is_file() and (path / "results.md").is_file())


def _inside(child: Path, parent: Path) -> bool:
    return child == parent or parent in child.parents


def check_output(
    path: str | Path,
    *,
    inputs: Iterable[str | Path | None] = (),
    force: bool = False,
    kind: str | None = None,
) -> None:
    """Raise :class:`OutputError` unless writing ``path`` is safe.

    Always refused: ``path`` is (or holds) one of ``inputs``; ``path`` is a special file.
    Refused unless ``force``: ``path`` is an existing file inside an input directory (a
    network's ``network.json``, a run's ``best.pt``); ``path`` is a non-empty directory that
    roadpred did not write; ``kind`` (``"file"`` or ``"dir"``: what will be written) differs
    from what is there. ``kind="into"`` is a directory that files are added to (a dataset):
    only an input equal to ``path`` and a non-directory at ``path`` are refused. ``kind="own"``
    is a directory that files are added to and that the command takes as its own (a run, the
    demo's or an experiment's output; :func:`mark_dir`): refused as ``"into"``, and also when it
    is a non-empty directory that roadpred did not write, unless ``force`` (which adds to it and
    deletes nothing).
    """
    path = Path(path)
    real = path.resolve()
    force = force or real in _forced.get()
    for inp in inputs:
        if inp is None:
            continue
        src = Path(inp).resolve()
        if src == real or (kind != "into" and _inside(src, real)):
            what = "is" if src == real else "contains"
            raise OutputError(
                f"output {path} {what} the input {inp} of this command; choose another output path"
            )
        if src.is_dir() and _inside(real, src) and os.path.lexists(path) and not force:
            raise OutputError(
                f"output {path} would overwrite a file of the input {inp} of this command; "
                "choose another output path or pass --force to replace it"
            )
    try:
        st = path.lstat()
    except FileNotFoundError:
        return
    mode = st.st_mode
    if kind in ("into", "own"):
        if path.is_dir():
            if kind == "into" or force or not any(path.iterdir()) or _is_tool_dir(path):
                return
            raise OutputError(
                f"output {path} is a non-empty directory that roadpred did not write; "
                "choose another output directory or pass --force to add to it (nothing in it "
                "is deleted)"
            )
        if stat.S_ISREG(mode) or stat.S_ISLNK(mode):
            raise OutputError(f"output {path} is a file, not a directory; choose another path")
    if stat.S_ISREG(mode) or stat.S_ISLNK(mode):
        if kind == "dir" and not force and path.resolve().is_file():
            raise OutputError(
                f"output {path} is a file and this command writes a directory; "
                "choose another output path or pass --force to replace it"
            )
        return
    if stat.S_ISDIR(mode):
        empty = not any(path.iterdir())
        if force or empty:
            return
        if kind == "file":
            raise OutputError(
                f"output {path} is a directory and this command writes a file; "
                "choose another output path or pass --force to replace it"
            )
        if _is_tool_dir(path):
            return
        raise OutputError(
            f"output {path} is a non-empty directory that roadpred did not write; "
            "choose another output path or pass --force to replace it"
        )
    raise OutputError(
        f"output {path} is a special file (device, FIFO or socket); refusing to replace it"
    )


def mark_dir(path: str | Path) -> Path:
    """Create the directory ``path`` (and its parents) if needed and give it the :data:`MARKER`,
    so that later runs know roadpred writes there (:func:`check_output`, ``kind="own"``)."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    marker = path / MARKER
    if not marker.is_file():
        marker.write_text('{"tool": "roadpred"}\n')
    return path


@contextlib.contextmanager
def allow_replace(*paths: str | Path | None) -> Iterator[None]:
    """Within the block, :func:`atomic_path` may replace a foreign directory at ``paths``."""
    extra = {Path(p).resolve() for p in paths if p is not None}
    token = _forced.set(_forced.get() | extra)
    try:
        yield
    finally:
        _forced.reset(token)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_stale_tmp(parent: Path, name: str, *, max_age_s: float = STALE_TMP_S) -> int:
    """Remove ``.NAME.<pid>.*.tmp`` / ``.NAME.old-<pid>`` left in ``parent`` by killed runs.

    A leftover is stale when its pid is dead (same host) or it is older than ``max_age_s``.
    Returns how many were removed.
    """
    removed = 0
    now = time.time()
    try:
        entries = list(parent.iterdir())
    except OSError:
        return 0
    for p in entries:
        n = p.name
        if not n.startswith(f".{name}."):
            continue
        rest = n[len(name) + 2 :]
        if rest.endswith(".tmp"):
            pid_s = rest.split(".", 1)[0]
        elif rest.startswith("old-"):
            pid_s = rest[4:]
        else:
            continue
        try:
            age = now - p.lstat().st_mtime
        except OSError:
            continue
        dead = pid_s.isdigit() and int(pid_s) != os.getpid() and not _pid_alive(int(pid_s))
        if dead or age > max_age_s:
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            removed += 1
    return removed


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; move it onto ``path`` only if the block succeeds.

    Works for files and for directories (whatever the block creates at the yielded path); a
    directory gets the :data:`MARKER` file so that a later write may replace it. A crash inside
    the block leaves no half-written artifact at ``path``. What is at ``path`` is checked with
    :func:`check_output` before and after the block: only a regular file (by a file), or an
    empty or roadpred-written directory (by anything) is replaced.
    """
    path = Path(path)
    check_output(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    clean_stale_tmp(path.parent, path.name)
    tmp = Path(
        tempfile.mkdtemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp", dir=path.parent)
    )
    target = tmp / path.name
    try:
        yield target
        if not target.exists():
            raise FileNotFoundError(f"nothing was written to {target}")
        check_output(path)
        new_is_dir = target.is_dir()
        if new_is_dir:
            (target / MARKER).write_text('{"tool": "roadpred"}\n')
        old_is_dir = path.is_dir() and not path.is_symlink()
        empty = old_is_dir and not any(path.iterdir())
        if (
            old_is_dir != new_is_dir
            and path.exists()
            and not empty
            and path.resolve() not in _forced.get()
        ):
            kind = "directory" if old_is_dir else "file"
            raise OutputError(
                f"output {path} is a {kind} and this command writes a "
                f"{'directory' if new_is_dir else 'file'}; choose another output path or "
                "pass --force to replace it"
            )
        if old_is_dir:
            old = path.with_name(f".{path.name}.old-{os.getpid()}")
            path.rename(old)
            target.rename(path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            if new_is_dir and path.is_symlink():
                path.unlink()
            target.replace(path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def strict_json(obj: Any) -> Any:
    """``obj`` with NaN/inf floats as ``None`` and numpy scalars/arrays as Python values."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json(v) for v in obj]
    tolist = getattr(obj, "tolist", None)  # numpy scalars and arrays
    if callable(tolist) and type(obj).__module__ == "numpy":
        return strict_json(tolist())
    return obj


def dumps(obj: Any, *, indent: int | None = 2) -> str:
    """Strict JSON text of ``obj``: NaN/inf written as ``null``, never as ``NaN``."""
    return json.dumps(
        strict_json(obj), indent=indent, sort_keys=False, default=str, allow_nan=False
    )


def write_json(path: str | Path, obj: Any) -> None:
    """Write ``obj`` as indented strict JSON (NaN/inf as ``null``), atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(dumps(obj) + "\n")


def read_json(path: str | Path) -> Any:
    return json.loads(Path(path).read_text())


@contextlib.contextmanager
def dir_lock(directory: str | Path, *, what: str = "run") -> Iterator[None]:
    """Hold an exclusive lock on ``directory`` (a ``.lock`` file, ``flock``) for the block.

    A second process that tries to lock the same directory fails at once with a one-line
    error naming the holder's pid. The kernel drops the lock when its holder dies, so a lock
    left by a killed run never blocks the next one.
    """
    import fcntl

    directory = Path(directory)
    created = not directory.exists()
    directory.mkdir(parents=True, exist_ok=True)
    lock = directory / ".lock"
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    ok = False
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            if e.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise
            holder = os.read(fd, 32).decode(errors="replace").strip() or "?"
            raise OutputError(
                f"{directory} is in use by another {what} (pid {holder}); wait for it to finish "
                "or choose another output directory"
            ) from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        yield
        ok = True
    finally:
        left = {p.name for p in directory.iterdir()}
        if not ok and created and left <= {lock.name, MARKER}:
            # failed before writing anything: leave no empty directory behind
            for name in left:
                (directory / name).unlink(missing_ok=True)
            directory.rmdir()
        os.close(fd)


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
    try:
        obj = read(path)
    except (OSError, ValueError) as e:  # truncated / not JSON
        raise error(f"{path}: corrupt ({' '.join(str(e).split())}); {rebuild}") from None
    if not isinstance(obj, dict):
        raise error(f"{path}: corrupt (not an object); {rebuild}")
    got = {k: obj.get(k) for k in want}
    if got != want:
        found = " ".join(f"{k} {v!r}" for k, v in got.items())
        wanted = " ".join(f"{k} {v!r}" for k, v in want.items())
        raise error(f"{path}: {found} is not {wanted}; {rebuild}")
    return obj
