"""Every ``roadpred`` command in README.md and docs/*.md names a real command and real options.

The commands are read from the fenced shell blocks and from inline code spans; each is resolved
against the CLI itself (the click command typer builds), so a renamed option or command fails here
instead of in a new user's shell.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path
from typing import Any

import pytest
import typer

from roadpred.cli import app

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.M | re.S)
INLINE = re.compile(r"`((?:\.venv/bin/)?roadpred [a-z-][^`]*)`")


def _commands(text: str) -> list[str]:
    """The ``roadpred`` command lines of a Markdown text (continuations joined, comments cut)."""
    found: list[str] = []
    for lang, body in FENCE.findall(text):
        if lang not in ("bash", "sh", "shell", "console", ""):
            continue
        for line in body.replace("\\\n", " ").splitlines():
            line = line.split(" #", 1)[0].strip().removeprefix("$ ")
            line = re.sub(r"^(time\s+|nohup\s+)", "", line)
            if re.match(r"^(\.venv/bin/)?roadpred\s", line):
                found.append(line)
    found += INLINE.findall(FENCE.sub("", text))
    return found


def _documented() -> list[tuple[str, str]]:
    return [
        (f"{path.relative_to(ROOT)}: {cmd}", cmd)
        for path in DOCS
        for cmd in _commands(path.read_text(encoding="utf-8"))
    ]


def _is_group(cmd: Any) -> bool:
    return hasattr(cmd, "commands")


def _resolve(words: list[str]) -> tuple[Any, list[str], list[str]]:
    """Walk the command groups; return the leaf command, its path and the remaining words."""
    cmd: Any = typer.main.get_command(app)
    path: list[str] = []
    rest = list(words)
    while _is_group(cmd) and rest and not rest[0].startswith("-"):
        sub = cmd.commands.get(rest[0])
        if sub is None:
            raise AssertionError(f"no command `roadpred {' '.join([*path, rest[0]])}`")
        path.append(rest.pop(0))
        cmd = sub
    return cmd, path, rest


def _option_names(cmd: Any) -> set[str]:
    names = {"--help"}
    for p in cmd.params:
        if getattr(p, "param_type_name", "") == "option":
            names.update(p.opts)
            names.update(p.secondary_opts)
    return names


def test_docs_have_commands() -> None:
    assert len(_documented()) >= 30


@pytest.mark.parametrize(("where", "line"), _documented(), ids=lambda x: x[:90])
def test_documented_command_exists(where: str, line: str) -> None:
    words = shlex.split(line.replace("[", " ").replace("]", " ").replace("|", " "))
    words = words[1:]  # "roadpred"
    cmd, path, rest = _resolve(words)
    assert not _is_group(cmd) or "--help" in rest, f"{where}: incomplete command"
    known = _option_names(cmd)
    for w in rest:
        if w.startswith("-") and not re.fullmatch(r"-?\d[\d.e-]*", w):
            name = w.split("=", 1)[0]
            assert name in known, (
                f"{where}: `roadpred {' '.join(path)}` has no option {name}; it has {sorted(known)}"
            )
