"""The command-line interface: thin wrappers that parse options into configs and call the library.

Every command prints a clear one-line error and exits non-zero on bad input.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from roadpred import __version__
from roadpred._errors import RoadpredError
from roadpred.config import cli_options

console = Console(stderr=True)
app = typer.Typer(
    name="roadpred",
    help="Predict where a vehicle drives next on a road network (STATVTPred and baselines).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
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
    print(json.dumps(obj, indent=2, default=str))


# --------------------------------------------------------------------------- network
network_app = typer.Typer(help="Build, inspect and export road networks.", no_args_is_help=True)
app.add_typer(network_app, name="network")


# --------------------------------------------------------------------------- gps
gps_app = typer.Typer(
    help="Import raw GPS datasets and clean them into trips.", no_args_is_help=True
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


from roadpred.gps import CleanConfig, ImportConfig  # noqa: E402

# Module-level parameter objects: cli_options re-creates the signature with string annotations,
# which hides typer metadata inside Annotated[...], so these commands pass it as defaults.
_GPS_IMPORT_IN = typer.Argument(..., help="file, folder, .tar.gz or .zip of GPS files")
_GPS_IMPORT_OUT = typer.Option(..., "-o", "--output", help="trips Parquet to write")
_GPS_CLEAN_IN = typer.Argument(..., help="trips Parquet (from `roadpred gps import`)")
_GPS_CLEAN_OUT = typer.Option(..., "-o", "--output", help="cleaned trips Parquet to write")


@gps_app.command("import")
@cli_options(ImportConfig)
def gps_import_cmd(
    input: Path = _GPS_IMPORT_IN,
    output: Path = _GPS_IMPORT_OUT,
    *,
    config: ImportConfig,
) -> None:
    """Read a GPS dataset (T-Drive, Chengdu, DeepTTE, Porto, CSV, Parquet) into a trips Parquet."""
    from roadpred.gps import gps_import

    r = gps_import(input, output, config=config)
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
    input: Path = _GPS_CLEAN_IN,
    output: Path = _GPS_CLEAN_OUT,
    *,
    config: CleanConfig,
) -> None:
    """Clean fixes into trips: outliers, duplicates, stationary runs, gaps, short trips."""
    from roadpred.gps import gps_clean

    report = gps_clean(input, output, config=config)
    _gps_table(f"gps clean -> {output}", report.rows())  # type: ignore[arg-type]


def main() -> None:
    """Entry point of the ``roadpred`` script."""
    try:
        app(standalone_mode=False)
    except RoadpredError as e:
        console.print(f"[bold red]error:[/] {e}", highlight=False, soft_wrap=True)
        sys.exit(1)
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError) as e:
        console.print(f"[bold red]error:[/] {e}", highlight=False, soft_wrap=True)
        sys.exit(1)
    except typer.Exit as e:
        sys.exit(e.exit_code)
    except typer.Abort:
        console.print("aborted")
        sys.exit(130)
    except KeyboardInterrupt:
        console.print("interrupted")
        sys.exit(130)
    except Exception as e:  # click usage errors and friends
        import click

        if isinstance(e, click.ClickException):
            e.show()
            sys.exit(e.exit_code)
        raise


_ = Path  # re-exported for command modules
