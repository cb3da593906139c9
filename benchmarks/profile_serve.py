"""Where one ``POST /v1/predict`` request's server CPU goes, in-process (no load generator).

The request of ``bench_serve.py`` (the first 20-point trace of the sample deployment, top-3) is
timed part by part, each part repeated ``--repeat`` times on the same input (CPU time of this
process, ``time.process_time``, so other processes on the machine do not count):

* ``parse``: the body's JSON -> ``PredictRequest`` (pydantic, as FastAPI validates it);
* ``match``: :meth:`Predictor.match` of the trace (the Rust online matcher, one call);
* ``forecast``: :meth:`Predictor.forecast` of the window (the decoders), and, when the checkout
  has them, the decoder calls it makes, each alone, and the forecast with the Markov chain's
  per-context cache emptied before each call (a window whose contexts were never seen; the
  other figures repeat one request, so after the warm-up its contexts are all cached);
* ``respond``: the response dict (external ids) rendered by ``JSONResponse``;
* ``asgi``: the whole request through the FastAPI app as an ASGI call (routing, validation,
  the endpoint, the middleware, the response), without HTTP parsing or sockets.

The rest of what ``bench_serve.py`` measures per request (its ``server_cpu_ms``) is uvicorn's
HTTP and socket work. ``--cprofile N`` prints the top functions of N ASGI calls (``--cprofile-of
forecast``: of N ``Predictor.forecast`` calls; ``--cprofile-sort tottime``: by own time).
``--run RUN --network NET --trips TRIPS`` profiles a run of yours (the first 20 points of the
first trip of >= 20 points, as ``bench_serve.py``'s first trace) instead of the sample
deployment.

    .venv/bin/python benchmarks/profile_serve.py [--helsinki] [--repeat 300] [--cprofile 300]
    .venv/bin/python benchmarks/profile_serve.py --run RUN --network NET --trips TRIPS
"""

from __future__ import annotations

import argparse
import asyncio
import cProfile
import json
import os
import pstats
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pandas as pd


def _cpu_ms(fns: dict[str, Callable[[], object]], repeat: int) -> dict[str, float]:
    """Mean CPU ms per call of each function, the functions interleaved (one call of each per
    round, ``repeat`` rounds) so that they see the same machine load."""
    total = dict.fromkeys(fns, 0.0)
    for fn in fns.values():
        fn()  # warm-up
    for _ in range(repeat):
        for name, fn in fns.items():
            t0 = time.process_time()
            fn()
            total[name] += time.process_time() - t0
    return {k: round(v / repeat * 1000, 3) for k, v in total.items()}


def _asgi_call(app: Any, body: bytes) -> Callable[[], object]:
    scope = {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": "POST",
        "scheme": "http",
        "path": "/v1/predict",
        "raw_path": b"/v1/predict",
        "query_string": b"",
        "root_path": "",
        "headers": [
            (b"host", b"127.0.0.1"),
            (b"content-type", b"application/json"),
            (b"content-length", str(len(body)).encode()),
        ],
        "client": ("127.0.0.1", 1),
        "server": ("127.0.0.1", 8000),
        "state": {},
    }
    loop = asyncio.new_event_loop()

    async def call() -> None:
        sent = False
        status = []

        async def receive() -> dict[str, Any]:
            nonlocal sent
            if sent:
                await asyncio.sleep(3600)
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}

        async def send(msg: dict[str, Any]) -> None:
            if msg["type"] == "http.response.start":
                status.append(msg["status"])

        await app(dict(scope), receive, send)
        assert status == [200], status

    return lambda: loop.run_until_complete(call())


def _per_trace(p: Any, trips: pd.DataFrame, n: int) -> dict[str, Any]:
    """CPU ms of :meth:`Predictor.match` and :meth:`Predictor.forecast` for each of
    ``bench_serve.py --traces n``'s traces, third pass (the first two warm the caches): the
    means, and the traces of the costliest forecasts with their matched length; for a model
    with ``features`` and ``score`` (the successor model) also ``forecast_steps``: those
    calls' CPU per forecast (inside ``forecast_ms_mean``, the rest is the search's own
    Python; ``score`` counts the small path's ``NumpyScorer.rows`` too, which scores its steps
    in its place, and ``features`` its ``ContextRows`` calls, which give its steps' features,
    a ``features`` call inside one counted once), how many calls per forecast and the paths and
    candidates per call."""
    try:
        from benchmarks.bench_serve import _traces
    except ImportError:  # run as a script: its folder is on the path
        from bench_serve import _traces  # type: ignore[import-not-found,no-redef]

    traces = [
        ([q["lon"] for q in b["points"]], [q["lat"] for q in b["points"]], None)
        for b in _traces(trips, n)
    ]
    rows = []
    # the model's feature and scoring calls within the forecasts of the third pass (a model
    # with both, the successor model): their CPU, how many per forecast and how many paths
    # and candidates each scores
    inner: dict[str, list[float]] = {"features": [], "score": []}
    sizes: list[tuple[int, int]] = []
    model = p.model
    timed = list(inner) if all(callable(getattr(model, n, None)) for n in inner) else []

    depth = dict.fromkeys(inner, 0)  # a features call inside ContextRows counts once

    def _timed(name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def call(*a: Any, **k: Any) -> Any:
            depth[name] += 1
            c = time.process_time()
            try:
                r = fn(*a, **k)
            finally:
                depth[name] -= 1
            if not depth[name]:
                inner[name].append(time.process_time() - c)
                if name == "features":
                    sizes.append((len(r.cand), len(r.row)))
            return r

        return call

    # the small path's scorer and its rows per context (features), where the checkout has them
    try:
        from roadpred.models.successor_small import NumpyScorer
    except ImportError:
        NumpyScorer = None  # type: ignore[assignment,misc]
    try:
        from roadpred.models.successor_small import ContextRows
    except ImportError:
        ContextRows = None  # type: ignore[assignment,misc]
    small = [(NumpyScorer, "rows", "score"), (ContextRows, "__call__", "features")]
    small = [(cls, attr, name) for cls, attr, name in small if hasattr(cls, attr)]
    saved = [getattr(cls, attr) for cls, attr, _ in small]

    try:
        for rnd in range(3):
            if rnd == 2:
                for name in timed:
                    setattr(model, name, _timed(name, getattr(model, name)))
                for (cls, attr, name), fn in zip(small, saved, strict=True):
                    if timed:
                        setattr(cls, attr, _timed(name, fn))
            for i, tr in enumerate(traces):
                c0 = time.process_time()
                ((cp, _),) = p.match([tr])
                c1 = time.process_time()
                if len(cp):
                    p.forecast(p.windows([cp]), top_k=3)
                c2 = time.process_time()
                if rnd == 2:
                    rows.append((i, len(cp), (c1 - c0) * 1e3, (c2 - c1) * 1e3))
    finally:
        for name in timed:
            model.__dict__.pop(name, None)  # the instance's wrapper: the class's method again
        for (cls, attr, _), fn in zip(small, saved, strict=True):
            setattr(cls, attr, fn)
    worst = sorted(rows, key=lambda r: -r[3])[:5]
    n_fc = max(sum(1 for r in rows if r[1]), 1)
    steps: dict[str, Any] = {}
    if timed and sizes:
        steps = {
            "calls_per_forecast": round(len(sizes) / n_fc, 2),
            "paths_per_call_mean": round(sum(s[0] for s in sizes) / len(sizes), 2),
            "candidates_per_call_mean": round(sum(s[1] for s in sizes) / len(sizes), 2),
            **{f"{k}_ms_per_forecast": round(sum(v) / n_fc * 1e3, 3) for k, v in inner.items()},
        }
    return {
        "traces": len(rows),
        "match_ms_mean": round(sum(r[2] for r in rows) / len(rows), 3),
        "forecast_ms_mean": round(sum(r[3] for r in rows) / len(rows), 3),
        **({"forecast_steps": steps} if steps else {}),
        "cpath_len_mean": round(sum(r[1] for r in rows) / len(rows), 1),
        "first_trace": {"cpath_len": rows[0][1], "match_ms": round(rows[0][2], 3),
                        "forecast_ms": round(rows[0][3], 3)},
        "costliest_forecasts": [
            {"trace": i, "cpath_len": n_cp, "match_ms": round(a, 3), "forecast_ms": round(b, 3)}
            for i, n_cp, a, b in worst
        ],
    }  # fmt: skip


#: the part that ``--cprofile-of`` names, where its name is not the part's
_PROFILED = {"cold": "forecast, context cache emptied first"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--helsinki", action="store_true", help="sample on the built-in network")
    ap.add_argument("--repeat", type=int, default=300)
    ap.add_argument("--cprofile", type=int, default=0, help="profile N ASGI calls")
    ap.add_argument(
        "--cprofile-of",
        choices=("asgi", "forecast", "cold"),
        default="asgi",
        help="what --cprofile profiles: the ASGI request (default), Predictor.forecast, or the"
        " forecast with the context cache emptied first (cold)",
    )
    ap.add_argument(
        "--cprofile-sort",
        choices=("cumulative", "tottime"),
        default="cumulative",
        help="the order of --cprofile's table (default cumulative)",
    )
    ap.add_argument("--run", type=Path, default=None, help="a run directory (roadpred train)")
    ap.add_argument("--network", type=Path, default=None, help="the run's network directory")
    ap.add_argument("--trips", type=Path, default=None, help="GPS trips (with --run)")
    ap.add_argument("--sample", type=Path, default=None, help="where the sample is (built)")
    ap.add_argument(
        "--per-trace",
        type=int,
        default=0,
        help="also the CPU of match and forecast per trace over bench_serve.py's first N traces"
        " (--traces N there; the third pass, so every context was seen before), and the"
        " successor model's features / score calls within those forecasts",
    )
    ap.add_argument("--out", type=Path, default=None, help="write the figures as JSON")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(1)
    from fastapi.responses import JSONResponse

    from roadpred.serve.app import PredictRequest, ServeConfig, create_app
    from roadpred.serve.predictor import Predictor
    from roadpred.serve.sample import build_sample_run

    net = None
    if args.helsinki:
        from roadpred.network import default_network

        net = default_network()
    if args.run is not None:
        if args.network is None or args.trips is None:
            raise SystemExit("--run needs --network and --trips")
        run_dir, network_dir, trips_path = args.run, args.network, args.trips
    else:
        root = args.sample
        if root is None:  # keyed by the formats, as bench_serve.py's
            from roadpred.serve.sample import sample_format

            name = "roadpred-bench-serve" + ("-helsinki" if args.helsinki else "") + "-"
            root = Path(tempfile.gettempdir()) / (name + sample_format())
        s = build_sample_run(root, network=net, vehicles=20 if args.helsinki else 8)
        run_dir, network_dir, trips_path = s.run_dir, s.network_dir, s.trips
    trips = pd.read_parquet(trips_path)
    sizes = trips.groupby("trip_id").size()
    trip = trips[trips["trip_id"] == sizes[sizes >= 20].index[0]].iloc[:20]
    pts = [{"lon": a, "lat": b} for a, b in zip(trip["lon"], trip["lat"], strict=True)]
    body = json.dumps({"points": pts}).encode()

    p = Predictor(run_dir, network=network_dir)
    app = create_app(p, ServeConfig())
    req = PredictRequest.model_validate_json(body)
    trace = ([f.lon for f in req.points], [f.lat for f in req.points], None)
    ((cp, _),) = p.match([trace])
    src = p.windows([cp])
    (conts,) = p.forecast(src, top_k=3)

    def respond() -> object:
        out = {
            "cpath": p.edge_ids(cp.tolist()),
            "status": ["matched"] * len(pts),
            "continuations": [
                {"segments": p.edge_ids(c.segments), "probability": round(c.probability, 6)}
                for c in conts
            ],
            "model": p.model_name,
            "l_in": p.l_in,
            "l_out": p.l_out,
        }
        return JSONResponse(out).body

    r = args.repeat
    from roadpred import decode

    f, kw = p.filt, {"l_out": p.l_out}
    parts: dict[str, Callable[[], object]] = {
        "parse": lambda: PredictRequest.model_validate_json(body),
        "match": lambda: p.match([trace]),
        "forecast": lambda: p.forecast(src, top_k=3),
        "respond": respond,
        "asgi": _asgi_call(app, body),
        "decode.predict (greedy top-1)": lambda: decode.predict(
            p.model, src, filt=f, beam=1, top_k=1, **kw
        ),
        "decode.predict_topk (width-3 beams)": lambda: decode.predict_topk(
            p.model, src, k=3, filt=f, **kw
        ),
    }
    clear = getattr(p.model, "clear_context_cache", None)
    if clear is not None:  # the Markov chain's per-context cache: the first time a context comes

        def cold() -> object:
            clear()
            return p.forecast(src, top_k=3)

        parts["forecast, context cache emptied first"] = cold
    if hasattr(decode, "predict_with_topk"):
        parts["decode.predict_with_topk (both, one search)"] = lambda: decode.predict_with_topk(
            p.model, src, k=3, filt=f, beam=1, **kw
        )
    out: dict[str, Any] = {"loadavg_1m": os.getloadavg()[0], "repeat": r}
    out["cpu_ms"] = _cpu_ms(parts, r)
    if args.per_trace:
        out["per_trace"] = _per_trace(p, trips, args.per_trace)
    out["loadavg_1m_end"] = os.getloadavg()[0]
    print(json.dumps(out, indent=2))
    if args.out:
        args.out.write_text(json.dumps(out, indent=2))
    if args.cprofile:
        prof = cProfile.Profile()
        prof.enable()
        for _ in range(args.cprofile):
            parts[_PROFILED.get(args.cprofile_of, args.cprofile_of)]()
        prof.disable()
        pstats.Stats(prof).sort_stats(args.cprofile_sort).print_stats(45)


if __name__ == "__main__":
    main()
