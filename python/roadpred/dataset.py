"""Segment-sequence windows for training and evaluation (paper section IV-B).

Each matched path (``cpath``, one row of the matcher's output per matched piece) is cleaned
(consecutive duplicate segments collapsed, cut where two consecutive segments are not
successors in the network) and cut into windows of ``L_in`` input segments followed by the next
``L_out`` targets, every ``stride`` segments. Windows never cross pieces.

Splits
------
``random``
    The paper's protocol: windows shuffled (seeded) and cut 80/10/10. Overlapping windows of
    one trip then land in train and test alike, which inflates every score.
``trip``
    Trip-disjoint: all windows of one ``trip_id`` go to the same split.
``vehicle``
    Vehicle-disjoint: all windows of one ``vehicle_id`` go to the same split.

For every split the manifest records the share of validation / test windows whose whole
sequence (input + target) also occurs in the training split — the leakage the ``random``
protocol lets in — so every table can state it (``overlap_with_train_pct``; and, under
``overlap_with_train_pct_by_split``, the same figure for every split kind the input allows).

Storage (``out_dir``, format 4): ``windows.npz`` holds ``segments`` (``int32 [S]``: the cleaned
pieces' connected runs laid end to end, dense segment indices) and one array per window:
``start [N]`` (window ``i`` is ``segments[start[i] : start[i] + L_in + L_out]``), ``split [N]``
with 0/1/2 = train/val/test, ``trip [N]``, ``piece [N]``, ``vehicle [N]`` (-1 without a
``vehicle_id`` column), ``time [N]`` (seconds since 1970-01-01 UTC at the window's last input
segment, interpolated between the matched fixes' times, the matcher's ``t`` column; NaN without
one), ``fix [N, 4]`` (:data:`FIX_FIELDS`: what the real fixes at or before the window's last
input segment say, with nothing from a later fix; NaN where unknown) and ``prefix [N, 6]``
(:data:`PREFIX_FIELDS`: the piece so far, up to the window's last input segment; stored empty
without ``--prefix``); another per-window column is one more array of length ``N``. Windows
overlap by ``L - stride`` segments, so this is about ``L`` times smaller than the ``[N, L]`` matrix
(formats 1-2), which :attr:`WindowDataset.windows` materialises on demand. ``graph.npz`` (the
segment graph: successor CSR + external ids; dense index = network index = model vocabulary)
and ``manifest.json`` (config, network fingerprint, input hash, cache key, sizes, overlap
shares), written last, so a directory with a manifest is complete.
:func:`dataset_build` reuses the directory when the cache key (input file hash + config +
network fingerprint + format) is unchanged, and rebuilds an older format's directory;
:func:`dataset_load` refuses one, saying to rebuild it.

The build is streamed in chunks of pieces (segment ids to dense int32, cutting, the 64-bit
window hashes of the overlap shares), so its memory is a few bytes per segment and per window
rather than the ``[N, L]`` matrix and sets of rows.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import logging
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from roadpred._errors import DatasetError
from roadpred._io import atomic_path, mark_dir, read_json, read_versioned, write_json
from roadpred.config import check, option
from roadpred.segment_graph import SegmentGraph

#: 2: windows.npz carries ``vehicle`` and ``time`` per window (1 had neither); 3: windows as
#: ``segments`` + ``start`` instead of the ``[N, L]`` matrix; 4: ``fix`` per window
#: (:data:`FIX_FIELDS`); 5: ``prefix`` per window (:data:`PREFIX_FIELDS`). Older: refused
#: (load), rebuilt.
FORMAT_VERSION = 5
#: The columns of ``fix [N, 4]``: of the last timed fix at or before the window's last input
#: segment (``j``) and the timed fix before it in the same piece (``j - 1``), never a later one
#: (so a feature of them is known when the vehicle is on that segment; ``time`` is not: it is
#: interpolated towards the *next* fix):
#:
#: ``fix_time``  time of fix ``j`` (seconds since 1970-01-01 UTC);
#: ``fix_dt``    ``t[j] - t[j - 1]`` (s);
#: ``fix_dist``  metres along the matched path from fix ``j - 1`` to fix ``j`` (the matcher's
#:               ``offsets`` on their segments; a segment's start without that column);
#: ``fix_ahead`` metres along the path from fix ``j`` to the end of the last input segment.
#:
#: NaN where unknown: no timed fix (or no earlier one) in the piece, or, for the distances, no
#: segment lengths at build (a network without ``length_m``).
FIX_FIELDS = ("fix_time", "fix_dt", "fix_dist", "fix_ahead")


#: The segments back from the last input segment that ``prefix`` names (``pre_back16``, ...).
PREFIX_BACK = (16, 32)
#: The columns of ``prefix [N, 6]``: the window's matched piece (one trip, or the part of it
#: that the matcher matched in one go) *up to and including the window's last input segment*,
#: nothing after it (no target, no later segment, no later fix), so a live vehicle knows it:
#:
#: ``pre_first``     dense index of the piece's first segment (after duplicates are collapsed);
#: ``pre_back16``    dense index of the segment 16 before the last input one in the piece (NaN:
#:                   the piece is shorter there); ``pre_back32`` the same 32 back;
#: ``pre_segments``  segments from the piece's first to the last input one, both counted;
#: ``pre_metres``    metres along the path from the start of the piece's first segment to the
#:                   end of the last input segment (NaN: no segment lengths at build);
#: ``pre_age``       seconds from the piece's first timed fix to its last timed fix at or before
#:                   the last input segment (NaN: no timed fix there yet).
#:
#: The indices are stored as float64 (exact below 2**53) so the six share one array.
PREFIX_FIELDS = (
    "pre_first", "pre_back16", "pre_back32", "pre_segments", "pre_metres", "pre_age",
)  # fmt: skip


def unknown_fix(n: int) -> npt.NDArray[np.float64]:
    """``fix [n, 4]`` of windows built without ``--fixes``: all NaN, as a read-only broadcast view
    (no memory per window: 32 bytes a window would be 2.2 GB at T-Drive's full size)."""
    return _unknown(n, len(FIX_FIELDS))


def unknown_prefix(n: int) -> npt.NDArray[np.float64]:
    """``prefix [n, 6]`` of windows built without ``--prefix``: all NaN, a read-only view like
    :func:`unknown_fix`."""
    return _unknown(n, len(PREFIX_FIELDS))


def _unknown(n: int, width: int) -> npt.NDArray[np.float64]:
    return np.broadcast_to(np.full((1, width), np.nan, np.float64), (n, width))


SPLITS = ("train", "val", "test")
SPLIT_KINDS = ("random", "trip", "vehicle")

log = logging.getLogger(__name__)


@dataclass
class DatasetConfig:
    """How windows are cut from matched paths and split."""

    l_in: int = option(8, "input length L_in (paper: 8)")
    l_out: int = option(4, "output length L_out (paper: 4)")
    stride: int = option(1, "step between window starts, in segments")
    split: str = option("random", "random (paper, over windows) | trip | vehicle (disjoint)")
    seed: int = option(0, "seed of the split")
    train_frac: float = option(0.8, "share of windows for training")
    val_frac: float = option(0.1, "share of windows for validation")
    test_frac: float = option(0.1, "share of windows for testing")
    fixes: bool = option(
        False,
        "carry each window's real fixes (fix columns: recent speed, time since the last fix) "
        "for the successor model's speed group (more memory and a bigger windows.npz)",
    )
    prefix: bool = option(
        False,
        "carry each window's piece so far (prefix columns: its first segment, the segments 16 "
        "and 32 back, metres and seconds since its start) for the successor model's prefix group",
    )

    def validate(self) -> None:
        check(self.l_in >= 1, "l_in", self.l_in, "must be >= 1")
        check(self.l_out >= 1, "l_out", self.l_out, "must be >= 1")
        check(self.stride >= 1, "stride", self.stride, "must be >= 1")
        check(self.split in SPLIT_KINDS, "split", self.split, f"must be one of {SPLIT_KINDS}")
        for name in ("train_frac", "val_frac", "test_frac"):
            value = getattr(self, name)
            check(0.0 <= value <= 1.0, name, value, "must be in [0, 1]")
        total = self.train_frac + self.val_frac + self.test_frac
        check(abs(total - 1.0) < 1e-9, "train_frac", self.train_frac, "fractions must sum to 1")
        check(self.train_frac > 0, "train_frac", self.train_frac, "must be > 0")


@dataclass
class WindowDataset:
    """Windows, their split and the segment graph they live on.

    Attributes
    ----------
    segments
        ``int32 [S]``: dense segment indices of the connected runs, end to end.
    start
        ``int64 [N]``: window ``i`` is ``segments[start[i] : start[i] + L_in + L_out]``
        (:attr:`windows` and :meth:`rows` materialise them).
    split
        ``uint8 [N]``: 0 train, 1 val, 2 test.
    trip, piece
        ``int64 [N]``: trip number (in the order of first appearance) and piece (input row).
    vehicle
        ``int64 [N]``: vehicle number (order of first appearance), -1 when the input had none.
    time
        ``float64 [N]``: seconds since 1970-01-01 UTC at the last input segment (NaN: unknown).
    fix
        ``float64 [N, 4]``: the real fixes at or before the last input segment
        (:data:`FIX_FIELDS`; NaN: unknown).
    prefix
        ``float64 [N, 6]``: the piece up to the last input segment (:data:`PREFIX_FIELDS`; NaN:
        unknown).
    graph
        The network's segment graph (successors, external ids, fingerprint).
    manifest
        Everything recorded about the build (config, sizes, overlap shares, ...).
    """

    segments: npt.NDArray[np.int32]
    start: npt.NDArray[np.int64]
    split: npt.NDArray[np.uint8]
    trip: npt.NDArray[np.int64]
    piece: npt.NDArray[np.int64]
    graph: SegmentGraph
    config: DatasetConfig
    manifest: dict[str, Any] = field(default_factory=dict)
    vehicle: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    time: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros(0, np.float64))
    fix: npt.NDArray[np.float64] = field(
        default_factory=lambda: np.zeros((0, len(FIX_FIELDS)), np.float64)
    )
    prefix: npt.NDArray[np.float64] = field(
        default_factory=lambda: np.zeros((0, len(PREFIX_FIELDS)), np.float64)
    )

    def __post_init__(self) -> None:  # not given: unknown vehicles (-1), times, fixes, prefixes
        n = len(self.start)
        if n and not len(self.vehicle):
            self.vehicle = np.full(n, -1, np.int64)
        if n and not len(self.time):
            self.time = np.full(n, np.nan, np.float64)
        if n and not len(self.fix):
            self.fix = unknown_fix(n)
        if n and not len(self.prefix):
            self.prefix = unknown_prefix(n)

    @property
    def l_in(self) -> int:
        return self.config.l_in

    @property
    def l_out(self) -> int:
        return self.config.l_out

    @property
    def n_segments(self) -> int:
        return self.graph.n_segments

    def __len__(self) -> int:
        return len(self.start)

    def rows(self, which: Any = None) -> npt.NDArray[np.int64]:
        """``int64 [n, L_in + L_out]`` windows ``which`` (an index or mask; None = all)."""
        start = self.start if which is None else self.start[which]
        return materialise(self.segments, start, self.l_in + self.l_out)

    @property
    def windows(self) -> npt.NDArray[np.int64]:
        """``int64 [N, L_in + L_out]`` dense segment indices, materialised on each access
        (``N x L x 8`` bytes: prefer :meth:`part` or :meth:`rows` on a large dataset)."""
        return self.rows()

    def part(self, name: str) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
        """``(src [n, L_in], tgt [n, L_out])`` of split ``name`` (train / val / test)."""
        if name not in SPLITS:
            raise DatasetError(f"split = {name!r} is invalid: must be one of {SPLITS}")
        rows = self.rows(self.split == SPLITS.index(name))
        return rows[:, : self.l_in], rows[:, self.l_in :]

    def sizes(self) -> dict[str, int]:
        return {s: int((self.split == i).sum()) for i, s in enumerate(SPLITS)}


# --------------------------------------------------------------------------- reading


@dataclass
class _Pieces:
    trip: npt.NDArray[np.int64]  # trip code per piece
    vehicle: npt.NDArray[np.int64] | None  # vehicle code per piece
    offsets: npt.NDArray[np.int64]  # [P + 1] into values
    values: npt.NDArray[np.int64]  # external segment ids
    trip_ids: npt.NDArray[Any]
    times: npt.NDArray[np.float64] | None = None  # per value: time at the segment (NaN: unknown)
    fixes: Fixes | None = None  # the matched fixes (times, positions, offsets)


@dataclass
class Fixes:
    """The matched fixes of the pieces: piece ``p`` owns fixes ``offsets[p]:offsets[p + 1]``;
    fix ``j`` lies on cpath position ``pos[j]`` (``cpath_index``), ``off[j]`` metres into that
    segment (the matcher's ``offsets``; 0 without it), at time ``t[j]`` (NaN: unknown)."""

    offsets: npt.NDArray[np.int64]
    pos: npt.NDArray[np.int64]
    t: npt.NDArray[np.float64]
    off: npt.NDArray[np.float64]


def _read_cpaths(path: Path) -> _Pieces:
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not path.exists():
        raise DatasetError(f"{path}: no such file (expected the matcher's Parquet output)")
    try:
        schema = pq.read_schema(path)
    except (pa.ArrowInvalid, OSError) as e:
        raise DatasetError(f"{path}: not a readable Parquet file ({e})") from e
    missing = [c for c in ("trip_id", "cpath") if c not in schema.names]
    if missing:
        raise DatasetError(
            f"{path}: missing column(s) {missing}; expected trip_id, cpath (list of segment ids) "
            f"and optionally vehicle_id, as written by `roadpred match` (found {schema.names})"
        )
    cols = ["trip_id", "cpath"] + [c for c in OPTIONAL_COLUMNS if c in schema.names]
    return _pieces_of_table(pq.read_table(path, columns=cols), where=str(path))


#: columns of the matcher's output the windows use when present (vehicle; fix times, positions,
#: offsets along their segments)
OPTIONAL_COLUMNS = ("vehicle_id", "t", "cpath_index", "offsets")


def segment_times(
    offsets: npt.NDArray[np.int64],
    fix_offsets: npt.NDArray[np.int64],
    fix_pos: npt.NDArray[np.int64],
    fix_t: npt.NDArray[np.float64],
) -> npt.NDArray[np.float64]:
    """Time at every cpath position, interpolated linearly between the matched fixes.

    Piece ``p`` owns positions ``offsets[p]:offsets[p + 1]`` and fixes
    ``fix_offsets[p]:fix_offsets[p + 1]``; fix ``j`` lies on position ``fix_pos[j]`` (the
    matcher's ``cpath_index``) at time ``fix_t[j]``. Positions before the first / after the last
    fix of their piece take that fix's time; a piece without a timed fix gets NaN.
    """
    n = int(offsets[-1]) if len(offsets) else 0
    out = np.full(n, np.nan, np.float64)
    ok = np.isfinite(fix_t)
    n_fix = np.diff(fix_offsets)
    piece_of_fix = np.repeat(np.arange(len(n_fix)), n_fix)
    gpos = (offsets[:-1][piece_of_fix] + fix_pos).astype(np.float64)
    piece_of_fix, gpos, ft = piece_of_fix[ok], gpos[ok], fix_t[ok]
    if not len(ft):
        return out
    # one interpolation over all pieces (positions are increasing piece by piece); the clamp to
    # each piece's own first / last fix keeps a piece from reading its neighbour's times
    order = np.lexsort((gpos, piece_of_fix))
    piece_of_fix, gpos, ft = piece_of_fix[order], gpos[order], ft[order]
    first = np.searchsorted(piece_of_fix, np.arange(len(n_fix)), side="left")
    last = np.searchsorted(piece_of_fix, np.arange(len(n_fix)), side="right") - 1
    piece_of_pos = np.repeat(np.arange(len(n_fix)), np.diff(offsets))
    has = last >= first
    pos = np.arange(n, dtype=np.float64)
    top = len(gpos) - 1  # pieces without a timed fix: any index, masked by ``has`` below
    lo, hi = np.clip(first, 0, top), np.clip(last, 0, top)
    clamped = np.clip(pos, gpos[lo][piece_of_pos], gpos[hi][piece_of_pos])
    vals = np.interp(clamped, gpos, ft)
    return np.where(has[piece_of_pos], vals, np.nan)


def fix_track(
    offsets: npt.NDArray[np.int64],
    fixes: Fixes,
    values: npt.NDArray[np.integer],
    seg_len: npt.NDArray[np.float64] | None,
) -> npt.NDArray[np.float64]:
    """``float64 [S, 4]``: :data:`FIX_FIELDS` as a window ending at each cpath position sees them.

    Position ``q`` of piece ``p`` takes the last timed fix ``j`` of ``p`` with
    ``pos[j] <= q`` and the timed fix before it; a fix on a later position never contributes
    (the leak of the interpolated ``time``). ``values`` are the positions' dense segments and
    ``seg_len`` their lengths by dense index (None: the distances are NaN).
    """
    n = int(offsets[-1]) if len(offsets) else 0
    out = np.full((n, len(FIX_FIELDS)), np.nan, np.float64)
    n_fix = np.diff(fixes.offsets)
    piece_of_fix = np.repeat(np.arange(len(n_fix)), n_fix)
    ok = np.isfinite(fixes.t)
    gpos = offsets[:-1][piece_of_fix][ok] + fixes.pos[ok]
    pf, ft, fo = piece_of_fix[ok], fixes.t[ok], fixes.off[ok]
    if not len(ft) or not n:
        return out
    order = np.argsort(gpos, kind="stable")  # pieces are laid end to end: by piece, then position
    gpos, pf, ft, fo = gpos[order], pf[order], ft[order], fo[order]
    piece_of_pos = np.repeat(np.arange(len(n_fix)), np.diff(offsets))
    j = np.searchsorted(gpos, np.arange(n), side="right") - 1  # last fix at or before q
    has = j >= 0
    has[has] = pf[j[has]] == piece_of_pos[has]
    j0 = j - 1
    has0 = has & (j0 >= 0)
    has0[has0] = pf[j0[has0]] == piece_of_pos[has0]
    jj, jj0 = np.where(has, j, 0), np.where(has0, j0, 0)
    out[:, 0] = np.where(has, ft[jj], np.nan)
    out[:, 1] = np.where(has0, ft[jj] - ft[jj0], np.nan)
    if seg_len is not None:
        import pandas as pd

        lens = np.asarray(seg_len, np.float64)[np.asarray(values, np.int64)]
        # metres from the piece's start to the end of each position, summed piece by piece (the
        # same bits whichever pieces are cut together, e.g. on dask workers)
        cum_end = pd.Series(lens).groupby(piece_of_pos).cumsum().to_numpy()
        along = cum_end[gpos] - lens[gpos] + np.clip(fo, 0.0, lens[gpos])  # each fix's place
        out[:, 2] = np.where(has0, along[jj] - along[jj0], np.nan)
        out[:, 3] = np.where(has, cum_end - along[jj], np.nan)
    return out


def piece_age(
    offsets: npt.NDArray[np.int64], fixes: Fixes, values: npt.NDArray[np.integer]
) -> npt.NDArray[np.float64]:
    """``float64 [S]``: ``pre_age`` (:data:`PREFIX_FIELDS`) as a window ending at each cpath
    position sees it: the time of the last timed fix at or before the position (``fix_time`` of
    :func:`fix_track`) minus the time of the piece's first timed fix; NaN before the first."""
    n_pieces = len(offsets) - 1
    last_t = fix_track(offsets, fixes, values, None)[:, 0]
    piece_of_fix = np.repeat(np.arange(n_pieces), np.diff(fixes.offsets))
    ok = np.isfinite(fixes.t)
    pf, pos, ft = piece_of_fix[ok], fixes.pos[ok], fixes.t[ok]
    order = np.lexsort((pos, pf))  # by piece, then position: each piece's first timed fix first
    pf, ft = pf[order], ft[order]
    first = np.ones(len(pf), bool)
    first[1:] = pf[1:] != pf[:-1]
    t0 = np.full(n_pieces, np.nan, np.float64)
    t0[pf[first]] = ft[first]
    return last_t - t0[np.repeat(np.arange(n_pieces), np.diff(offsets))]


def prefix_track(
    vals: npt.NDArray[np.integer],
    piece_of: npt.NDArray[np.integer],
    pos: npt.NDArray[np.int64],
    seg_len: npt.NDArray[np.float64] | None,
    age: npt.NDArray[np.float64] | None,
) -> npt.NDArray[np.float64]:
    """``float64 [len(pos), 6]``: :data:`PREFIX_FIELDS` of windows whose last input segment is
    ``vals[pos]``, from ``vals [S]`` (dense segments, duplicates collapsed, pieces laid end to
    end), ``piece_of [S]`` (non-decreasing piece numbers), the lengths by dense index (None:
    ``pre_metres`` NaN) and ``age [S]`` (:func:`piece_age` per value; None: NaN). Only
    positions ``<= pos`` of the same piece are read."""
    import pandas as pd

    out = np.full((len(pos), len(PREFIX_FIELDS)), np.nan, np.float64)
    if not len(pos):
        return out
    vals = np.asarray(vals)
    first = np.searchsorted(piece_of, piece_of[pos], side="left")
    out[:, 0] = vals[first]
    for i, k in enumerate(PREFIX_BACK):
        back = pos - k
        ok = back >= first
        out[ok, 1 + i] = vals[back[ok]]
    out[:, 3] = pos - first + 1
    if seg_len is not None:
        lens = np.asarray(seg_len, np.float64)[vals.astype(np.int64)]
        # summed piece by piece (the same bits whichever pieces are cut together)
        out[:, 4] = pd.Series(lens).groupby(np.asarray(piece_of)).cumsum().to_numpy()[pos]
    if age is not None:
        out[:, 5] = np.asarray(age, np.float64)[pos]
    return out


def _pieces_of_table(table: Any, *, where: str = "matched") -> _Pieces:
    """The pieces of an Arrow table with ``trip_id``, ``cpath`` [, ``vehicle_id``]."""
    import pandas as pd
    import pyarrow as pa

    cp = table.column("cpath").combine_chunks()
    if not (pa.types.is_list(cp.type) or pa.types.is_large_list(cp.type)):
        raise DatasetError(f"{where}: column cpath has type {cp.type}, expected a list of integers")
    if not pa.types.is_integer(cp.type.value_type):
        raise DatasetError(
            f"{where}: column cpath holds {cp.type.value_type}, expected integer segment ids"
        )
    if cp.null_count:
        cp = cp.fill_null(pa.scalar([], type=cp.type))
    offsets = np.asarray(cp.offsets.to_numpy(), dtype=np.int64)
    flat = cp.values.slice(int(offsets[0]), int(offsets[-1] - offsets[0]))
    if flat.null_count:
        bad = int(np.nonzero(np.asarray(flat.is_null().to_numpy(zero_copy_only=False)))[0][0])
        row = int(np.searchsorted(offsets, bad + offsets[0], side="right") - 1)
        raise DatasetError(f"{where}: row {row}: cpath contains a null segment id")
    values = np.asarray(flat.to_numpy(), dtype=np.int64)
    offsets = offsets - offsets[0]
    trip_raw = table.column("trip_id").to_numpy()
    trip_codes, trip_ids = pd.factorize(trip_raw, use_na_sentinel=False)
    vehicle = None
    if "vehicle_id" in table.column_names:
        vehicle, _ = pd.factorize(table.column("vehicle_id").to_numpy(), use_na_sentinel=False)
        vehicle = np.asarray(vehicle, dtype=np.int64)
    times, fixes = None, None
    if "t" in table.column_names and "cpath_index" in table.column_names:
        ft = _flat_list(table, "t", where)
        fp = _flat_list(table, "cpath_index", where)
        if not np.array_equal(ft[0], fp[0]):
            raise DatasetError(
                f"{where}: columns t and cpath_index differ in length on some row (one entry "
                "per matched fix each); write them with `roadpred match`"
            )
        fpos = fp[1].astype(np.int64)
        n_pos = np.diff(offsets)[np.repeat(np.arange(len(offsets) - 1), np.diff(ft[0]))]
        if len(fpos) and ((fpos < 0) | (fpos >= n_pos)).any():
            bad = int(np.nonzero((fpos < 0) | (fpos >= n_pos))[0][0])
            row = int(np.searchsorted(ft[0], bad, side="right") - 1)
            raise DatasetError(
                f"{where}: row {row}: cpath_index {int(fpos[bad])} is outside its cpath of "
                f"{int(n_pos[bad])} segments; write the columns with `roadpred match`"
            )
        if "offsets" in table.column_names:
            fo = _flat_list(table, "offsets", where)
            if not np.array_equal(fo[0], ft[0]):
                raise DatasetError(
                    f"{where}: columns offsets and t differ in length on some row (one entry "
                    "per matched fix each); write them with `roadpred match`"
                )
            foff = np.nan_to_num(fo[1].astype(np.float64), nan=0.0)
        else:
            foff = np.zeros(len(fpos), np.float64)
        ftime = ft[1].astype(np.float64)
        times = segment_times(offsets, ft[0], fpos, ftime)
        fixes = Fixes(ft[0], fpos, ftime, foff)
    return _Pieces(
        np.asarray(trip_codes, dtype=np.int64),
        vehicle,
        offsets,
        values,
        np.asarray(trip_ids),
        times,
        fixes,
    )


def _flat_list(table: Any, name: str, where: str) -> tuple[npt.NDArray[np.int64], Any]:
    """``(offsets [R + 1], values)`` of list column ``name`` (nulls: empty lists / NaN)."""
    import pyarrow as pa

    col = table.column(name).combine_chunks()
    if not (pa.types.is_list(col.type) or pa.types.is_large_list(col.type)):
        raise DatasetError(f"{where}: column {name} has type {col.type}, expected a list")
    if col.null_count:
        col = col.fill_null(pa.scalar([], type=col.type))
    off = np.asarray(col.offsets.to_numpy(), dtype=np.int64)
    vals = col.values.slice(int(off[0]), int(off[-1] - off[0]))
    arr = np.asarray(vals.to_numpy(zero_copy_only=False), dtype=np.float64)
    return off - off[0], arr


# --------------------------------------------------------------------------- windows


#: Segments per chunk of the streamed build (cutting, id lookup, hashing): bounds its
#: temporary arrays to some tens of MB whatever the input size.
CHUNK_SEGMENTS = 1 << 22


def materialise(
    segments: npt.NDArray[np.integer], start: npt.NDArray[np.integer], length: int
) -> npt.NDArray[np.int64]:
    """``int64 [len(start), length]``: the windows ``segments[start[i] : start[i] + length]``."""
    start = np.asarray(start, dtype=np.int64)
    if len(start) == 0:
        return np.zeros((0, length), dtype=np.int64)
    return segments[start[:, None] + np.arange(length)[None, :]].astype(np.int64)


@dataclass
class Runs:
    """Windows as :func:`cut_runs` cuts them: ``segments [S]`` and, per window, ``start`` into
    it and the ``piece`` it came from; ``stats`` counts what cleaning did."""

    segments: npt.NDArray[np.int32]
    start: npt.NDArray[np.int64]
    piece: npt.NDArray[np.int64]
    stats: dict[str, int]
    #: per window: the time at its last input segment (NaN: unknown)
    time: npt.NDArray[np.float64]
    #: per window: :data:`FIX_FIELDS` (``[N, 4]``, NaN: unknown); None: built without the fixes
    fix: npt.NDArray[np.float64] | None
    #: per window: :data:`PREFIX_FIELDS` (``[N, 6]``); None: built without the prefix
    prefix: npt.NDArray[np.float64] | None = None

    @staticmethod
    def concat(parts: list[Runs], piece_offsets: list[int]) -> Runs:
        """Runs of consecutive chunks of pieces, chunk ``i`` starting at piece
        ``piece_offsets[i]`` (counts add up: no run crosses a piece)."""
        seg_off = np.cumsum([0] + [len(p.segments) for p in parts])
        stats: dict[str, int] = {}
        for p in parts:
            for k, v in p.stats.items():
                stats[k] = stats.get(k, 0) + v
        return Runs(
            np.concatenate([p.segments for p in parts]).astype(np.int32, copy=False)
            if parts
            else np.zeros(0, np.int32),
            np.concatenate([p.start + o for p, o in zip(parts, seg_off, strict=False)])
            if parts
            else np.zeros(0, np.int64),
            np.concatenate([p.piece + o for p, o in zip(parts, piece_offsets, strict=True)])
            if parts
            else np.zeros(0, np.int64),
            stats,
            np.concatenate([p.time for p in parts]) if parts else np.zeros(0, np.float64),
            None
            if not parts or any(p.fix is None for p in parts)
            else np.concatenate([p.fix for p in parts if p.fix is not None]),
            None
            if not parts or any(p.prefix is None for p in parts)
            else np.concatenate([p.prefix for p in parts if p.prefix is not None]),
        )


def cut_runs(
    values: npt.NDArray[np.integer],
    offsets: npt.NDArray[np.integer],
    graph: SegmentGraph,
    *,
    l_in: int,
    l_out: int,
    stride: int = 1,
    times: npt.NDArray[np.float64] | None = None,
    fix: npt.NDArray[np.float64] | None = None,
    prefix: bool = False,
    seg_len: npt.NDArray[np.float64] | None = None,
    age: npt.NDArray[np.float64] | None = None,
) -> Runs:
    """The windows of :func:`cut_windows`, as connected runs plus window starts (not copied).

    ``times`` / ``fix`` / ``age``: per value (:func:`segment_times`, :func:`fix_track`,
    :func:`piece_age`); with ``prefix`` the windows get :data:`PREFIX_FIELDS`
    (:func:`prefix_track`; ``seg_len`` by dense index for ``pre_metres``).
    Cut in chunks of whole pieces (:data:`CHUNK_SEGMENTS`), so the temporary arrays stay small.
    """
    offsets = np.asarray(offsets).astype(np.int64, copy=False)
    n_pieces = len(offsets) - 1
    bounds = [0]
    while bounds[-1] < n_pieces:
        a = bounds[-1]
        b = int(np.searchsorted(offsets, offsets[a] + CHUNK_SEGMENTS, side="right")) - 1
        bounds.append(min(max(b, a + 1), n_pieces))
    parts = [
        _cut_chunk(
            values[offsets[a] : offsets[b]],
            offsets[a : b + 1] - offsets[a],
            graph,
            l_in=l_in,
            length=l_in + l_out,
            stride=stride,
            times=None if times is None else times[offsets[a] : offsets[b]],
            fix=None if fix is None else fix[offsets[a] : offsets[b]],
            prefix=prefix,
            seg_len=seg_len,
            age=None if age is None else age[offsets[a] : offsets[b]],
        )
        for a, b in itertools.pairwise(bounds)
    ]
    if not parts:
        parts = [
            _cut_chunk(
                np.zeros(0, np.int32), np.zeros(1, np.int64), graph, l_in, l_in + l_out, stride
            )
        ]
        bounds = [0, 0]
    return Runs.concat(parts, bounds[:-1])


def _cut_chunk(
    values: npt.NDArray[np.integer],
    offsets: npt.NDArray[np.int64],
    graph: SegmentGraph,
    l_in: int,
    length: int,
    stride: int,
    times: npt.NDArray[np.float64] | None = None,
    fix: npt.NDArray[np.float64] | None = None,
    prefix: bool = False,
    seg_len: npt.NDArray[np.float64] | None = None,
    age: npt.NDArray[np.float64] | None = None,
) -> Runs:
    values32: npt.NDArray[np.int32] = np.asarray(values).astype(np.int32, copy=False)
    values = values32
    n_pieces = len(offsets) - 1
    piece_of = np.repeat(np.arange(n_pieces, dtype=np.int32), np.diff(offsets))
    same_piece = np.zeros(len(values), dtype=bool)
    same_piece[1:] = piece_of[1:] == piece_of[:-1]
    dup = same_piece.copy()
    dup[1:] &= values[1:] == values[:-1]
    keep = ~dup
    vals, piece_of, same_piece = values[keep], piece_of[keep], same_piece[keep]
    same_piece[1:] = piece_of[1:] == piece_of[:-1]
    if len(vals):
        same_piece[0] = False
    linked = np.zeros(len(vals), dtype=bool)
    if len(vals) > 1:
        linked[1:] = graph.is_successor(vals[:-1], vals[1:])
    breaks = same_piece & ~linked
    run_start = ~same_piece | breaks  # a new connected run starts here
    starts = np.nonzero(run_start)[0]
    run_len = np.diff(np.append(starts, len(vals)))
    n_win = np.where(run_len >= length, (run_len - length) // stride + 1, 0)
    total = int(n_win.sum())
    first = np.repeat(starts, n_win)
    k = np.arange(total) - np.repeat(np.cumsum(n_win) - n_win, n_win)
    win_start = (first + k * stride).astype(np.int64)
    stats = {
        "n_pieces": n_pieces,
        "n_segments_in": len(values),
        "n_duplicates_collapsed": int(dup.sum()),
        "n_connectivity_cuts": int(breaks.sum()),
        "n_runs": len(starts),
        "n_runs_too_short": int((run_len < length).sum()),
        "n_windows": total,
    }
    if times is None:
        time = np.full(total, np.nan, np.float64)
    else:
        # the first of a run of duplicates is kept: its time is when the path entered the segment
        time = np.asarray(times, np.float64)[keep][win_start + l_in - 1]
    # the fixes on the last input segment's collapsed duplicates lie on that segment too:
    # each kept value looks from the last position of its run of duplicates
    kept = np.flatnonzero(keep)
    last_pos = np.append(kept[1:] - 1, len(keep) - 1)
    wfix = None
    if fix is not None:
        wfix = np.asarray(fix, np.float64)[last_pos[win_start + l_in - 1]]
    wpre = None
    if prefix:
        age_kept = None if age is None or not len(vals) else np.asarray(age, np.float64)[last_pos]
        wpre = prefix_track(vals, piece_of, win_start + l_in - 1, seg_len, age_kept)
    return Runs(vals, win_start, piece_of[win_start].astype(np.int64), stats, time, wfix, wpre)


def cut_windows(
    values: npt.NDArray[np.int64],
    offsets: npt.NDArray[np.int64],
    graph: SegmentGraph,
    *,
    l_in: int,
    l_out: int,
    stride: int = 1,
    times: npt.NDArray[np.float64] | None = None,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], dict[str, int], npt.NDArray[np.float64]]:
    """Windows of ``l_in + l_out`` dense segments from pieces ``values[offsets[p]:offsets[p+1]]``.

    Consecutive duplicates are collapsed and a piece is cut where two consecutive segments are
    not successors, so every window is a connected path.

    Returns
    -------
    windows, piece, stats, time
        ``[N, L]`` windows, the piece each came from, counts (collapsed duplicates,
        connectivity cuts, pieces too short for one window) and each window's time at its last
        input segment (``float64 [N]``, from ``times``, one per value as
        :func:`segment_times` gives them; NaN without ``times``).
    """
    r = cut_runs(values, offsets, graph, l_in=l_in, l_out=l_out, stride=stride, times=times)
    return materialise(r.segments, r.start, l_in + l_out), r.piece, r.stats, r.time


def split_windows(
    n: int, *, groups: npt.NDArray[np.int64] | None, config: DatasetConfig
) -> npt.NDArray[np.uint8]:
    """Split codes ``[n]`` (0/1/2): over windows when ``groups`` is None, else group-disjoint.

    Groups (trips or vehicles) are shuffled and laid end to end by window count; a group goes to
    the split its middle window falls into (so splits of few large groups stay near the
    fractions and none is starved by a greedy fill).
    """
    rng = np.random.default_rng(config.seed)
    out = np.empty(n, dtype=np.uint8)
    if groups is None:
        perm = rng.permutation(n)
        n_train = round(config.train_frac * n)
        n_val = round(config.val_frac * n)
        out[perm[:n_train]] = 0
        out[perm[n_train : n_train + n_val]] = 1
        out[perm[n_train + n_val :]] = 2
        return out
    groups = np.asarray(groups)
    dense = bool(len(groups)) and groups.min() >= 0 and groups.max() < 4 * len(groups) + 1024
    if dense:
        # Group codes (0..G-1, as built here): np.unique's sorted groups, counts and inverse
        # from a bincount, without sorting N values.
        all_counts = np.bincount(groups)
        uniq = np.nonzero(all_counts)[0]
        counts = all_counts[uniq]
    else:
        uniq, inverse, counts = np.unique(groups, return_inverse=True, return_counts=True)
    order = rng.permutation(len(uniq))
    middle = np.cumsum(counts[order]) - counts[order] / 2.0
    code = np.where(
        middle < config.train_frac * n,
        0,
        np.where(middle < (config.train_frac + config.val_frac) * n, 1, 2),
    ).astype(np.uint8)
    group_code = np.empty(len(uniq), dtype=np.uint8)
    group_code[order] = code
    if dense:
        lut = np.zeros(len(all_counts), dtype=np.uint8)
        lut[uniq] = group_code
        return lut[groups]
    return group_code[inverse]


def row_keys(rows: npt.NDArray[np.integer]) -> npt.NDArray[np.void]:
    """One hashable, exactly comparable key per row of a 2-d integer array (bytes of the row)."""
    r = np.ascontiguousarray(np.asarray(rows).astype(np.int64))
    return r.view(np.dtype((np.void, r.dtype.itemsize * r.shape[1]))).ravel()


def rows_in(
    rows: npt.NDArray[np.integer], reference: npt.NDArray[np.integer]
) -> npt.NDArray[np.bool_]:
    """``[N]`` bool: whether each row of ``rows`` occurs (exactly) as a row of ``reference``."""
    if len(rows) == 0:
        return np.zeros(0, bool)
    ref = set(row_keys(reference).tolist()) if len(reference) else set()
    return np.fromiter((k in ref for k in row_keys(rows).tolist()), bool, len(rows))


def window_hashes(
    segments: npt.NDArray[np.integer], start: npt.NDArray[np.integer], length: int
) -> npt.NDArray[np.uint64]:
    """``uint64 [N]``: a 64-bit hash of each window's segment sequence, computed in chunks.

    pandas' row hash (SipHash-style mixing of each value, combined across columns in order), so
    equal windows hash equal and different ones collide with probability ~2^-64 per pair (for
    the 73 M windows of a T-Drive-sized input: ~1e-4 that any pair of them does).
    """
    import pandas as pd

    out = np.empty(len(start), dtype=np.uint64)
    step = max(1, CHUNK_SEGMENTS // length)
    for a in range(0, len(start), step):
        rows = materialise(segments, start[a : a + step], length)
        out[a : a + step] = pd.util.hash_pandas_object(pd.DataFrame(rows), index=False).to_numpy()
    return out


def overlap_of_hashes(
    keys: npt.NDArray[np.uint64], split: npt.NDArray[np.uint8]
) -> dict[str, float]:
    """:func:`overlap_share` from the windows' :func:`window_hashes`."""
    train = np.unique(keys[split == 0])
    out = {}
    for code, name in ((1, "val"), (2, "test")):
        part = keys[split == code]
        if len(part) == 0:
            out[name] = float("nan")
            continue
        if len(train) == 0:
            out[name] = 0.0
            continue
        pos = np.minimum(np.searchsorted(train, part), len(train) - 1)
        out[name] = 100.0 * int((train[pos] == part).sum()) / len(part)
    return out


def overlap_share(windows: npt.NDArray[np.int64], split: npt.NDArray[np.uint8]) -> dict[str, float]:
    """Share (in %) of val / test windows whose whole sequence also occurs in the training split."""
    windows = np.asarray(windows)
    length = windows.shape[1]
    keys = window_hashes(windows.ravel(), np.arange(len(windows)) * length, length)
    return overlap_of_hashes(keys, split)


# --------------------------------------------------------------------------- build / load


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _cache_key(input_sha: str, config: DatasetConfig, fingerprint: str, lengths: bool) -> str:
    blob = json.dumps(
        {
            "format": FORMAT_VERSION,
            "input": input_sha,
            "config": dataclasses.asdict(config),
            "fp": fingerprint,
            "lengths": lengths,  # the fixes' distances are known (a network with length_m)
        },
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()


def _as_graph(network: Any) -> SegmentGraph:
    if isinstance(network, SegmentGraph):
        return network
    for attr in ("succ_offsets", "succ", "edge_id", "fingerprint"):
        if not hasattr(network, attr):
            raise DatasetError(f"network object {type(network).__name__} has no {attr!r}")
    return SegmentGraph.from_network(network)


def load_network_graph(path: str | Path) -> SegmentGraph:
    """The segment graph of a saved network directory (``roadpred network build -o DIR``).

    A dataset directory (holding ``graph.npz`` and ``manifest.json``) works too, so a second
    dataset can be cut over the same network without the network files.
    """
    path = Path(path)
    if (path / "graph.npz").exists() and (path / "manifest.json").exists():
        return dataset_load(path).graph
    from roadpred.network import network_load

    return SegmentGraph.from_network(network_load(path))


def load_build_network(path: str | Path) -> Any:
    """What :func:`dataset_build` is given for directory ``path``: a network directory's
    RoadNetwork (its segment lengths give the windows' fix distances), or the graph of a
    dataset directory (:func:`load_network_graph`; the distances are then NaN)."""
    path = Path(path)
    if (path / "graph.npz").exists() and (path / "manifest.json").exists():
        return dataset_load(path).graph
    from roadpred.network import network_load

    return network_load(path)


def _dense_ids(graph: SegmentGraph, values: npt.NDArray[np.int64]) -> npt.NDArray[np.int32]:
    """Dense ``int32`` indices of external segment ids (``-1`` when unknown), in chunks."""
    out = np.empty(len(values), dtype=np.int32)
    for a in range(0, len(values), CHUNK_SEGMENTS):
        out[a : a + CHUNK_SEGMENTS] = graph.index_of(values[a : a + CHUNK_SEGMENTS])
    return out


def segment_lengths(network: Any) -> npt.NDArray[np.float64] | None:
    """Metres per dense segment of a network with ``length_m`` (a RoadNetwork); None for a bare
    :class:`SegmentGraph` (the fixes' distances of the windows are then unknown)."""
    lengths = getattr(network, "length_m", None)
    return None if lengths is None else np.asarray(lengths, np.float64)


def _windows_of(
    matched: Path,
    graph: SegmentGraph,
    config: DatasetConfig,
    seg_len: npt.NDArray[np.float64] | None = None,
) -> tuple[Runs, npt.NDArray[np.int64], npt.NDArray[np.int64] | None, int]:
    """(runs, trip, vehicle, n_trips) of the matched pieces in ``matched``."""
    pieces = _read_cpaths(matched)
    dense = _dense_ids(graph, pieces.values)
    if (dense < 0).any():
        bad = int(np.nonzero(dense < 0)[0][0])
        row = int(np.searchsorted(pieces.offsets, bad, side="right") - 1)
        n_bad = int((dense < 0).sum())
        raise DatasetError(
            f"{matched}: row {row} (trip_id {pieces.trip_ids[pieces.trip[row]]!r}): segment id "
            f"{int(pieces.values[bad])} is not in the network ({n_bad} unknown ids in all); "
            "build the dataset with the network the paths were matched on"
        )
    trip_of, vehicle_of, n_trips = pieces.trip, pieces.vehicle, len(pieces.trip_ids)
    pieces.values = np.zeros(0, np.int64)  # the int64 ids: only the dense int32 copy is needed
    runs = runs_of_pieces(pieces, dense, graph, config, seg_len)
    vehicle = None if vehicle_of is None else vehicle_of[runs.piece]
    return runs, trip_of[runs.piece], vehicle, n_trips


def runs_of_pieces(
    pieces: _Pieces,
    dense: npt.NDArray[np.int32],
    graph: SegmentGraph,
    config: DatasetConfig,
    seg_len: npt.NDArray[np.float64] | None,
) -> Runs:
    """:func:`cut_runs` of the read pieces (``dense``: their segments' dense indices) with the
    per-window columns that ``config`` asks for (times; ``fixes``, ``prefix``)."""
    fixes = pieces.fixes
    return cut_runs(
        dense,
        pieces.offsets,
        graph,
        l_in=config.l_in,
        l_out=config.l_out,
        stride=config.stride,
        times=pieces.times,
        fix=fix_track(pieces.offsets, fixes, dense, seg_len)
        if config.fixes and fixes is not None
        else None,
        prefix=config.prefix,
        seg_len=seg_len,
        age=piece_age(pieces.offsets, fixes, dense)
        if config.prefix and fixes is not None
        else None,
    )


def dataset_build(
    matched: str | Path,
    network: Any,
    *,
    out_dir: str | Path,
    config: DatasetConfig | None = None,
    force: bool = False,
    client: Any = None,
) -> WindowDataset:
    """Cut and split windows from the matcher's output ``matched`` and store them in ``out_dir``.

    Parameters
    ----------
    matched
        Parquet with ``trip_id``, ``cpath`` (list of external segment ids) and optionally
        ``vehicle_id``; one row per matched piece.
    network
        A :class:`roadpred.network.RoadNetwork` (or a :class:`SegmentGraph`) the paths were
        matched on; with a bare graph (no ``length_m``) the windows' ``fix_dist`` and
        ``fix_ahead`` are NaN.
    out_dir
        Output directory; reused as a cache when its key matches (unless ``force``).
    config
        Window and split options (defaults: the paper's 8 -> 4, random 80/10/10).
    client
        A :class:`distributed.Client`: windows are cut on its workers
        (:func:`roadpred.distributed.windows_dask`), with the same result.
    """
    config = config or DatasetConfig()
    config.validate()
    matched, out_dir = Path(matched), Path(out_dir)
    graph = _as_graph(network)
    seg_len = segment_lengths(network)
    if seg_len is not None and len(seg_len) != graph.n_segments:
        raise DatasetError(
            f"network length_m has {len(seg_len)} entries for {graph.n_segments} segments"
        )
    if not matched.exists():
        raise DatasetError(f"{matched}: no such file (expected the matcher's Parquet output)")
    input_sha = _file_sha256(matched)
    key = _cache_key(input_sha, config, graph.fingerprint, seg_len is not None)
    manifest_path = out_dir / "manifest.json"
    if not force and manifest_path.exists():
        try:
            old = read_json(manifest_path)
        except (OSError, ValueError):
            old = {}
        if old.get("key") == key:
            try:
                return dataset_load(out_dir)
            except DatasetError as e:  # a damaged cache is rebuilt, as the UBODT cache is
                log.warning("%s; rebuilding it", e)

    t0 = time.perf_counter()
    if client is None:
        runs, trip, vehicle, n_trips = _windows_of(matched, graph, config, seg_len)
    else:
        from roadpred.distributed import windows_dask

        runs, trip, vehicle, n_trips = windows_dask(client, matched, graph, config, seg_len)
    stats, n = runs.stats, len(runs.start)
    if n == 0 and stats["n_runs"] == 0:
        raise DatasetError(
            f"{matched}: no matched path in it (no segment in {n_trips} trip(s)): the matcher "
            "matched no fix; see the skipped counts `roadpred match` printed"
        )
    if n == 0:
        raise DatasetError(
            f"{matched}: no window of {config.l_in}+{config.l_out} connected segments "
            f"({stats['n_runs']} connected runs, all shorter); lower --l-in / --l-out"
        )
    if config.split == "random":
        groups = None
    elif config.split == "trip":
        groups = trip
    else:
        if vehicle is None:
            raise DatasetError(
                f"{matched}: split = 'vehicle' needs a vehicle_id column; use --split trip"
            )
        groups = vehicle
    split = split_windows(n, groups=groups, config=config)
    keys = window_hashes(runs.segments, runs.start, config.l_in + config.l_out)
    overlap = overlap_of_hashes(keys, split)
    # the same leakage figure under every split kind this input allows, for the report
    overlap_by_kind = {}
    for kind in SPLIT_KINDS:
        if kind == config.split:
            overlap_by_kind[kind] = overlap
        elif kind == "random" or kind == "trip" or vehicle is not None:
            g = None if kind == "random" else trip
            if kind == "vehicle" and vehicle is not None:
                g = vehicle
            alt = split_windows(n, groups=g, config=dataclasses.replace(config, split=kind))
            overlap_by_kind[kind] = overlap_of_hashes(keys, alt)
            del alt
    del keys
    sizes = {s: int((split == i).sum()) for i, s in enumerate(SPLITS)}
    vehicle_col = np.full(n, -1, np.int64) if vehicle is None else vehicle

    mark_dir(out_dir)
    # the manifest marks a complete directory: drop a stale one before replacing the arrays
    manifest_path.unlink(missing_ok=True)
    with atomic_path(out_dir / "windows.npz") as tmp, tmp.open("wb") as f:
        np.savez_compressed(
            f,
            segments=runs.segments,
            start=runs.start,
            split=split,
            trip=_compact(trip),
            piece=_compact(runs.piece),
            vehicle=_compact(vehicle_col),
            time=runs.time,
            fix=np.zeros((0, len(FIX_FIELDS))) if runs.fix is None else runs.fix,
            prefix=np.zeros((0, len(PREFIX_FIELDS))) if runs.prefix is None else runs.prefix,
        )
    with atomic_path(out_dir / "graph.npz") as tmp, tmp.open("wb") as f:
        np.savez_compressed(
            f, succ_offsets=graph.succ_offsets, succ=graph.succ, edge_id=graph.edge_id
        )
    manifest = {
        "format": FORMAT_VERSION,
        "key": key,
        "config": dataclasses.asdict(config),
        "network_fingerprint": graph.fingerprint,
        "n_segments": graph.n_segments,
        "input": str(matched.resolve()),
        "input_sha256": input_sha,
        "n_trips": n_trips,
        "sizes": sizes,
        "overlap_with_train_pct": overlap,
        "overlap_with_train_pct_by_split": overlap_by_kind,
        "stats": stats,
        "windows_with_vehicle": int((vehicle_col >= 0).sum()),
        "windows_with_time": int(np.isfinite(runs.time).sum()),
        # a recent speed from real fixes (fix_dt > 0 and fix_dist known)
        "windows_with_fix_speed": 0
        if runs.fix is None
        else int((np.isfinite(runs.fix[:, 2]) & (np.nan_to_num(runs.fix[:, 1]) > 0)).sum()),
        # the piece so far (the prefix group): known at all / 32 segments back / its age
        "windows_with_prefix": 0 if runs.prefix is None else n,
        "windows_with_prefix_back32": 0
        if runs.prefix is None
        else int(np.isfinite(runs.prefix[:, 2]).sum()),
        "windows_with_prefix_age": 0
        if runs.prefix is None
        else int(np.isfinite(runs.prefix[:, 5]).sum()),
        "build_seconds": round(time.perf_counter() - t0, 3),
    }
    write_json(manifest_path, manifest)
    return WindowDataset(
        runs.segments,
        runs.start,
        split,
        trip,
        runs.piece,
        graph,
        config,
        manifest,
        vehicle_col,
        runs.time,
        unknown_fix(n) if runs.fix is None else runs.fix,
        unknown_prefix(n) if runs.prefix is None else runs.prefix,
    )


def _compact(a: npt.NDArray[np.int64]) -> npt.NDArray[np.signedinteger[Any]]:
    """``a`` as int32 when its values fit (stored so; read back as int64)."""
    if len(a) == 0 or (a.min() >= np.iinfo(np.int32).min and a.max() <= np.iinfo(np.int32).max):
        return a.astype(np.int32)
    return a


def dataset_load(path: str | Path) -> WindowDataset:
    """Load a dataset directory written by :func:`dataset_build`."""
    path = Path(path)
    manifest = read_versioned(
        path / "manifest.json",
        want={"format": FORMAT_VERSION},
        error=DatasetError,
        missing=f"{path}: not a dataset directory (no manifest.json); build one with "
        "`roadpred dataset build`",
        rebuild="rebuild it with `roadpred dataset build`",
    )
    try:
        config = DatasetConfig(**manifest["config"])
        with (path / "graph.npz").open("rb") as fh, np.load(fh) as g:
            graph = SegmentGraph(
                g["succ_offsets"].astype(np.int64),
                g["succ"].astype(np.int64),
                g["edge_id"].astype(np.int64),
                manifest["network_fingerprint"],
            )
        with (path / "windows.npz").open("rb") as fh, np.load(fh) as w:
            segments = w["segments"].astype(np.int32, copy=False)
            start = w["start"].astype(np.int64, copy=False)
            split = w["split"].astype(np.uint8, copy=False)
            trip = w["trip"].astype(np.int64)
            piece = w["piece"].astype(np.int64)
            vehicle = w["vehicle"].astype(np.int64)
            wtime = w["time"].astype(np.float64, copy=False)
            wfix = w["fix"].astype(np.float64, copy=False)
            wpre = w["prefix"].astype(np.float64, copy=False)
        n, length = len(start), config.l_in + config.l_out
        if wfix.shape == (0, len(FIX_FIELDS)):  # built without --fixes (stored empty)
            wfix = unknown_fix(n)
        if wpre.shape == (0, len(PREFIX_FIELDS)):  # built without --prefix (stored empty)
            wpre = unknown_prefix(n)
        if not (
            len(split) == len(trip) == len(piece) == len(vehicle) == len(wtime) == len(wfix) == n
        ):
            raise ValueError(f"per-window arrays of different lengths (start has {n})")
        if wfix.shape != (n, len(FIX_FIELDS)):
            raise ValueError(f"fix has shape {wfix.shape}, expected ({n}, {len(FIX_FIELDS)})")
        if wpre.shape != (n, len(PREFIX_FIELDS)):
            raise ValueError(f"prefix has shape {wpre.shape}, expected ({n}, {len(PREFIX_FIELDS)})")
        if n and (start.min() < 0 or start.max() + length > len(segments)):
            raise ValueError(f"window starts outside the {len(segments)} segments")
    except (OSError, ValueError, EOFError, KeyError, TypeError, zipfile.BadZipFile) as e:
        raise DatasetError(
            f"{path}: the dataset files are damaged ({type(e).__name__}: {e}); rebuild with "
            "`roadpred dataset build ... --force`"
        ) from None
    return WindowDataset(
        segments, start, split, trip, piece, graph, config, manifest, vehicle, wtime, wfix, wpre
    )
