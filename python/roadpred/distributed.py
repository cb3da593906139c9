"""Run the data stages on a Dask cluster: matching, cleaning, import and window cutting.

Dask schedules everything (no scheduler of our own); this module only says how the work is
cut and how the pieces are put back together, so that each stage's output is the one the
single-process code writes:

- :func:`dask_client` connects to ``local:N`` (a :class:`distributed.LocalCluster` of ``N``
  worker processes on this machine) or to a running scheduler (``tcp://HOST:8786``).
- :func:`trip_partitions` reads a trips Parquet with :mod:`dask.dataframe` and sorts it by
  ``(trip_id, input row)`` into range partitions, so every trip is whole in one partition and
  keeps its input order (a shuffle that spills to disk: inputs larger than memory work).
- :func:`match_dask` matches the partitions on the workers; each worker loads the network and
  its UBODT once (:class:`MatcherPlugin`, keyed by the network fingerprint and ``delta_m``).
- :func:`clean_dask` cleans the partitions and renumbers the trips densely in partition order.
- :func:`import_dask` reads groups of files of a folder on the workers.
- :func:`windows_dask` cuts windows of the matched pieces on the workers
  (:func:`roadpred.dataset.dataset_build` with ``client=``).

The client streams results into one output file in partition order, fetching each partition
when its turn comes, so it holds one partition's result at a time.

Paths (input, network directory) must be readable by the workers: on several machines that
means a shared file system. Outputs are written by the client.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import re
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
from distributed import WorkerPlugin

from roadpred._errors import ConfigError, DatasetError, GPSError, MatchError, RoadpredError
from roadpred._io import atomic_path, write_json
from roadpred.trips import report_path

if TYPE_CHECKING:
    import dask.dataframe as dd
    import pandas as pd
    import pyarrow as pa
    from distributed import Client, Worker

    from roadpred.cleaning import CleanConfig, CleanReport
    from roadpred.dataset import DatasetConfig, Runs
    from roadpred.matching import MatchConfig
    from roadpred.readers import ImportConfig, ImportReport
    from roadpred.segment_graph import SegmentGraph

__all__ = [
    "MatcherPlugin",
    "clean_dask",
    "dask_client",
    "import_dask",
    "match_dask",
    "trip_partitions",
    "windows_dask",
]

#: Rows per partition of the sorted trips (a partition is cleaned or matched in one task).
PARTITION_ROWS = 1_000_000

_ADDRESS_HELP = (
    "local:N (N worker processes on this machine) or a scheduler address tcp://HOST:PORT"
)


# ------------------------------------------------------------------------------------ cluster


@contextlib.contextmanager
def dask_client(address: str) -> Iterator[Client]:
    """A :class:`distributed.Client` for ``address``, closed (with its local cluster) on exit.

    ``local:N`` starts a :class:`~distributed.LocalCluster` of ``N`` worker processes sharing
    this machine's cores (each worker runs ``cores // N`` tasks at a time); anything of the
    form ``tcp://HOST:PORT`` (or ``tls://``) connects to a running ``dask scheduler``.
    """
    from distributed import Client, LocalCluster

    m = re.fullmatch(r"local:(\d+)", address.strip())
    if m:
        n = int(m.group(1))
        if n < 1:
            raise ConfigError.invalid("dask", address, "local:N needs N >= 1")
        threads = max(1, (os.cpu_count() or 1) // n)
        # the local scheduler runs in this process: its P2P shuffle logs every shuffle's start
        # and end at WARNING, two lines of noise per `gps clean` / `match` (audit8)
        logging.getLogger("distributed.shuffle._scheduler_plugin").setLevel(logging.ERROR)
        with (
            LocalCluster(
                n_workers=n,
                threads_per_worker=threads,
                processes=True,
                # a free port: its HTTP server starts even without the dashboard, and a second
                # cluster on this machine must not collide on 8787
                dashboard_address=":0",
            ) as cluster,
            Client(cluster) as client,
        ):
            yield client
        return
    if not re.fullmatch(r"(tcp|tls)://[^\s/:]+:\d+", address.strip()):
        raise ConfigError.invalid("dask", address, _ADDRESS_HELP)
    try:
        client = Client(address.strip())
    except OSError as e:  # refused or timed out: distributed retries until its connect timeout
        port = address.strip().rsplit(":", 1)[1]
        raise RoadpredError(
            f"--dask {address.strip()}: no Dask scheduler answered ({e}); start one there "
            f"(`dask scheduler --port {port}`) and its workers, or check the address"
        ) from None
    with client:
        yield client


@contextlib.contextmanager
def _on_workers() -> Iterator[None]:
    """Errors a worker raised (a task, a plugin's setup) say so, and what ``--dask`` needs."""
    try:
        yield
    except (RoadpredError, OSError) as e:
        try:
            again = type(e)(
                f"on a Dask worker: {' '.join(str(e).split())} (with --dask, every input path "
                "must be readable at the same path on every worker, e.g. a shared file system)"
            )
        except Exception:  # an exception type that is not made from one message
            raise e from None
        raise again from None


def _total_threads(client: Client) -> int:
    return max(1, sum(client.nthreads().values()))


def _in_order(client: Client, tasks: Sequence[Any]) -> Iterator[Any]:
    """Results of delayed ``tasks`` in order; each is dropped from the cluster once fetched."""
    futures = client.compute(list(tasks))
    try:
        for i, fut in enumerate(futures):
            with _on_workers():
                result = fut.result()
            yield result
            futures[i] = None  # release the worker's copy
    finally:
        client.cancel([f for f in futures if f is not None])


# ------------------------------------------------------------------------------ partitioning


def _with_row(df: pd.DataFrame, partition_info: dict[str, Any] | None = None) -> pd.DataFrame:
    """Add ``_row``: a number that increases with the input row (partition in the high bits)."""
    number = 0 if partition_info is None else int(partition_info["number"])
    return df.assign(_row=np.arange(len(df), dtype=np.int64) + (number << 40))


def trip_partitions(
    path: str | Path,
    *,
    key: str = "trip_id",
    npartitions: int,
    columns: Sequence[str] | None = None,
) -> dd.DataFrame:
    """The trips Parquet ``path`` sorted by ``(key, input row)`` into ``npartitions`` ranges.

    Every value of ``key`` lands whole in one partition (the ranges are cut on ``key`` alone)
    and its rows keep their input order, so a trip-wise computation on each partition gives
    what it gives on the whole table. The input row is kept in the column ``_row``.
    """
    import dask.dataframe as dd

    ddf = dd.read_parquet(str(path), columns=list(columns) if columns else None)
    if key not in ddf.columns:
        raise GPSError(f"{path}: no column {key!r} to partition by (have {list(ddf.columns)})")
    if ddf.npartitions < npartitions:
        # a sort keeps a single partition (a file of one row group) as it is: cut it first
        ddf = ddf.repartition(npartitions=npartitions)
    meta = ddf._meta.assign(_row=np.zeros(0, np.int64))
    ddf = ddf.map_partitions(_with_row, meta=meta)
    return ddf.sort_values([key, "_row"], npartitions=max(1, npartitions))


def _n_rows(path: str | Path) -> int:
    import pyarrow.dataset as pds

    return int(pds.dataset(str(path), format="parquet").count_rows())


def _npartitions(client: Client, n_rows: int, partition_rows: int) -> int:
    return max(2 * _total_threads(client), math.ceil(n_rows / max(1, partition_rows)))


def _key_range(df: pd.DataFrame, key: str) -> tuple[Any, Any] | None:
    return (df[key].iloc[0], df[key].iloc[-1]) if len(df) else None


def _check_disjoint(ranges: list[tuple[Any, Any] | None], key: str) -> None:
    """Each partition must hold its own keys (the sort guarantees it; checked, it is cheap)."""
    last = None
    for r in ranges:
        if r is None:
            continue
        if last is not None and not last < r[0]:
            raise RuntimeError(f"dask partitions share {key} {r[0]!r}: a trip was cut in two")
        last = r[1]


# ----------------------------------------------------------------------------------- matching


class MatcherPlugin(WorkerPlugin):
    """A Dask worker plugin: the network and its UBODT, loaded once per worker.

    Registered by :func:`match_dask` under a name made of the network fingerprint and
    ``delta_m``; tasks reach it through ``get_worker().plugins[name]``. ``mode`` ``table``
    memory-maps the network directory's cached UBODT (the client builds it there first; the
    page cache shares it between the workers of a machine); ``on_demand`` computes rows as the
    worker's tasks need them, memoised for the job.
    """

    def __init__(
        self, network_dir: str, fingerprint: str, delta_m: float, *, mode: str = "table"
    ) -> None:
        self.network_dir = network_dir
        self.fingerprint = fingerprint
        self.delta_m = float(delta_m)
        self.mode = mode
        self.name = self.plugin_name(fingerprint, delta_m)
        self.net: Any = None
        self.ubodt: Any = None

    @staticmethod
    def plugin_name(fingerprint: str, delta_m: float) -> str:
        return f"roadpred-matcher-{fingerprint[:16]}-{float(delta_m):g}"

    def setup(self, worker: Worker) -> None:
        from roadpred.matching import ubodt_cached
        from roadpred.network import network_load

        net = network_load(self.network_dir)
        if net.fingerprint != self.fingerprint:
            raise MatchError(
                f"{self.network_dir} on worker {worker.address} holds network "
                f"{net.fingerprint[:12]}…, not {self.fingerprint[:12]}… as on the client"
            )
        self.net = net
        if self.mode == "on_demand":
            from roadpred import _core

            self.ubodt = _core.Ubodt.on_demand(
                net.core, delta_m=self.delta_m, fingerprint=net.fingerprint
            )
        else:
            self.ubodt = ubodt_cached(
                net, delta_m=self.delta_m, cache_dir=self.network_dir, threads=1
            )

    def teardown(self, worker: Worker) -> None:
        self.net = self.ubodt = None


def _match_part(
    df: pd.DataFrame, plugin: str, config: MatchConfig
) -> tuple[pa.Table, dict[str, Any], tuple[Any, Any] | None]:
    from distributed import get_worker

    from roadpred._tables import find_column
    from roadpred.matching import match_trips
    from roadpred.trips import TRIP_ID_NAMES

    m = get_worker().plugins[plugin]
    assert isinstance(m, MatcherPlugin)
    df = df.drop(columns="_row").reset_index(drop=True)
    idc = find_column(df.columns, TRIP_ID_NAMES)
    res = match_trips(m.net, df, config, ubodt=m.ubodt)
    return res.to_arrow(), res.summary(), _key_range(df, idc) if idc else None


def _add_summary(total: dict[str, Any], s: dict[str, Any]) -> None:
    for k, v in s.items():
        if k == "skipped_by_reason":
            for r, n in v.items():
                total[k][r] = total[k].get(r, 0) + n
        elif k == "ubodt":
            if v is not None and total.get(k) is None:
                total[k] = {**v, "reason": "--dask: one per worker, loaded once"}
        elif k == "routes":
            if v is not None:
                t = total.get(k) or {}
                total[k] = {n: t.get(n, 0) + c for n, c in v.items()}
        elif k in ("points_per_s",):
            continue
        else:
            total[k] = total.get(k, 0) + v


def match_dask(
    client: Client,
    network_dir: str | Path,
    trips: str | Path,
    output: str | Path,
    config: MatchConfig | None = None,
    *,
    partition_rows: int = PARTITION_ROWS,
) -> dict[str, Any]:
    """Map-match a trips Parquet on a Dask cluster and write one output Parquet.

    Partitions are whole trips (:func:`trip_partitions`); each worker matches with its own copy
    of the network and UBODT (:class:`MatcherPlugin`) and one Rust thread per task (``threads``
    as given, if not 0). The output holds the rows :meth:`MatchResult.to_parquet` writes for
    the whole input, with trips in ``trip_id`` order: identical to the single-process output
    when the input is sorted by trip (as ``gps clean`` writes it).

    Returns
    -------
    dict
        :meth:`MatchResult.summary` of the whole run (``seconds``: wall time of the matching).
    """
    import pyarrow.parquet as pq

    from roadpred._tables import find_column
    from roadpred.matching import MatchConfig, ubodt_cached
    from roadpred.network import network_load
    from roadpred.trips import TRIP_ID_NAMES

    cfg = dataclasses.replace(config or MatchConfig())
    cfg.validate()
    if cfg.threads == 0:
        cfg.threads = 1  # Dask runs one task per worker thread
    trips, output, network_dir = Path(trips), Path(output), Path(network_dir).resolve()
    if not trips.exists():
        raise FileNotFoundError(f"trips file {trips} does not exist")
    if trips.suffix.lower() not in (".parquet", ".pq") and not trips.is_dir():
        raise MatchError(f"{trips}: --dask reads trips from Parquet; convert it with `gps import`")
    names = pq.read_schema(_parquet_files(trips)[0]).names
    key = find_column(names, TRIP_ID_NAMES)
    if key is None:
        from roadpred.matching import MAP_COLUMNS

        raise MatchError(
            f"trips need a trip id column ({'/'.join(TRIP_ID_NAMES)}); got {names}" + MAP_COLUMNS
        )
    net = network_load(network_dir)
    # a job worth a cluster is one for the table (ubodt_mode auto), unless on_demand is asked for
    mode = "on_demand" if cfg.ubodt_mode == "on_demand" else "table"
    if mode == "table":  # build (or check) the cached table once here: the workers map it
        ubodt_cached(
            net,
            delta_m=cfg.delta_m,
            cache_dir=network_dir,
            threads=0,
            keep=cfg.ubodt_cache_keep,
            max_gb=cfg.ubodt_max_gb,
        )
    plugin = MatcherPlugin(str(network_dir), net.fingerprint, cfg.delta_m, mode=mode)
    with _on_workers():
        client.register_plugin(plugin, name=plugin.name)
    start = time.perf_counter()
    n = _npartitions(client, _n_rows(trips), partition_rows)
    parts = trip_partitions(trips, key=key, npartitions=n).to_delayed()
    import dask

    tasks = [dask.delayed(_match_part)(p, plugin.name, cfg) for p in parts]
    total: dict[str, Any] = {"skipped_by_reason": {}, "ubodt": None, "routes": None}
    ranges = []
    with atomic_path(output) as tmp:
        writer: pq.ParquetWriter | None = None
        schema: pa.Schema | None = None
        try:
            for table, summary, rng in _in_order(client, tasks):
                _add_summary(total, summary)
                ranges.append(rng)
                if table.num_rows == 0 and writer is not None:
                    continue
                if writer is None:
                    schema = table.schema
                    writer = pq.ParquetWriter(tmp, schema)
                writer.write_table(table if table.schema == schema else table.cast(schema))
        finally:
            if writer is not None:
                writer.close()
    _check_disjoint(ranges, key)
    total["seconds"] = round(time.perf_counter() - start, 3)
    total["points_per_s"] = (
        round(total["points"] / total["seconds"], 1) if total["seconds"] > 0 else None
    )
    total["partitions"] = sum(r is not None for r in ranges)  # non-empty ones
    return total


def _parquet_files(path: Path) -> list[Path]:
    if path.is_dir():
        files = sorted(path.rglob("*.parquet"))
        if not files:
            raise FileNotFoundError(f"{path}: no .parquet files in this folder")
        return files
    return [path]


# ----------------------------------------------------------------------------------- cleaning


def _clean_part(
    df: pd.DataFrame, config: CleanConfig
) -> tuple[pa.Table, dict[str, int], tuple[Any, Any] | None]:
    import pyarrow as pa

    from roadpred.cleaning import clean_trips, cleaned_schema

    df = df.drop(columns="_row").reset_index(drop=True)
    out, report = clean_trips(df, config)
    schema = cleaned_schema(out)
    table = pa.Table.from_pandas(out, schema=schema, preserve_index=False)
    return table, report.counts, _key_range(df, "trip_id")


def clean_dask(
    client: Client,
    input: str | Path,
    output: str | Path,
    *,
    config: CleanConfig | None = None,
    partition_rows: int = PARTITION_ROWS,
) -> CleanReport:
    """:func:`roadpred.cleaning.gps_clean` on a Dask cluster: whole trips per partition, cleaned on
    the workers, written by the client in partition order with dense trip ids.

    The output equals ``gps_clean`` of the input in one part (``memory_rows`` above the input
    size): trips ordered by source trip and time, numbered 0..n-1.
    """
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    from roadpred.cleaning import CleanConfig, CleanReport
    from roadpred.trips import TRIPS_COLUMNS, read_trips

    cfg = config or CleanConfig()
    cfg.validate()
    in_path, out_path = Path(input), Path(output)
    if not in_path.exists():
        raise FileNotFoundError(f"trips file {in_path} does not exist")
    names = pq.read_schema(_parquet_files(in_path)[0]).names
    if any(c not in names for c in TRIPS_COLUMNS):
        # the single-process error message
        read_trips(_parquet_files(in_path)[0], require=TRIPS_COLUMNS)
    n = _npartitions(client, _n_rows(in_path), partition_rows)
    import dask

    parts = trip_partitions(in_path, npartitions=n).to_delayed()
    tasks = [dask.delayed(_clean_part)(p, cfg) for p in parts]
    counts: dict[str, int] | None = None
    offset = 0
    ranges = []
    with atomic_path(out_path) as tmp:
        writer: pq.ParquetWriter | None = None
        try:
            for table, part_counts, rng in _in_order(client, tasks):
                ranges.append(rng)
                if counts is None:
                    counts = dict(part_counts)
                else:
                    for k, v in part_counts.items():
                        counts[k] += v
                if table.num_rows == 0 and writer is not None:
                    continue
                ids = pc.add(table.column("trip_id"), pa.scalar(offset, pa.int64()))
                table = table.set_column(0, table.schema.field(0), ids)
                offset += part_counts["output_trips"]
                if writer is None:
                    writer = pq.ParquetWriter(tmp, table.schema, compression="zstd")
                writer.write_table(table)
        finally:
            if writer is not None:
                writer.close()
    _check_disjoint(ranges, "trip_id")
    assert counts is not None
    report = CleanReport(counts=counts, config=dataclasses.asdict(cfg))
    d = report.to_dict()
    d["input"], d["output"] = str(input), str(out_path)
    d["parts"] = sum(r is not None for r in ranges)  # non-empty partitions
    write_json(report_path(out_path), d)
    return report


# ------------------------------------------------------------------------------------- import


def _import_group(
    files: list[str], config: ImportConfig
) -> tuple[pa.Table, list[Any], set[str], int, list[str], int]:
    """Import ``files`` (consecutive files of a folder) as the single-process reader does:
    blocks of one layout gathered up to the same budget, trips numbered in order of first
    appearance (``keys[i]`` is local trip ``i``)."""
    import pyarrow as pa

    from roadpred.readers import _Converter, _DelimitedReader, _open_maybe_gz, _Problems

    problems = _Problems(strict=config.strict, keep=config.max_listed_errors)
    conv = _Converter(config, problems)
    reader = _DelimitedReader(config, conv, problems)
    budget = config.chunk_rows * 40
    tables: list[pa.Table] = []
    pending: list[Any] = []
    size = 0
    for name in files:
        with Path(name).open("rb") as raw, _open_maybe_gz(name, raw) as stream:
            for block in reader.member_blocks(name, stream):
                if pending and (
                    size + len(block.data) > budget or block.layout.key() != pending[0].layout.key()
                ):
                    tables.extend(reader.read_batch(pending))
                    pending, size = [], 0
                pending.append(block)
                size += len(block.data)
    tables.extend(reader.read_batch(pending))
    table = pa.concat_tables(tables) if tables else conv.schema.empty_table()
    return table, list(conv.trip_ids), conv.vehicles, problems.count, problems.examples, len(files)


def import_dask(
    client: Client,
    input: str | Path,
    output: str | Path,
    *,
    config: ImportConfig | None = None,
    files_per_task: int = 256,
) -> ImportReport:
    """:func:`roadpred.readers.gps_import` of a folder of files on a Dask cluster.

    Workers read consecutive groups of files (in the reader's order); the client renumbers the
    trips in order of first appearance over all groups and writes one Parquet: the rows, ids and
    counts of the single-process import. Archives (.tar.gz/.zip) and single files are read in
    one process: their members can only be streamed in order.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    from roadpred.readers import ImportConfig, ImportReport, _natural_key, _wanted
    from roadpred.trips import trips_schema

    cfg = config or ImportConfig()
    cfg.validate()
    path, out = Path(input), Path(output)
    if not path.is_dir():
        raise GPSError(
            f"{path}: --dask imports a folder of files; read an archive or a single file "
            "without --dask (it streams in bounded memory)"
        )
    if cfg.format not in ("tdrive", "chengdu", "csv"):
        raise GPSError(f"--dask import reads tdrive, chengdu or csv folders, not {cfg.format}")
    files = sorted(
        (str(p) for p in path.rglob("*") if p.is_file() and _wanted(p.name, cfg.format)),
        key=lambda s: _natural_key(os.path.relpath(s, path)),
    )
    import dask

    groups = [files[i : i + files_per_task] for i in range(0, len(files), files_per_task)]
    tasks = [dask.delayed(_import_group)(g, cfg) for g in groups]
    report = ImportReport(format=cfg.format, input=str(path), output=str(out))
    t0 = time.perf_counter()
    global_ids: dict[Any, int] = {}
    vehicles: set[Any] = set()
    schema = trips_schema(occupied=cfg.format == "chengdu" or bool(cfg.occupied_col))
    with atomic_path(out) as tmp:
        writer = pq.ParquetWriter(tmp, schema, compression="zstd", compression_level=1)
        try:
            for table, keys, vehs, bad, examples, n_files in _in_order(client, tasks):
                report.files += n_files
                report.malformed += bad
                vehicles |= vehs
                room = cfg.max_listed_errors - len(report.malformed_examples)
                report.malformed_examples += examples[: max(0, room)]
                remap = np.empty(len(keys), np.int64)
                for i, k in enumerate(keys):
                    remap[i] = global_ids.setdefault(k, len(global_ids))
                if table.num_rows:
                    local = table.column("trip_id").to_numpy()
                    table = table.set_column(0, "trip_id", pa.array(remap[local], pa.int64()))
                    writer.write_table(table.cast(schema))
                    report.points += table.num_rows
        finally:
            writer.close()
        if report.points == 0:
            raise GPSError(
                f"no GPS points could be read from {path} as {cfg.format} "
                f"({report.files} file(s), {report.malformed} malformed line(s)); "
                "check --format and the column mapping"
            )
    report.vehicles = len(vehicles)
    report.trips = len(global_ids)
    report.seconds = round(time.perf_counter() - t0, 3)
    write_json(report_path(out), report.to_dict())
    return report


# ------------------------------------------------------------------------------------ windows


def _cut_part(
    df: pd.DataFrame,
    graph: SegmentGraph,
    config: DatasetConfig,
    seg_len: npt.NDArray[np.float64] | None = None,
) -> dict[str, Any]:
    import pandas as pd
    import pyarrow as pa

    from roadpred.dataset import _dense_ids, _pieces_of_table, runs_of_pieces

    pieces = _pieces_of_table(pa.Table.from_pandas(df, preserve_index=False))
    dense = _dense_ids(graph, pieces.values)
    out: dict[str, Any] = {"n_rows": len(df), "trip_ids": pieces.trip_ids}
    if (dense < 0).any():
        bad = int(np.nonzero(dense < 0)[0][0])
        row = int(np.searchsorted(pieces.offsets, bad, side="right") - 1)
        out["bad"] = (row, pieces.trip_ids[pieces.trip[row]], int(pieces.values[bad]))
        out["n_bad"] = int((dense < 0).sum())
        return out
    runs = runs_of_pieces(pieces, dense, graph, config, seg_len)
    piece = runs.piece
    out.update(runs=runs, trip=pieces.trip[piece])
    if pieces.vehicle is not None:
        codes, uniq = pd.factorize(df["vehicle_id"].to_numpy(), use_na_sentinel=False)
        out["vehicle_ids"] = np.asarray(uniq)
        out["vehicle"] = np.asarray(codes, np.int64)[piece]
    return out


def windows_dask(
    client: Client,
    matched: Path,
    graph: SegmentGraph,
    config: DatasetConfig,
    seg_len: npt.NDArray[np.float64] | None = None,
) -> tuple[Runs, npt.NDArray[np.int64], npt.NDArray[np.int64] | None, int]:
    """Windows of the matched pieces in ``matched``, cut on the workers partition by partition.

    Windows never cross a piece (one input row), so row partitions of the Parquet are cut
    independently; trip and vehicle numbers (order of first appearance) are merged here, in
    partition order, as :func:`roadpred.dataset.dataset_build` numbers them in one process.

    Returns
    -------
    runs, trip, vehicle, n_trips
        As the single-process build computes them before the split.
    """
    import dask
    import dask.dataframe as dd
    import pyarrow.parquet as pq

    from roadpred.dataset import OPTIONAL_COLUMNS, Runs

    names = pq.read_schema(matched).names
    missing = [c for c in ("trip_id", "cpath") if c not in names]
    if missing:
        raise DatasetError(
            f"{matched}: missing column(s) {missing}; expected trip_id, cpath (list of segment "
            f"ids) and optionally vehicle_id, as written by `roadpred match` (found {names})"
        )
    cols = ["trip_id", "cpath"] + [c for c in OPTIONAL_COLUMNS if c in names]
    ddf = dd.read_parquet(str(matched), columns=cols, split_row_groups=True)
    ddf = ddf.repartition(npartitions=max(ddf.npartitions, 2 * _total_threads(client)))
    graph_f = client.scatter(graph, broadcast=True)
    len_f = None if seg_len is None else client.scatter(seg_len, broadcast=True)
    tasks = [dask.delayed(_cut_part)(p, graph_f, config, len_f) for p in ddf.to_delayed()]
    trip_code: dict[Any, int] = {}
    veh_code: dict[Any, int] = {}
    parts: list[Runs] = []
    piece0: list[int] = []
    trips, vehs = [], []
    row0 = 0
    for part in _in_order(client, tasks):
        if "bad" in part:
            row, trip_id, seg = part["bad"]
            raise DatasetError(
                f"{matched}: row {row0 + row} (trip_id {trip_id!r}): segment id {seg} is not in "
                f"the network ({part['n_bad']} unknown ids in this part); "
                "build the dataset with the network the paths were matched on"
            )
        remap = np.array([trip_code.setdefault(k, len(trip_code)) for k in part["trip_ids"]])
        parts.append(part["runs"])
        piece0.append(row0)
        trips.append(remap[part["trip"]] if len(part["trip"]) else part["trip"])
        if "vehicle" in part:
            vmap = np.array([veh_code.setdefault(k, len(veh_code)) for k in part["vehicle_ids"]])
            vehs.append(vmap[part["vehicle"]] if len(part["vehicle"]) else part["vehicle"])
        row0 += part["n_rows"]
    vehicle = np.concatenate(vehs).astype(np.int64) if "vehicle_id" in cols else None
    return (
        Runs.concat(parts, piece0),
        np.concatenate(trips).astype(np.int64) if trips else np.zeros(0, np.int64),
        vehicle,
        len(trip_code),
    )
