"""The Dask paths (roadpred.distributed) give exactly the single-process outputs.

One 2-worker LocalCluster (worker processes) for the module; tiny inputs split into many
partitions so that trips, files and pieces really are spread over tasks and workers.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from roadpred._errors import ConfigError, GPSError, NetworkError, RoadpredError
from roadpred.cleaning import gps_clean
from roadpred.dataset import DatasetConfig, dataset_build, dataset_load
from roadpred.distributed import (
    MatcherPlugin,
    _in_order,
    _on_workers,
    clean_dask,
    dask_client,
    import_dask,
    match_dask,
)
from roadpred.matching import MatchConfig, match_trips
from roadpred.readers import ImportConfig, gps_import
from roadpred.simulate import SimConfig, simulate
from roadpred.trips import read_trips


def same(a: pa.Table, b: pa.Table) -> bool:
    """Tables equal in schema and values, NaN equal to NaN (``tp`` of a piece's first point)."""

    def arrays(x: pa.Array, y: pa.Array) -> bool:
        if pa.types.is_list(x.type) or pa.types.is_large_list(x.type):
            return x.offsets.equals(y.offsets) and arrays(x.flatten(), y.flatten())
        if pa.types.is_floating(x.type):
            return np.array_equal(x.to_numpy(), y.to_numpy(), equal_nan=True)
        return x.equals(y)

    return a.schema == b.schema and all(
        arrays(a.column(n).combine_chunks(), b.column(n).combine_chunks()) for n in a.column_names
    )


@pytest.fixture(scope="module")
def client() -> Iterator[object]:
    with dask_client("local:2") as c:
        yield c


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory, helsinki) -> dict[str, Path]:  # type: ignore[no-untyped-def]
    d = tmp_path_factory.mktemp("dist")
    helsinki.save(d / "net")
    simulate(helsinki, d / "sim", config=SimConfig(vehicles=8, hours=1.0, seed=3))
    gps_clean(d / "sim" / "trips.parquet", d / "clean.parquet")
    return {"dir": d, "net": d / "net", "raw": d / "sim" / "trips.parquet"}


def test_clean_matches_single_process(client, data) -> None:  # type: ignore[no-untyped-def]
    out = data["dir"] / "clean_dask.parquet"
    rep = clean_dask(client, data["raw"], out, partition_rows=300)
    assert json.loads((data["dir"] / "clean_dask.report.json").read_text())["parts"] > 2
    single = pq.read_table(data["dir"] / "clean.parquet")
    assert same(pq.read_table(out), single)
    assert rep.counts["output_points"] == single.num_rows
    assert rep.counts["output_trips"] == len(set(single.column("trip_id").to_pylist())) > 6


def test_match_and_dataset_match_single_process(client, data) -> None:  # type: ignore[no-untyped-def]
    from roadpred.network import network_load

    cfg = MatchConfig(k=4, radius_m=100, gps_error_m=20, delta_m=1000)
    trips = data["dir"] / "clean.parquet"
    single = data["dir"] / "matched.parquet"
    net = network_load(data["net"])
    res = match_trips(net, read_trips(trips), cfg, cache_dir=data["net"])
    res.to_parquet(single)
    out = data["dir"] / "matched_dask.parquet"
    summary = match_dask(client, data["net"], trips, out, cfg, partition_rows=400)
    assert summary["partitions"] > 2
    assert same(pq.read_table(out), pq.read_table(single))
    for k in ("points", "matched", "skipped", "pieces", "splits", "trips", "trips_matched"):
        assert summary[k] == res.summary()[k], k
    # on-demand rows on every worker give the table's cpaths
    od = data["dir"] / "matched_od.parquet"
    cfg_od = dataclasses.replace(cfg, ubodt_mode="on_demand")
    assert match_dask(client, data["net"], trips, od, cfg_od)["ubodt"]["mode"] == "on_demand"
    assert same(pq.read_table(od), pq.read_table(single))

    dcfg = DatasetConfig(l_in=4, l_out=2, split="trip", fixes=True, prefix=True)
    # over the network (its segment lengths give the windows' fix distances)
    a = dataset_build(single, net, out_dir=data["dir"] / "ds1", config=dcfg)
    b = dataset_build(single, net, out_dir=data["dir"] / "ds2", config=dcfg, client=client)
    for name in ("windows", "split", "trip", "piece"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    for name in ("time", "fix", "prefix"):
        assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name
    assert np.isfinite(a.fix[:, 2]).any() and np.isfinite(a.prefix[:, [1, 4, 5]]).any()
    assert len(a.windows) > 100
    drop = ("build_seconds",)
    assert {k: v for k, v in a.manifest.items() if k not in drop} == {
        k: v for k, v in b.manifest.items() if k not in drop
    }


def test_import_folder_matches_single_process(client, data) -> None:  # type: ignore[no-untyped-def]
    raw = read_trips(data["raw"])
    folder = data["dir"] / "tdrive"
    folder.mkdir()
    local = raw["t"].dt.tz_convert("Asia/Shanghai").dt.strftime("%Y-%m-%d %H:%M:%S")
    for k, (_, part) in enumerate(raw.groupby("vehicle_id", sort=True)):
        lines = [
            f"{k + 1},{ts},{lon:.5f},{lat:.5f}"
            for ts, lon, lat in zip(local[part.index], part.lon, part.lat, strict=True)
        ]
        if k == 2:
            lines.insert(3, "broken line")
        (folder / f"{k + 1}.txt").write_text("\n".join(lines) + "\n")
    cfg = ImportConfig(format="tdrive")
    a = gps_import(folder, data["dir"] / "imp1.parquet", config=cfg)
    b = import_dask(client, folder, data["dir"] / "imp2.parquet", config=cfg, files_per_task=2)
    assert same(
        pq.read_table(data["dir"] / "imp1.parquet"), pq.read_table(data["dir"] / "imp2.parquet")
    )
    assert (a.points, a.trips, a.vehicles, a.files, a.malformed) == (
        b.points,
        b.trips,
        b.vehicles,
        b.files,
        b.malformed,
    )
    assert a.malformed == 1 and a.malformed_examples == b.malformed_examples


def test_clean_prints_no_shuffle_warnings(client, data) -> None:  # type: ignore[no-untyped-def]
    """The local scheduler's P2P shuffle logged two WARNING lines per run (audit8)."""
    import logging

    seen: list[logging.LogRecord] = []
    handler = logging.Handler()
    handler.emit = seen.append  # type: ignore[method-assign]
    log = logging.getLogger("distributed.shuffle._scheduler_plugin")
    log.addHandler(handler)
    try:
        clean_dask(client, data["raw"], data["dir"] / "quiet.parquet", partition_rows=300)
    finally:
        log.removeHandler(handler)
    assert not seen, [r.getMessage() for r in seen]


def test_worker_errors_say_they_happened_on_a_worker(client, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """A path the client reads but a worker does not (no shared file system) failed with the
    worker's bare `not a saved roadpred network`, true only on the worker (audit8)."""
    import dask

    from roadpred.network import network_load

    gone = tmp_path / "only_on_the_client"
    with pytest.raises(NetworkError, match=r"^on a Dask worker: .*only_on_the_client.*shared"):
        list(_in_order(client, [dask.delayed(network_load)(str(gone))]))
    plugin = MatcherPlugin(str(gone), "0" * 64, 3000.0)
    with (
        pytest.raises(NetworkError, match=r"^on a Dask worker: .*readable at the same path"),
        _on_workers(),
    ):
        client.register_plugin(plugin, name=plugin.name)  # type: ignore[attr-defined]


def test_no_scheduler_is_one_clear_error() -> None:
    """`--dask tcp://HOST:PORT` with nothing listening was a traceback after 30 s (audit8)."""
    import dask

    with (
        dask.config.set({"distributed.comm.timeouts.connect": "2s"}),
        pytest.raises(RoadpredError, match=r"no Dask scheduler answered .*dask scheduler --port 9"),
        dask_client("tcp://127.0.0.1:9"),
    ):
        pass


def test_bad_address_and_archive_are_errors(client, data) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ConfigError, match="local:N"), dask_client("nowhere"):
        pass
    with pytest.raises(GPSError, match="folder"):
        import_dask(client, data["raw"], data["dir"] / "x.parquet")


def test_cli_dask_option_runs_each_stage_on_the_cluster(client, data, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """``--dask ADDRESS`` of `gps clean`, `match` and `dataset build` (the running cluster's
    scheduler address): each output equals the one-process library call's."""
    from roadpred import cli

    addr = client.scheduler.address  # type: ignore[attr-defined]
    d = data["dir"] / "cli"
    d.mkdir()

    def roadpred(*args: str) -> None:
        from distributed import get_task_stream

        monkeypatch.setattr("sys.argv", ["roadpred", *args, "--dask", addr])
        with get_task_stream(client) as stream:
            try:
                cli.main()
            except SystemExit as e:
                assert e.code in (0, None), args
        assert len(stream.data) > 0, f"{args}: no task ran on the cluster"

    roadpred("gps", "clean", str(data["raw"]), "-o", str(d / "clean.parquet"))
    assert same(pq.read_table(d / "clean.parquet"), pq.read_table(data["dir"] / "clean.parquet"))
    opts = ["--k", "4", "--radius-m", "100", "--gps-error-m", "20", "--delta-m", "1000"]
    roadpred("match", str(data["net"]), str(d / "clean.parquet"), "-o", str(d / "m.parquet"), *opts)
    from roadpred.network import network_load

    net = network_load(data["net"])
    cfg = MatchConfig(k=4, radius_m=100, gps_error_m=20, delta_m=1000)
    single = match_trips(net, read_trips(d / "clean.parquet"), cfg)
    single.to_parquet(d / "m1.parquet")
    assert same(pq.read_table(d / "m.parquet"), pq.read_table(d / "m1.parquet"))
    roadpred("dataset", "build", str(d / "m.parquet"), "--network", str(data["net"]), "-o",
             str(d / "ds"), "--l-in", "4", "--l-out", "2")  # fmt: skip
    built = dataset_load(d / "ds")
    ref = dataset_build(
        d / "m1.parquet", net, out_dir=d / "ds1", config=DatasetConfig(l_in=4, l_out=2)
    )
    for name in ("windows", "split", "trip", "piece"):
        assert np.array_equal(getattr(built, name), getattr(ref, name)), name
    assert len(ref.windows) > 100
