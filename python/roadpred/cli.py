"""The command-line interface: thin wrappers that parse options into configs and call the library.

Every command prints a clear one-line error and exits non-zero on bad input.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, TypeVar

import typer
from rich.console import Console

from roadpred import __version__
from roadpred._cli_output import Force, run_inputs
from roadpred._cli_output import output as _output
from roadpred._errors import ConfigError, MatchError, RoadpredError
from roadpred._io import check_output, dumps
from roadpred.cleaning import CleanConfig
from roadpred.config import cli_options
from roadpred.dataset import DatasetConfig
from roadpred.demo import DemoConfig
from roadpred.evaluate import EvalConfig
from roadpred.matching import MatchConfig
from roadpred.models.config import ModelConfig
from roadpred.network import NetworkConfig, TableConfig
from roadpred.readers import ImportConfig
from roadpred.serve.cli import register as register_serve_commands
from roadpred.simulate import SimConfig
from roadpred.train import TrainConfig

if TYPE_CHECKING:
    from distributed import Client

    from roadpred.cleaning import CleanReport
    from roadpred.readers import ImportReport

_T = TypeVar("_T")

console = Console(stderr=True)
app = typer.Typer(
    name="roadpred",
    help="Predict where a vehicle drives next on a road network (STATVTPred and baselines).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
    # click's plain help: rich's option table cuts names to fit 80 columns
    # ("--transition-beta-m…" for three different options); click wraps, never cuts
    rich_markup_mode=None,
)


def _version(value: bool) -> None:
    if value:
        print(f"roadpred {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version.")
    ] = False,
) -> None:
    """roadpred: OSM road networks, GPS cleaning, map matching, next-segment prediction."""


def _print_json(obj: object) -> None:
    print(dumps(obj))


#: ``--force`` of the commands that write into a directory of their own (train, demo,
#: experiments): they add files to it and delete none of the user's
AddForce = Annotated[
    bool,
    typer.Option(
        "--force", help="write into the output directory even if roadpred did not create it"
    ),
]


#: ``--dask ADDRESS`` of the data stages (roadpred.distributed): where to run, not what to do.
DaskOption = Annotated[
    str,
    typer.Option(
        "--dask",
        help="run on a Dask cluster: local:N (N worker processes here) or tcp://HOST:8786 "
        "(paths must be readable by the workers)",
    ),
]


def _here_or_dask(dask: str, here: Callable[[], _T], on: Callable[[Client], _T]) -> _T:
    """``here()`` in this process, or ``on(client)`` on the cluster ``--dask`` names (a local
    cluster closed again on return)."""
    if not dask:
        return here()
    from roadpred.distributed import dask_client

    with dask_client(dask) as client:
        return on(client)


# --------------------------------------------------------------------------- network
network_app = typer.Typer(
    help="Build, inspect and export road networks.", no_args_is_help=True, rich_markup_mode=None
)
app.add_typer(network_app, name="network")


def _network_summary(info: dict[str, object]) -> None:
    from rich.table import Table

    t = Table(title="road network", show_header=False)
    for k in (
        "n_segments",
        "n_nodes",
        "n_successor_pairs",
        "mean_successors",
        "total_length_km",
        "largest_scc_fraction",
        "crs_metric",
        "bbox",
        "source",
    ):
        v = info.get(k)
        t.add_row(k, f"{v:.4g}" if isinstance(v, float) else str(v))
    Console().print(t)


@network_app.command("build")
@cli_options(TableConfig, param="table")
@cli_options(NetworkConfig)
def network_build_cmd(
    input: Annotated[
        Path,
        typer.Argument(
            help="OSM .osm.pbf/.osm, osmnx .graphml, or an edge "
            "table (.csv[.gz], .parquet, .shp, .gpkg, .geojson)."
        ),
    ],
    out: Annotated[Path, typer.Option("-o", "--out", help="Directory to write the network to.")],
    config: NetworkConfig,
    table: TableConfig,
    force: Force = False,
) -> None:
    """Build a directed road-segment network and save it to a directory."""
    from roadpred.network import network_build

    with (
        _output(out, input, kind="dir", force=force),
        console.status(f"building network from {input} ..."),
    ):
        net = network_build(input, table=table, config=config)
        net.save(out)
    _network_summary(net.info())
    console.print(f"saved to {out}")


@network_app.command("info")
def network_info_cmd(
    network_dir: Annotated[Path, typer.Argument(help="A saved network directory.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
    verify: Annotated[
        bool,
        typer.Option(
            "--verify",
            help="Read every cached UBODT table in full against its checksums (matching "
            "checks a sample of each); exit 1 if one is corrupt.",
        ),
    ] = False,
) -> None:
    """Print a saved network's counts, extent, CRS and what its directory holds on disk."""
    from roadpred.matching import ubodt_cache_info
    from roadpred.network import network_load

    net = network_load(network_dir)
    info = net.info()
    info["disk"] = ubodt_cache_info(network_dir, verify=net if verify else None)
    if as_json:
        _print_json(info)
    else:
        _network_summary(info)
        d = info["disk"]
        tables = ", ".join(
            f"{format(t['delta_m'], 'g') if t['delta_m'] is not None else '?'} m: "
            f"{t['bytes'] / 2**20:,.1f} MB"
            for t in d["ubodt_tables"]
        )
        stale = d["stale_build_folders"]
        print(
            f"on disk: {d['disk_bytes'] / 2**20:,.1f} MB; UBODT tables: "
            f"{len(d['ubodt_tables'])} ({tables or 'none'})"
            + (
                f"; {len(stale)} folders of killed builds "
                f"({sum(s['bytes'] for s in stale) / 2**20:,.1f} MB, removed on the next match)"
                if stale
                else ""
            )
        )
        for t in info["disk"]["ubodt_tables"]:
            if "verified" in t:
                print(f"{t['file']}: {t['verified']}")
    bad = [t["file"] for t in info["disk"]["ubodt_tables"] if t.get("verified", "ok") != "ok"]
    if bad:
        raise MatchError(
            f"corrupt UBODT table(s) in {network_dir}: {', '.join(bad)}; delete them "
            "(the next match rebuilds what it needs)"
        )


@network_app.command("export")
def network_export_cmd(
    network_dir: Annotated[Path, typer.Argument(help="A saved network directory.")],
    geojson: Annotated[Path, typer.Option("--geojson", help="GeoJSON file to write.")],
    force: Force = False,
) -> None:
    """Export the segments (with successor ids) as GeoJSON for QGIS / kepler.gl."""
    from roadpred.network import export_geojson, network_load

    with _output(geojson, network_dir, kind="file", force=force):
        export_geojson(network_load(network_dir), geojson)
    console.print(f"wrote {geojson}")


# --------------------------------------------------------------------------- demo, experiments


@app.command("demo")
@cli_options(DemoConfig)
def demo_cmd(force: AddForce = False, *, config: DemoConfig) -> None:
    """The main job on the built-in default data: network, simulated fleet, cleaning, matching,
    windows 8 -> 4, Markov / LSTM-ED / Transformer / STATVTPred (+- Filter) / successor scoring,
    report + plots."""
    from roadpred.demo import run_demo

    check_output(config.out, kind="own", force=force)
    run_demo(config, console=console)


@app.command("experiments")
def experiments_cmd(
    config_file: Annotated[
        Path, typer.Argument(help="experiment config (.toml or .json), see experiments/")
    ],
    out: Annotated[
        Path | None,
        typer.Option("-o", "--out", help="output directory (default: runs/<config name>)"),
    ] = None,
    force: AddForce = False,
) -> None:
    """Run one of the paper's experiments (Tables IV-VII, fig:com, fig:7): tables + plots.

    The config's `kind` picks it: compare (Table IV), methods (V), lengths (VI), ablation
    (VII), dimension (fig:com), convergence (fig:7); its input is `matched` + `network` or
    `dataset_dir`, stage options go in [dataset], [model], [train] (experiments/*.toml). Writes
    results.md (ours beside the paper's numbers), results.csv, results.json, paper.csv and PNG
    plots into the output directory; runs already there are resumed, not trained again
    (refused when their options or data differ from the config's).
    """
    from roadpred.experiments import load_experiment_config, run_experiment

    cfg = load_experiment_config(config_file)
    out = out or Path("runs") / config_file.stem
    # the config's own inputs too: results and runs never go into the network or a dataset
    inputs = [config_file, *(Path(p) for p in (cfg.matched, cfg.network, cfg.dataset_dir) if p)]
    check_output(out, inputs=inputs, kind="own", force=force)
    res = run_experiment(cfg, out, log=console.print)
    for r in res["rows"]:
        console.print(
            f"{r['label']:<20} L {r['l_in']}->{r['l_out']} M {r['d_model']:<4} "
            f"AMR {r['amr']:6.2f} %  DE {r['de']:6.2f} %"
        )
    console.print(f"{res['split']} split, wall {res['wall_s']} s -> {out / 'results.md'}")


# --------------------------------------------------------------------------- match


@app.command("match")
@cli_options(MatchConfig)
def _match(
    network_dir: Annotated[Path, typer.Argument(help="Network directory (from `network build`).")],
    trips: Annotated[
        Path,
        typer.Argument(
            help="Trips: Parquet or CSV with trip_id, lon/lat (or x/y, see --crs) and t; "
            "FMM's `id;x;y;timestamp` point file is read as it is."
        ),
    ],
    output: Annotated[
        Path, typer.Option("-o", "--output", help="Output Parquet, one row per matched piece.")
    ] = Path("matched.parquet"),
    dask: DaskOption = "",
    config: MatchConfig | None = None,
    force: Force = False,
) -> None:
    """Map-match GPS trips onto the network (Fast Map Matching; UBODT cached in NETWORK_DIR)."""
    from roadpred.matching import match_trips
    from roadpred.network import network_load
    from roadpred.trips import read_trips

    assert config is not None  # filled in by cli_options
    with _output(output, network_dir, trips, kind="file", force=force):

        def here() -> dict[str, Any]:
            net = network_load(network_dir)
            res = match_trips(net, read_trips(trips), config, cache_dir=network_dir, progress=True)
            res.to_parquet(output)
            return res.summary()

        def on(client: Client) -> dict[str, Any]:
            from roadpred.distributed import match_dask

            return match_dask(client, network_dir, trips, output, config)

        s = _here_or_dask(dask, here, on)
    reasons = ", ".join(f"{k} {v}" for k, v in s["skipped_by_reason"].items())
    print(
        f"points {s['points']}, matched {s['matched']}, skipped {s['skipped']}"
        + (f" ({reasons})" if reasons else "")
        + f"; trips {s['trips']} ({s['trips_matched']} matched), pieces {s['pieces']}, "
        f"splits {s['splits']}; {s['points_per_s'] or 0:,.0f} points/s -> {output}"
    )
    if s["points"] and not s["matched"] and s["skipped_by_reason"].get("no_candidate"):
        _warn_nothing_matched(network_dir, trips, config.radius_m)
    if s["time_sorted_trips"]:
        console.print(
            f"[yellow]note:[/] {s['time_sorted_trips']} trip(s) had rows out of time order; "
            "they were matched sorted by time",
            highlight=False,
            soft_wrap=True,
        )
    u = s["ubodt"]
    if u is not None:
        print(
            f"ubodt: {u['mode']} ({u['reason']}), delta {u['delta_m']:g} m, "
            f"{u['sources']:,} sources, {u['rows']:,} rows, {u['bytes'] / 2**20:,.1f} MB"
            + (", memory-mapped" if u["mapped"] else "")
            + f", {u['seconds']:.2f} s"
        )
    r = s.get("routes")
    if r and r["lookups"]:
        print(
            f"time-weighted routes: {r['searches']:,} searches "
            f"({r['settled'] / max(r['searches'], 1):,.0f} nodes settled each), "
            f"{r['hits'] / r['lookups']:.1%} of {r['lookups']:,} rows from the shared cache"
            + (f", {r['evictions']:,} evictions" if r["evictions"] else "")
        )
    if r and r["fallback_lookups"]:
        n, hits = r["fallback_lookups"], r["fallback_hits"]
        print(
            f"fallback searches: {n - hits:,}, {hits / n:.1%} of {n:,} rows from the shared cache"
        )
    if r and r["turn_lookups"]:
        n = r["turn_searches"]
        print(
            f"turn-priced routes: {n:,} searches ({r['turn_settled'] / max(n, 1):,.0f} segments "
            f"settled each) for {r['turn_lookups']:,} rows"
            + (
                f"; {r['turn_bounds']:,} network bounds ({r['turn_bound_settled'] / nb:,.0f} "
                "segments settled each)"
                if (nb := r.get("turn_bounds", 0))
                else ""
            )
        )


def _warn_nothing_matched(network_dir: Path, trips: Path, radius_m: float) -> None:
    """Say where the fixes and the network lie when no fix had a road within ``radius_m``: the
    usual causes are lon/lat swapped, x/y in another CRS and trips of another area."""
    from roadpred.network import network_load
    from roadpred.trips import read_trips

    def span(a: Any, b: Any) -> str:
        return f"{a.min():.6g}..{a.max():.6g}, {b.min():.6g}..{b.max():.6g}"

    net = network_load(network_dir)
    df = read_trips(trips)
    cols = next(((a, b) for a, b in (("lon", "lat"), ("x", "y")) if {a, b} <= set(df)), None)
    where = f"; the fixes span {cols[0]}/{cols[1]} {span(df[cols[0]], df[cols[1]])}" if cols else ""
    if cols == ("x", "y") and not net.planar:
        where += f" (in {net.crs_metric} unless --crs names their CRS)"
    b = net.info()["bbox"]
    axes = "x/y" if net.planar else "lon/lat"
    console.print(
        f"[yellow]warning:[/] no fix of {trips} lies within {radius_m:g} m (--radius-m) of a "
        f"road of {network_dir}, which spans {axes} {b[0]:.6g}..{b[2]:.6g}, "
        f"{b[1]:.6g}..{b[3]:.6g}{where}: are lon and lat swapped, are x/y in another CRS "
        "(--crs), or are the trips from another area?",
        highlight=False,
        soft_wrap=True,
    )


# --------------------------------------------------------------------------- gps
gps_app = typer.Typer(
    help="Import raw GPS datasets and clean them into trips.",
    no_args_is_help=True,
    rich_markup_mode=None,
)
app.add_typer(gps_app, name="gps")


def _gps_table(title: str, rows: list[tuple[str, object, str]]) -> None:
    from rich.table import Table

    table = Table(title=title)
    table.add_column("item")
    table.add_column("count", justify="right")
    table.add_column("meaning")
    for name, value, meaning in rows:
        table.add_row(name, f"{value:,}" if isinstance(value, int) else str(value), meaning)
    Console().print(table)


@gps_app.command("import")
@cli_options(ImportConfig)
def gps_import_cmd(
    input: Annotated[Path, typer.Argument(help="File, folder, .tar.gz or .zip of GPS files.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Trips Parquet to write.")],
    config: ImportConfig,
    dask: DaskOption = "",
    force: Force = False,
) -> None:
    """Read a GPS dataset (T-Drive, Chengdu, DeepTTE, Porto, CSV, Parquet, GPX) into trips."""
    from roadpred.readers import gps_import

    with _output(output, input, kind="file", force=force):

        def on(client: Client) -> ImportReport:
            from roadpred.distributed import import_dask

            return import_dask(client, input, output, config=config)

        r = _here_or_dask(dask, lambda: gps_import(input, output, config=config), on)
    rows: list[tuple[str, object, str]] = [
        ("files", r.files, "input files read"),
        ("points", r.points, "fixes written"),
        ("vehicles", r.vehicles, "distinct vehicle ids"),
        ("trips", r.trips, "source trips (one per vehicle where the format has none)"),
        ("malformed", r.malformed, "lines skipped (see the report for the first ones)"),
        ("seconds", r.seconds, f"{r.points / max(r.seconds, 1e-9):,.0f} points/s"),
    ]
    _gps_table(f"gps import ({r.format}) -> {output}", rows)
    for msg in r.malformed_examples[:5]:
        console.print(f"[yellow]malformed:[/] {msg}", highlight=False, soft_wrap=True)


@gps_app.command("clean")
@cli_options(CleanConfig)
def gps_clean_cmd(
    input: Annotated[Path, typer.Argument(help="Trips Parquet (from `roadpred gps import`).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Cleaned trips Parquet to write.")],
    config: CleanConfig,
    dask: DaskOption = "",
    force: Force = False,
) -> None:
    """Clean fixes into trips: outliers, duplicates, stationary runs, gaps, short trips."""
    from roadpred.cleaning import gps_clean

    with _output(output, input, kind="file", force=force):

        def on(client: Client) -> CleanReport:
            from roadpred.distributed import clean_dask

            return clean_dask(client, input, output, config=config)

        report = _here_or_dask(dask, lambda: gps_clean(input, output, config=config), on)
    _gps_table(f"gps clean -> {output}", report.rows())  # type: ignore[arg-type]


# --------------------------------------------------------------------------- simulate


@app.command("simulate")
@cli_options(SimConfig)
def simulate_cmd(
    network_dir: Annotated[
        Path | None,
        typer.Argument(help="A saved network directory (default: the built-in Helsinki network)."),
    ] = None,
    output: Annotated[
        Path, typer.Option("-o", "--output", help="Directory to write trips/truth/config to.")
    ] = Path("sim"),
    force: Force = False,
    *,
    config: SimConfig,
) -> None:
    """Simulate a taxi fleet on a road network: noisy GPS trips plus their true segment paths."""
    from roadpred.network import default_network, network_load
    from roadpred.simulate import simulate

    with _output(output, network_dir, kind="dir", force=force):
        net = default_network() if network_dir is None else network_load(network_dir)
        res = simulate(net, output, config=config)
    i = res.info
    _gps_table(
        f"simulate -> {output}",
        [
            ("vehicles", i["vehicles"], "one shift each"),
            ("trips", i["trips"], "periods of continuous driving"),
            ("fixes", i["fixes"], f"GPS fixes every {config.interval_s:g} s"),
            ("outliers", i["outliers"], "injected far outliers"),
            ("duplicates", i["duplicates"], "fixes reported twice"),
            ("path_segments", i["path_segments"], "true segments driven, all trips"),
            ("seconds", i["seconds"], "simulation time"),
        ],
    )


# ----------------------------------------------------------------------- dataset, train, evaluate

dataset_app = typer.Typer(
    help="Cut segment-sequence windows from matched paths.",
    no_args_is_help=True,
    rich_markup_mode=None,
)
app.add_typer(dataset_app, name="dataset")


def _load_network(path: Path) -> object:
    from roadpred.dataset import load_build_network

    return load_build_network(path)


@dataset_app.command("build")
@cli_options(DatasetConfig)
def _dataset_build(
    matched: Annotated[
        Path, typer.Argument(help="matched paths (Parquet: trip_id, cpath[, vehicle_id])")
    ],
    network: Annotated[
        Path, typer.Option("--network", help="network directory (`roadpred network build`)")
    ],
    out: Annotated[Path, typer.Option("-o", "--out", help="output dataset directory")],
    force: Annotated[
        bool,
        typer.Option(
            "--force",
            help="rebuild even when the cache is valid; write into a non-empty directory "
            "that roadpred did not write (its windows.npz, graph.npz, manifest.json are replaced)",
        ),
    ] = False,
    as_json: Annotated[bool, typer.Option("--json", help="print the manifest as JSON")] = False,
    dask: DaskOption = "",
    *,
    config: DatasetConfig,
) -> None:
    """Cut L_in -> L_out windows from matched cpaths, split them and store them (cached)."""
    from roadpred.dataset import dataset_build

    check_output(out, inputs=[matched, network], kind="own", force=force)
    graph = _load_network(network)
    ds = _here_or_dask(
        dask,
        lambda: dataset_build(matched, graph, out_dir=out, config=config, force=force),
        lambda client: dataset_build(
            matched, graph, out_dir=out, config=config, force=force, client=client
        ),
    )
    m = ds.manifest
    if as_json:
        _print_json(m)
        return
    ov = m["overlap_with_train_pct"]
    console.print(
        f"{m['stats']['n_windows']} windows of {config.l_in}+{config.l_out} from "
        f"{m['n_trips']} trips -> {out}  split={config.split} {m['sizes']}  "
        f"test windows also in train: {ov['test']:.1f} %"
    )


@app.command("train")
@cli_options(ModelConfig, param="model_config")
@cli_options(TrainConfig)
def _train(
    data: Annotated[Path, typer.Argument(help="dataset directory (`roadpred dataset build`)")],
    out: Annotated[Path, typer.Option("-o", "--out", help="run directory")],
    resume: Annotated[bool, typer.Option("--resume", help="continue the run in --out")] = False,
    force: AddForce = False,
    *,
    config: TrainConfig,
    model_config: ModelConfig,
) -> None:
    """Train a model (--kind markov | lstm | transformer | statvtpred | successor) on a dataset."""
    from roadpred.train import train

    check_output(out, inputs=[data], kind="own", force=force)
    res = train(data, out_dir=out, config=config, model_config=model_config, resume=resume)
    if os.environ.get("RANK", "0") != "0":  # a torchrun job: rank 0 reports
        return
    if res.best_val_amr != res.best_val_amr:  # NaN: the val split is empty
        console.print(
            f"[yellow]warning:[/] the val split of {data} holds no windows: no model selection, "
            "best.pt is the first epoch; rebuild the dataset with more trips or another split",
            highlight=False,
            soft_wrap=True,
        )
        return
    console.print(
        f"best val AMR {res.best_val_amr:.2f} % at epoch {res.best_epoch} "
        f"({len(res.history)} epochs{', stopped early' if res.stopped_early else ''}) -> {out}"
    )


@app.command("evaluate")
@cli_options(EvalConfig)
def _evaluate(
    run: Annotated[Path, typer.Argument(help="run directory (`roadpred train`)")],
    as_json: Annotated[bool, typer.Option("--json", help="print the result as JSON")] = False,
    force: Force = False,
    *,
    config: EvalConfig,
) -> None:
    """Evaluate a trained run: AMR and DE (percent, paper IV-C) and more; writes eval_*.json."""
    from roadpred.evaluate import evaluate_run

    pred = Path(config.predictions) if config.predictions else None
    with _output(pred, run, *run_inputs(run), kind="file", force=force):
        res = evaluate_run(run, config=config)
    if as_json:
        _print_json(res)
        return
    print(
        f"{res['model']}{'+filter' if res['filter'] else ''}  split={res['split']} "
        f"({res['split_kind']}, {res['n_windows']} windows)  AMR {res['amr']:.2f} %  "
        f"DE {res['de']:.2f} %  connected {res['connected_pct']:.1f} %"
    )
    names = {
        "seen": "input seen in training",
        "unseen": "input unseen in training",
        "unseen_adjacent": "  of which next to a training window",
        "unseen_novel": "  of which not",
    }
    for part, name in names.items():
        b = res["by_context"][part]
        if b["n_windows"]:
            print(
                f"  {name}: {b['n_windows']} windows ({b['share_pct']:.1f} %)  "
                f"AMR {b['amr']:.2f} %  DE {b['de']:.2f} %"
            )


def _input_damaged(e: BaseException) -> None:
    """The last resort for a truncated / corrupt compressed input that no reader caught."""
    from rich.markup import escape

    what = escape(" ".join(str(e).split()) or type(e).__name__)
    console.print(
        f"[bold red]error:[/] an input file is truncated or corrupt ({what}); check the "
        "download or re-create the file",
        highlight=False,
        soft_wrap=True,
    )
    sys.exit(1)


# roadpred serve / roadpred predict live in roadpred.serve.cli (FastAPI is imported there)
register_serve_commands(app)


def _flag_message(e: BaseException, argv: list[str]) -> str:
    """The error's text, with the option's flag in place of its config field.

    ``l_in = 0 is invalid: ...`` (a :class:`ConfigError` made by ``ConfigError.invalid``, as
    every config's ``validate`` does) reads ``--l-in 0 is invalid: ...`` when the command that
    ``argv`` runs has an option for that field: of its flags, the one the user typed
    (``--model`` or ``--kind``, ``--epochs`` or ``--train-epochs``), else the first. Errors of
    values that came from elsewhere (a config file) keep the field's name.
    """
    if not isinstance(e, ConfigError) or not e.field:
        return str(e)
    cmd: Any = typer.main.get_command(app)
    for arg in argv:  # the (sub)command path: the first words that name a subcommand
        sub = getattr(cmd, "commands", {}).get(arg)
        if sub is None:
            if arg.startswith("-"):
                continue
            break
        cmd = sub
    typed = {a.split("=", 1)[0] for a in argv if a.startswith("--")}
    options = [  # the flags of each option for that field (a preset's stages may share one)
        [o for o in getattr(p, "opts", []) if o.startswith("--")]
        for p in getattr(cmd, "params", [])
        if (n := getattr(p, "name", None) or "") == e.field or n.endswith("__" + e.field)
    ]
    flags = [f for fs in options for f in fs if f in typed] or [fs[0] for fs in options if fs]
    if not flags:
        return str(e)
    return f"{flags[0]} {e.value!r} is invalid: {e.rule}"


def main() -> None:
    """Entry point of the ``roadpred`` script."""
    try:
        code = app(standalone_mode=False)
    except (
        RoadpredError,
        FileNotFoundError,
        IsADirectoryError,
        NotADirectoryError,
        PermissionError,
    ) as e:
        # one line, even when the message quotes a multi-line library error
        from rich.markup import escape

        msg = escape(" ".join(_flag_message(e, sys.argv[1:]).split()))
        console.print(f"[bold red]error:[/] {msg}", highlight=False, soft_wrap=True)
        sys.exit(1)
    except typer.Exit as e:
        sys.exit(e.exit_code)
    except typer.Abort as e:
        if isinstance(e.__cause__, EOFError):  # click turns EOFError into Abort: not a Ctrl-C
            _input_damaged(e.__cause__)
        console.print("aborted")
        sys.exit(130)
    except EOFError as e:
        _input_damaged(e)
    except KeyboardInterrupt:
        console.print("interrupted")
        sys.exit(130)
    except Exception as e:  # click usage errors and friends
        import tarfile
        import zipfile
        import zlib

        import click

        if isinstance(e, tarfile.TarError | zipfile.BadZipFile | zlib.error):
            _input_damaged(e)

        # typer >= 0.29 vendors click: its usage errors are typer.TyperException, not click's
        if isinstance(e, click.ClickException | typer.TyperException) and hasattr(e, "show"):
            e.show()
            sys.exit(int(getattr(e, "exit_code", 2)))
        raise
    # Without standalone mode, typer (>= 0.29) returns the code of an Exit instead of raising
    # it, and turns Ctrl-C into Exit(130): a returned code must become the exit status.
    if isinstance(code, int) and code:
        if code == 130:
            console.print("interrupted")
        sys.exit(code)
