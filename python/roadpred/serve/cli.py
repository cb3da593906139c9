"""``roadpred serve`` and ``roadpred predict``: thin commands over :mod:`roadpred.serve`."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer

from roadpred._cli_output import Force, output, run_inputs
from roadpred.config import cli_options
from roadpred.matching import MatchConfig
from roadpred.online import OnlineConfig
from roadpred.serve.app import ServeConfig

__all__ = ["register"]

RunDir = Annotated[Path, typer.Argument(help="run directory (`roadpred train`)")]
NetworkDir = Annotated[
    Path | None,
    typer.Option("--network", help="network directory of the run (default: the built-in one)"),
]


def register(app: typer.Typer) -> None:
    """Add the ``serve`` and ``predict`` commands to the CLI."""

    @app.command("serve")
    @cli_options(MatchConfig, param="match")
    @cli_options(OnlineConfig, param="online")
    @cli_options(ServeConfig)
    def serve_cmd(
        run: RunDir,
        network: NetworkDir = None,
        *,
        config: ServeConfig,
        online: OnlineConfig,
        match: MatchConfig,
    ) -> None:
        """Serve predictions over HTTP (FastAPI + uvicorn); the map page is at /. With
        --workers N, N processes share the port and each live vehicle is kept by one of them."""
        import uvicorn

        from roadpred.serve.app import create_app
        from roadpred.serve.predictor import Predictor

        if config.token is None and os.environ.get("ROADPRED_TOKEN"):
            config.token = os.environ["ROADPRED_TOKEN"]
            config.validate()
        if config.workers > 1:
            from roadpred.serve.workers import serve_workers

            serve_workers(run, network, config=config, online=online, match=match)
            return
        import torch

        torch.set_num_threads(config.torch_threads)  # this process is the server: its setting
        pred = Predictor(run, network=network, match=match, online=online, beam=config.beam)
        uvicorn.run(
            create_app(pred, config),
            host=config.host,
            port=config.port,
            log_level="warning",
            access_log=False,
        )

    @app.command("predict")
    @cli_options(MatchConfig, param="match")
    def predict_cmd(
        run: RunDir,
        trips: Annotated[
            Path, typer.Argument(help="GPS trips (Parquet/CSV: trip_id, lon, lat[, t])")
        ],
        out: Annotated[Path, typer.Option("-o", "--out", help="output Parquet file")],
        network: NetworkDir = None,
        top_k: Annotated[int, typer.Option("--top-k", help="continuations per trip")] = 3,
        beam: Annotated[
            int, typer.Option("--beam", help="beam width of the top-1 (as evaluate --beam)")
        ] = 1,
        force: Force = False,
        *,
        match: MatchConfig,
    ) -> None:
        """Predict the continuation of every trip offline (the service's code path)."""
        from rich.console import Console

        from roadpred.serve.predictor import Predictor, predict_file

        with output(out, run, *run_inputs(run), trips, network, kind="file", force=force):
            pred = Predictor(run, network=network, match=match, beam=beam)
            n = predict_file(pred, trips, out, top_k=top_k)
        Console(stderr=True).print(f"{n} trips -> {out}")
