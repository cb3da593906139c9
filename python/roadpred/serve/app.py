"""The HTTP API (FastAPI): prediction from a trace, batch prediction of windows, live vehicles
with online matching, health, Prometheus metrics and the map page at ``/``.

Bad input never gives a 5xx: request bodies are pydantic models (422 naming the field), bodies
and traces have size limits (413 / 422), no request names a file, and with a token every
request but ``/healthz`` must carry ``Authorization: Bearer TOKEN``.

The endpoints are ``async``: their work is CPU-bound and short, and running it on the event
loop in arrival order keeps the tail latency under concurrency lower than a thread pool
contending for the GIL. Responses of the hot endpoints are built as plain JSON (their models
document the schema; validating our own output again would cost more than the JSON itself),
and the guard (token, metrics, routing of live vehicles between workers) is a plain ASGI
middleware rather than Starlette's ``BaseHTTPMiddleware``, which runs each request through an
extra task and memory stream.

With ``--workers N`` (:mod:`roadpred.serve.workers`) each worker runs this app; a live
vehicle's requests are forwarded to the worker that keeps it.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import secrets
import time
from dataclasses import dataclass
from importlib.resources import files
from typing import TYPE_CHECKING, Annotated, Any, Literal, TypeVar

from fastapi import FastAPI, HTTPException, Path, Query, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from roadpred import __version__
from roadpred._errors import RoadpredError
from roadpred.config import check, option
from roadpred.serve.state import VehicleStore

if TYPE_CHECKING:
    from collections.abc import AsyncIterator

    from starlette.types import ASGIApp, Message, Receive, Scope, Send

    from roadpred.serve.predictor import Continuation, Predictor
    from roadpred.serve.workers import Router

__all__ = ["ServeConfig", "create_app"]


@dataclass
class ServeConfig:
    """Options of ``roadpred serve``."""

    host: str = option("127.0.0.1", "address to bind; any but loopback needs --token")
    port: int = option(8000, "TCP port")
    token: str | None = option(
        None, "bearer token every request must carry (env ROADPRED_TOKEN); needed off loopback"
    )
    max_points: int = option(2000, "most GPS points in one trace / one fixes request")
    max_windows: int = option(20000, "most windows in one /v1/predict/batch request")
    max_body_bytes: int = option(4_000_000, "largest request body (bytes)")
    top_k: int = option(3, "default number of continuations returned")
    max_top_k: int = option(10, "largest top_k a request may ask for")
    max_vehicles: int = option(10000, "live vehicles kept (least recently updated dropped)")
    vehicle_ttl_s: float = option(3600.0, "drop a vehicle this long after its last fix (s)")
    state: str | None = option(None, "keep live vehicles across restarts: sqlite:PATH")
    workers: int = option(
        1, "server processes on the port; a live vehicle's requests go to one of them (by id)"
    )
    torch_threads: int = option(1, "torch threads of the server (1: best latency, shared cores)")
    beam: int = option(1, "beam width of the top-1 continuation (as roadpred evaluate --beam)")

    def validate(self) -> None:
        check(0 < self.port < 65536, "port", self.port, "must be in 1..65535")
        check(self.max_points >= 2, "max_points", self.max_points, ">= 2")
        check(self.max_windows >= 1, "max_windows", self.max_windows, ">= 1")
        check(self.max_body_bytes >= 1024, "max_body_bytes", self.max_body_bytes, ">= 1024")
        check(1 <= self.max_top_k <= 100, "max_top_k", self.max_top_k, "in 1..100")
        check(1 <= self.top_k <= self.max_top_k, "top_k", self.top_k, "in 1..max_top_k")
        check(self.max_vehicles >= 1, "max_vehicles", self.max_vehicles, ">= 1")
        check(self.vehicle_ttl_s > 0, "vehicle_ttl_s", self.vehicle_ttl_s, "> 0")
        check(
            self.state is None or (self.state.startswith("sqlite:") and len(self.state) > 7),
            "state",
            self.state,
            "must be sqlite:PATH",
        )
        check(self.torch_threads >= 1, "torch_threads", self.torch_threads, ">= 1")
        check(self.beam >= 1, "beam", self.beam, ">= 1")
        check(1 <= self.workers <= 64, "workers", self.workers, "in 1..64")
        loopback = self.host in {"127.0.0.1", "localhost", "::1"}
        check(
            loopback or bool(self.token or os.environ.get("ROADPRED_TOKEN")),
            "host",
            self.host,
            "binding beyond loopback needs --token (or ROADPRED_TOKEN)",
        )


# --------------------------------------------------------------------------- request models
class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


Lon = Annotated[float, Field(ge=-180.0, le=180.0, allow_inf_nan=False)]
Lat = Annotated[float, Field(ge=-90.0, le=90.0, allow_inf_nan=False)]
Seconds = Annotated[float, Field(ge=0.0, le=1e11, allow_inf_nan=False)]
SegmentId = Annotated[int, Field(ge=-(2**63), le=2**63 - 1)]
VehicleId = Annotated[str, Path(pattern=r"^[A-Za-z0-9_.:-]{1,64}$")]
TopK = Annotated[int | None, Field(ge=1, le=100)]


class Fix(_Strict):
    """One GPS fix: WGS84 degrees, optional time in seconds (e.g. Unix time)."""

    lon: Lon
    lat: Lat
    t: Seconds | None = None


class PredictRequest(_Strict):
    points: Annotated[list[Fix], Field(min_length=1, max_length=100_000)]
    top_k: TopK = None


class FixesRequest(_Strict):
    fixes: Annotated[list[Fix], Field(min_length=1, max_length=100_000)]


class BatchRequest(_Strict):
    windows: Annotated[
        list[Annotated[list[SegmentId], Field(min_length=1, max_length=1024)]],
        Field(min_length=1, max_length=1_000_000),
    ]
    top_k: TopK = None


# --------------------------------------------------------------------------- response models
class ContinuationOut(BaseModel):
    segments: list[int]
    probability: float


class PredictResponse(BaseModel):
    cpath: list[int] = Field(description="matched segments of the trace's last piece (ids)")
    status: list[str] = Field(description="per point: matched / no_candidate / ...")
    continuations: list[ContinuationOut]
    model: str
    l_in: int
    l_out: int


class BatchResponse(BaseModel):
    predictions: list[list[ContinuationOut]]


class FixesResponse(BaseModel):
    vehicle: str
    accepted: int
    status: list[str]
    n_points: int


class ForecastResponse(BaseModel):
    vehicle: str
    cpath: list[int] = Field(description="current piece: decided segments, then tentative ones")
    decided: int = Field(description="how many leading cpath segments are final")
    continuations: list[ContinuationOut]
    last_fix: Fix | None
    forced: int = Field(description="fixes decided by the lag bound rather than convergence")


class Health(BaseModel):
    status: Literal["ok"]
    model: str
    version: str
    live_vehicles: int


def _validation_error(loc: tuple[str | int, ...], msg: str) -> RequestValidationError:
    return RequestValidationError([{"type": "value_error", "loc": loc, "msg": msg, "input": None}])


_M = TypeVar("_M", bound=BaseModel)


def _parse_body(model: type[_M], raw: bytes, content_type: str | None) -> _M:
    """The JSON body ``raw`` as ``model``, decoded and validated in one pass by pydantic
    (``model_validate_json``: no intermediate Python objects, unlike FastAPI's ``json.loads``
    then validation); errors are FastAPI's 422 with ``loc`` starting at ``body``. (The raw
    JSON of an undecodable body is not echoed.) As FastAPI's body parameters, a body whose
    ``content-type`` is not JSON (``application/json`` or ``application/*+json``) is refused."""
    media = (content_type or "").split(";", 1)[0].strip().lower()
    if not (
        media == "application/json"
        or (media.startswith("application/") and media.endswith("+json"))
    ):
        raise _validation_error(("body",), "the body must be JSON (content-type: application/json)")
    try:
        return model.model_validate_json(raw)
    except ValidationError as e:
        errors: list[dict[str, Any]] = []
        for err in e.errors(include_url=False):
            out: dict[str, Any] = {**err, "loc": ("body", *err["loc"])}
            if out["type"] == "json_invalid":
                out.pop("input", None)
            errors.append(out)
        raise RequestValidationError(errors) from None


def _body_openapi(model: type[BaseModel]) -> tuple[dict[str, Any], dict[str, Any]]:
    """``openapi_extra`` of a route that parses its body with :func:`_parse_body` (the body's
    schema, as FastAPI documents a model parameter), and the schemas it refers to, for the
    document's components."""
    ref = "#/components/schemas/{model}"
    schema = model.model_json_schema(ref_template=ref)
    defs = {**schema.pop("$defs", {}), model.__name__: schema}
    content = {"application/json": {"schema": {"$ref": ref.format(model=model.__name__)}}}
    return {"requestBody": {"content": content, "required": True}}, defs


# --------------------------------------------------------------------------- middleware
class _BodyLimit:
    """Refuse bodies larger than ``limit`` bytes with 413, counting what arrives."""

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for k, v in scope.get("headers", []):
            if k == b"content-length" and (not v.isdigit() or int(v) > self.limit):
                await JSONResponse({"detail": "request body too large"}, 413)(scope, receive, send)
                return
        seen = 0

        async def limited() -> Message:
            nonlocal seen
            msg = await receive()
            seen += len(msg.get("body", b""))
            if seen > self.limit:
                raise _TooLarge
            return msg

        try:
            await self.app(scope, limited, send)
        except _TooLarge:
            await JSONResponse({"detail": "request body too large"}, 413)(scope, receive, send)


class _TooLarge(Exception):
    pass


class _Guard:
    """Bearer token (every path but ``/healthz``), request metrics, and with several workers
    the forwarding of a live vehicle's requests to the worker that keeps it."""

    def __init__(
        self,
        app: ASGIApp,
        *,
        token: str | None,
        requests: Any,
        latency: Any,
        router: Router | None,
    ) -> None:
        self.app, self.token, self.router = app, token, router
        self.requests, self.latency = requests, latency
        self.want = f"Bearer {token}".encode() if token else b""
        worker = b"0" if router is None else str(router.index).encode()
        self.worker_header = (b"x-roadpred-worker", worker)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        method = scope["method"]
        if self.token and scope["path"] != "/healthz":
            got = next((v for k, v in scope["headers"] if k == b"authorization"), b"")
            if not secrets.compare_digest(got, self.want):
                self.requests.labels("auth", method, "401").inc()
                resp = JSONResponse({"detail": "missing or wrong bearer token"}, 401)
                await resp(scope, receive, send)
                return
        r = self.router
        owner = None if r is None else r.owner(scope["path"])
        if (
            r is not None
            and owner is not None
            and owner != r.index
            and not r.is_forwarded(scope["headers"])
        ):
            await self._forward(r, owner, scope, receive, send, start)
            return
        status = ["500"]
        wh = self.worker_header

        async def send_status(msg: Message) -> None:
            if msg["type"] == "http.response.start":
                status[0] = str(msg["status"])
                msg = {**msg, "headers": [*msg.get("headers", []), wh]}
            await send(msg)

        await self.app(scope, receive, send_status)
        route = scope.get("route")
        name = getattr(route, "path", "other")
        self.requests.labels(name, method, status[0]).inc()
        self.latency.labels(name).observe(time.perf_counter() - start)

    async def _forward(
        self, r: Router, owner: int, scope: Scope, receive: Receive, send: Send, start: float
    ) -> None:
        chunks = []
        more = True
        while more:
            msg = await receive()
            chunks.append(msg.get("body", b""))
            more = msg.get("more_body", False)
        try:
            status, headers, body = await r.forward(owner, dict(scope), b"".join(chunks))
        except (OSError, ConnectionError, ValueError) as e:
            status, headers = 503, [(b"content-type", b"application/json")]
            body = json.dumps({"detail": f"worker {owner} is unreachable: {e}"}).encode()
        headers = [*headers, (b"content-length", str(len(body)).encode())]
        await send({"type": "http.response.start", "status": status, "headers": headers})
        await send({"type": "http.response.body", "body": body})
        self.requests.labels("forwarded", scope["method"], str(status)).inc()
        self.latency.labels("forwarded").observe(time.perf_counter() - start)


# --------------------------------------------------------------------------- the app
def create_app(
    predictor: Predictor, config: ServeConfig | None = None, *, router: Router | None = None
) -> FastAPI:
    """The FastAPI application serving ``predictor`` with the limits of ``config``; ``router``
    when it is one of several workers (:mod:`roadpred.serve.workers`)."""
    from prometheus_client import (
        CONTENT_TYPE_LATEST,
        CollectorRegistry,
        Counter,
        Gauge,
        Histogram,
        Info,
        generate_latest,
    )

    cfg = config or ServeConfig()
    cfg.validate()
    p = predictor
    sqlite_path = cfg.state[len("sqlite:") :] if cfg.state else None
    store = VehicleStore(
        p.online,
        max_vehicles=cfg.max_vehicles,
        ttl_s=cfg.vehicle_ttl_s,
        sqlite_path=sqlite_path,
    )
    registry = CollectorRegistry()
    requests = Counter(
        "roadpred_requests", "HTTP requests", ["route", "method", "status"], registry=registry
    )
    latency = Histogram(
        "roadpred_request_seconds",
        "request latency",
        ["route"],
        buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 10),
        registry=registry,
    )
    live = Gauge("roadpred_live_vehicles", "vehicles with state", registry=registry)
    live.set_function(lambda: len(store))
    info = Info("roadpred_model", "the served model", registry=registry)
    info.info(
        {
            "model": p.model_name,
            "version": __version__,
            "run": p.run_dir.name,
            "l_in": str(p.l_in),
            "worker": str(0 if router is None else router.index),
            "workers": str(1 if router is None else router.n_workers),
        }
    )

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        yield
        store.close()

    app = FastAPI(
        lifespan=lifespan,
        title="roadpred",
        version=__version__,
        description="Where does the vehicle go next: map matching + next-segment prediction.",
    )
    app.state.predictor, app.state.store, app.state.config = p, store, cfg

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        # The default handler echoes the input, which may be NaN (not JSON): a 500. Keep only
        # what serialises.
        errors = []
        for e in jsonable_encoder(exc.errors()):
            try:
                json.dumps(e, allow_nan=False)
            except (TypeError, ValueError):
                e = {k: e[k] for k in ("type", "loc", "msg") if k in e}
            errors.append(e)
        return JSONResponse({"detail": errors}, 422)

    @app.exception_handler(RoadpredError)
    async def _bad_value(request: Request, exc: RoadpredError) -> JSONResponse:
        return JSONResponse({"detail": [{"loc": ["body"], "msg": str(exc)}]}, 422)

    def k_of(top_k: int | None, loc: tuple[str | int, ...]) -> int:
        k = cfg.top_k if top_k is None else top_k
        if k > cfg.max_top_k:
            raise _validation_error(loc, f"top_k must be at most {cfg.max_top_k}")
        return k

    def conts(cs: list[Continuation]) -> list[dict[str, Any]]:
        return [
            {"segments": p.edge_ids(c.segments), "probability": round(c.probability, 6)} for c in cs
        ]

    def geojson(history: list[int], cs: list[Continuation], extra: dict[str, Any]) -> Any:
        feats = [
            {
                "type": "Feature",
                "geometry": {"type": "LineString", "coordinates": p.lonlat(s)},
                "properties": {"role": "history", "segment": p.edge_ids([s])[0]},
            }
            for s in history
        ]
        for rank, c in enumerate(cs):
            for s in c.segments.tolist():
                feats.append(
                    {
                        "type": "Feature",
                        "geometry": {"type": "LineString", "coordinates": p.lonlat(s)},
                        "properties": {
                            "role": "prediction",
                            "rank": rank,
                            "probability": round(c.probability, 6),
                            "segment": p.edge_ids([s])[0],
                        },
                    }
                )
        return JSONResponse({"type": "FeatureCollection", "features": feats, **extra})

    def trace_of(fixes: list[Fix], loc: tuple[str, ...]) -> tuple[Any, Any, Any]:
        if len(fixes) > cfg.max_points:
            raise _validation_error(loc, f"at most {cfg.max_points} points per request")
        timed = [f.t is not None for f in fixes]
        if any(timed) and not all(timed):
            raise _validation_error(loc, "give t for every point or for none")
        lon = [f.lon for f in fixes]
        lat = [f.lat for f in fixes]
        return lon, lat, ([f.t for f in fixes] if timed[0] else None)

    # The hot endpoint reads its body itself (_parse_body); its schema is documented as
    # FastAPI documents a model parameter (the fuzzer and /docs use it).
    predict_body, predict_defs = _body_openapi(PredictRequest)

    @app.post("/v1/predict", response_model=PredictResponse, openapi_extra=predict_body)
    async def predict(
        request: Request, format: Literal["json", "geojson"] = "json"
    ) -> JSONResponse:
        """Match a GPS trace and predict the next ``L_out`` segments (top-k, with probabilities)."""
        body = _parse_body(
            PredictRequest, await request.body(), request.headers.get("content-type")
        )
        k = k_of(body.top_k, ("body", "top_k"))
        (res,) = p.predict_traces([trace_of(body.points, ("body", "points"))], top_k=k)
        cps = res.cpath.tolist()
        if format == "geojson":
            return geojson(cps, res.continuations, {"model": p.model_name})
        out = {
            "cpath": p.edge_ids(cps),
            "status": res.status,
            "continuations": conts(res.continuations),
            "model": p.model_name,
            "l_in": p.l_in,
            "l_out": p.l_out,
        }
        return JSONResponse(out)

    @app.post("/v1/predict/batch", response_model=BatchResponse)
    async def predict_batch(body: BatchRequest) -> JSONResponse:
        """Top-k continuations of many segment windows (external ids, each ``L_in`` long)."""
        import numpy as np

        k = k_of(body.top_k, ("body", "top_k"))
        if len(body.windows) > cfg.max_windows:
            raise _validation_error(("body", "windows"), f"at most {cfg.max_windows} windows")
        for i, w in enumerate(body.windows):
            if len(w) != p.l_in:
                raise _validation_error(
                    ("body", "windows", i), f"has {len(w)} segments; the model takes {p.l_in}"
                )
        flat = np.array([s for w in body.windows for s in w], np.int64)
        try:
            src = p.to_dense(flat).reshape(len(body.windows), p.l_in)
        except RoadpredError as e:
            raise _validation_error(("body", "windows"), str(e)) from e
        # Built as plain JSON: validating 5,000 response models again costs more than decoding.
        preds = [
            [
                {"segments": p.edge_ids(c.segments), "probability": round(c.probability, 6)}
                for c in cs
            ]
            for cs in p.forecast(src, top_k=k)
        ]
        return JSONResponse({"predictions": preds})

    @app.post("/v1/vehicles/{vehicle_id}/fixes", response_model=FixesResponse)
    async def add_fixes(vehicle_id: VehicleId, body: FixesRequest) -> JSONResponse:
        """Append fixes to a live vehicle (created on its first fix); one Viterbi step each."""
        lon, lat, t = trace_of(body.fixes, ("body", "fixes"))
        fixes = list(zip(lon, lat, t or [None] * len(lon), strict=True))
        v, status = store.add_fixes(vehicle_id, fixes)
        from roadpred.matching import POINT_STATUS

        names = [POINT_STATUS[s] for s in status]
        out = {
            "vehicle": vehicle_id,
            "accepted": sum(s == "matched" for s in names),
            "status": names,
            "n_points": v.trace.n_points,
        }
        return JSONResponse(out)

    @app.get("/v1/vehicles/{vehicle_id}/forecast", response_model=ForecastResponse)
    async def forecast(
        vehicle_id: VehicleId,
        top_k: Annotated[int | None, Query(ge=1, le=100)] = None,
        format: Literal["json", "geojson"] = "json",
    ) -> JSONResponse:
        """The vehicle's current path and its top-k continuations, from the online state."""
        k = k_of(top_k, ("query", "top_k"))
        v = store.get(vehicle_id)
        if v is None:
            raise HTTPException(404, f"vehicle {vehicle_id!r} is unknown (or expired)")
        with v.lock:
            cp, decided = v.trace.cpath()
            last = v.fixes[-1] if v.fixes else None
            forced = v.trace.forced
        cs = p.forecast(p.windows([cp]), top_k=k)[0] if len(cp) else []
        if format == "geojson":
            return geojson(cp.tolist(), cs, {"vehicle": vehicle_id, "decided": decided})
        out = {
            "vehicle": vehicle_id,
            "cpath": p.edge_ids(cp),
            "decided": decided,
            "continuations": conts(cs),
            "last_fix": None if last is None else {"lon": last[0], "lat": last[1], "t": last[2]},
            "forced": forced,
        }
        return JSONResponse(out)

    @app.delete("/v1/vehicles/{vehicle_id}", status_code=204)
    def delete_vehicle(vehicle_id: VehicleId) -> Response:
        """Forget a vehicle."""
        if not store.delete(vehicle_id):
            raise HTTPException(404, f"vehicle {vehicle_id!r} is unknown")
        return Response(status_code=204)

    @app.get("/v1/network", response_model=None)
    def network_around(
        lon: Annotated[float, Query(ge=-180, le=180, allow_inf_nan=False)],
        lat: Annotated[float, Query(ge=-90, le=90, allow_inf_nan=False)],
        radius_m: Annotated[float, Query(gt=0, le=20_000, allow_inf_nan=False)] = 1500.0,
        limit: Annotated[int, Query(ge=1, le=20_000)] = 5000,
    ) -> JSONResponse:
        """The road segments around a point, as GeoJSON (for the map page)."""
        segs = p.segments_near(lon, lat, radius_m, limit)
        ids = p.edge_ids(segs)
        return JSONResponse(
            {
                "type": "FeatureCollection",
                "features": [
                    {
                        "type": "Feature",
                        "geometry": {"type": "LineString", "coordinates": p.lonlat(s)},
                        "properties": {"segment": i},
                    }
                    for s, i in zip(segs, ids, strict=True)
                ],
            }
        )

    sample_cache: dict[int, Any] = {}

    @app.get("/v1/sample-trip", response_model=None)
    def sample_trip(seed: Annotated[int, Query(ge=0, le=1_000_000)] = 0) -> JSONResponse:
        """A simulated trip on the served network (fixes and true segments) to replay."""
        if seed not in sample_cache:
            if len(sample_cache) >= 8:
                sample_cache.pop(next(iter(sample_cache)))
            sample_cache[seed] = _simulate_trip(p, seed)
        return JSONResponse(sample_cache[seed])

    @app.get("/healthz", response_model=Health)
    def healthz() -> Health:
        return Health(
            status="ok", model=p.model_name, version=__version__, live_vehicles=len(store)
        )

    @app.get("/metrics", response_class=Response)
    def metrics() -> Response:
        """Prometheus metrics: request counts, latency histograms, live vehicles, model."""
        return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)

    static = files("roadpred.serve") / "static"

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def index() -> HTMLResponse:
        return HTMLResponse(static.joinpath("index.html").read_text(encoding="utf-8"))

    app.mount("/static", StaticFiles(directory=str(static)), name="static")

    def openapi() -> dict[str, Any]:  # FastAPI's (cached), with the schemas predict_body names
        schema = FastAPI.openapi(app)
        schemas = schema.setdefault("components", {}).setdefault("schemas", {})
        for name, sub in predict_defs.items():
            schemas.setdefault(name, sub)
        return schema

    app.openapi = openapi  # type: ignore[method-assign]
    # Starlette applies the last added outermost: the body limit first, then the guard.
    app.add_middleware(_Guard, token=cfg.token, requests=requests, latency=latency, router=router)
    app.add_middleware(_BodyLimit, limit=cfg.max_body_bytes)
    return app


def _simulate_trip(p: Predictor, seed: int) -> dict[str, Any]:
    """One simulated trip of at least 20 fixes (or the longest one) for the replay button."""
    from roadpred.simulate import SimConfig, simulate_fleet

    sim = simulate_fleet(
        p.net,
        SimConfig(
            vehicles=1,
            hours=0.25,
            interval_s=10.0,
            trip_minutes=4.0,
            seed=seed,
            outlier_prob=0.0,
            dropout_prob=0.0,
            duplicate_prob=0.0,
        ),
    )
    counts = sim.trips.groupby("trip_id").size()
    long_enough = counts[counts >= 20]
    trip = (long_enough if len(long_enough) else counts.sort_values()).index.to_numpy()[
        -1 if not len(long_enough) else 0
    ]
    fx = sim.trips[sim.trips["trip_id"] == trip]
    t0 = fx["t"].iloc[0]
    path = sim.paths.loc[sim.paths["trip_id"] == trip, "path"].iloc[0]
    return {
        "seed": seed,
        "fixes": [
            {"lon": float(a), "lat": float(b), "t": float((c - t0).total_seconds())}
            for a, b, c in zip(fx["lon"], fx["lat"], fx["t"], strict=True)
            if math.isfinite(a) and math.isfinite(b)
        ],
        "truth": [int(s) for s in path],
    }
