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
