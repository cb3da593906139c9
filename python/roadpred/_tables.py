"""Small helpers for reading tables whose layout is not fixed: column sniffing and CSV
separator sniffing (shared by the network, trips and GPS readers)."""

from __future__ import annotations

import csv
import gzip
from collections.abc import Iterable, Sequence
from pathlib import Path

__all__ = ["find_column", "sniff_separator"]


def find_column(columns: Iterable[object], names: Sequence[str]) -> str | None:
    """The first of ``names`` (lower case, in order of preference) that is a column, matched
    case-insensitively; returns the column as spelled in ``columns``, or None."""
    lower = {str(c).lower(): str(c) for c in columns}
    for n in names:
        if n in lower:
            return lower[n]
    return None


def sniff_separator(path: str | Path) -> str:
    """The field separator of a delimited text file (``.gz`` too), guessed from its first line
    among ``,``, ``;``, tab and ``|``; ``,`` when the line has none of them."""
    path = Path(path)
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt", encoding="utf-8", errors="replace") as f:
        head = f.readline()
    try:
        return csv.Sniffer().sniff(head, delimiters=",;\t|").delimiter
    except csv.Error:
        return ","
