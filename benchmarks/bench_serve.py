"""Serving latency and throughput on loopback: ``roadpred serve`` in a subprocess, a load
generator (bounded request counts) in this one.

Measures: p50/p99 and throughput of ``POST /v1/predict`` with a 20-point trace (match +
L_out-segment top-k prediction) at concurrency 1 and 8, for each ``--workers`` count in the same
run (the load generator's own CPU per request beside the server's: both share the machine's
cores); p50 of one new fix for a live vehicle (per worker count: with 2 workers half the
vehicle requests are forwarded to the other worker); windows/s of
``POST /v1/predict/batch``; the server's memory growth for 1,000 vehicles x 10 fixes, with the
LRU above and below 1,000 vehicles. The machine may be shared: the server's CPU time per
request is reported beside the wall-clock figures, and the load average with them.

The ``/v1/predict`` load generator (``--client``): ``raw`` (default) is a plain asyncio HTTP/1.1
client, one keep-alive connection per closed-loop client, sending the request's bytes built once
and reading each response by its ``Content-Length`` (status 200 checked on every response, the
JSON parsed and checked on every 20th); ``httpx`` is ``httpx.AsyncClient``. Both are real HTTP
requests over loopback to the uvicorn server; they share the machine's cores with it, so each
one's CPU per request is reported (``client_cpu_ms``): httpx's (2-3.5 ms measured) is more
than the server's whole request, the raw client's ~0.2 ms (docs/benchmarks.md).

    .venv/bin/python benchmarks/bench_serve.py               # the sample deployment (grid)
    .venv/bin/python benchmarks/bench_serve.py --helsinki    # the same on the built-in network
    .venv/bin/python benchmarks/bench_serve.py --run RUN --network NET   # a run of yours
    .venv/bin/python benchmarks/bench_serve.py --workers 1,2 --requests 2000  # the figures
    .venv/bin/python benchmarks/bench_serve.py --client httpx   # the httpx load generator
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` (its threads included)."""
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


class Server:
    def __init__(self, run: Path, network: Path, *extra: str) -> None:
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        cmd = [sys.executable, "-m", "roadpred", "serve", str(run), "--network", str(network)]
        cmd += ["--port", str(self.port), *extra]
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        self.proc = subprocess.Popen(cmd, env=env)
        deadline = time.monotonic() + 120
        while True:
            try:
                if httpx.get(self.url + "/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline or self.proc.poll() is not None:
                raise RuntimeError("server did not start")
            time.sleep(0.2)
        # With --workers, wait until every worker answers (fresh connections reach any of them).
        n = int(extra[extra.index("--workers") + 1]) if "--workers" in extra else 1
        seen: set[str] = set()
        while n > 1 and len(seen) < n:
            if time.monotonic() > deadline:
                raise RuntimeError(f"only workers {sorted(seen)} of {n} answered")
            seen.add(httpx.get(self.url + "/healthz", timeout=5).headers["x-roadpred-worker"])

    def pids(self) -> list[int]:
        """The server's processes: the parent and, with --workers, its worker children."""
        kids = Path(f"/proc/{self.proc.pid}/task/{self.proc.pid}/children")
        found = [int(x) for x in kids.read_text().split()] if kids.exists() else []
        return [self.proc.pid, *found]

    def cpu(self) -> float:
        return sum(_cpu_s(p) for p in self.pids())

    def rss(self) -> float:
        return _rss_mib(self.proc.pid)

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(20)


def _pct(xs: list[float]) -> dict[str, float]:
    a = np.array(xs) * 1000
    return {
        "p50_ms": round(float(np.percentile(a, 50)), 2),
        "p99_ms": round(float(np.percentile(a, 99)), 2),
    }


Load = tuple[list[float], dict[str, int]]


async def _load(url: str, bodies: list[dict], n: int, conc: int) -> Load:
    """``n`` requests from ``conc`` closed-loop httpx clients (one ``AsyncClient``, its pool),
    client ``j``'s request ``i`` the body ``(i + j) % len(bodies)``: the latencies, and how many
    requests each worker answered (its ``x-roadpred-worker`` header)."""
    lat: list[float] = []
    by_worker: dict[str, int] = {}
    async with httpx.AsyncClient(base_url=url, timeout=30) as c:

        async def worker(k: int, j: int) -> None:
            for i in range(k):
                t0 = time.perf_counter()
                r = await c.post("/v1/predict", json=bodies[(i + j) % len(bodies)])
                lat.append(time.perf_counter() - t0)
                r.raise_for_status()
                w = r.headers.get("x-roadpred-worker", "?")
                by_worker[w] = by_worker.get(w, 0) + 1

        for i in range(10):  # warm-up
            (await c.post("/v1/predict", json=bodies[i % len(bodies)])).raise_for_status()
        await asyncio.gather(*[worker(n // conc, j) for j in range(conc)])
    return lat, by_worker


#: the raw client parses and checks the JSON of every this many responses
CHECK_EVERY = 20


async def _raw_exchange(
    reader: asyncio.StreamReader, writer: asyncio.StreamWriter, request: bytes, check: bool
) -> str:
    """Send one pre-built HTTP/1.1 request and read its response (status 200, a
    ``Content-Length`` body; with ``check`` the body must be the JSON of a prediction); the
    worker that answered (``x-roadpred-worker``, ``?`` if none)."""
    writer.write(request)
    head = await reader.readuntil(b"\r\n\r\n")
    lines = head.split(b"\r\n")
    status = lines[0].split(b" ", 2)
    length, worker = None, "?"
    for line in lines[1:]:
        name, _, value = line.partition(b":")
        name = name.strip().lower()
        if name == b"content-length":
            length = int(value)
        elif name == b"x-roadpred-worker":
            worker = value.strip().decode()
    if length is None:
        raise RuntimeError(f"response without Content-Length: {head!r}")
    data = await reader.readexactly(length)
    if len(status) < 2 or status[1] != b"200":
        raise RuntimeError(f"HTTP {lines[0]!r}: {data[:200]!r}")
    if check and "continuations" not in json.loads(data):
        raise RuntimeError(f"not a prediction: {data[:200]!r}")
    return worker


async def _raw_load(url: str, bodies: list[dict], n: int, conc: int) -> Load:
    """``n`` requests from ``conc`` closed-loop raw HTTP/1.1 clients, each on its own
    keep-alive connection (see the module docstring); the bodies and what it returns as
    :func:`_load`'s."""
    host, port = url.removeprefix("http://").rsplit(":", 1)
    requests = []
    for body in bodies:
        payload = json.dumps(body).encode()
        requests.append(
            (
                f"POST /v1/predict HTTP/1.1\r\nhost: {host}:{port}\r\n"
                f"content-type: application/json\r\ncontent-length: {len(payload)}\r\n\r\n"
            ).encode()
            + payload
        )
    lat: list[float] = []
    by_worker: dict[str, int] = {}

    async def worker(k: int, j: int) -> None:
        reader, writer = await asyncio.open_connection(host, int(port))
        try:
            for i in range(k):
                req = requests[(i + j) % len(requests)]
                t0 = time.perf_counter()
                w = await _raw_exchange(reader, writer, req, i % CHECK_EVERY == 0)
                lat.append(time.perf_counter() - t0)
                by_worker[w] = by_worker.get(w, 0) + 1
        finally:
            writer.close()

    await asyncio.wait_for(worker(10, 0), 60)  # warm-up
    del lat[:]
    by_worker.clear()
    # one bound for the whole run (a timer per request would cost the client CPU)
    await asyncio.wait_for(asyncio.gather(*[worker(n // conc, j) for j in range(conc)]), 60 + n)
    return lat, by_worker


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--run", type=Path)
    ap.add_argument("--network", type=Path)
    ap.add_argument("--trips", type=Path, help="GPS trips to take traces from")
    ap.add_argument("--helsinki", action="store_true", help="sample on the built-in network")
    ap.add_argument("--requests", type=int, default=400)
    ap.add_argument("--workers", default="1", help="worker counts to measure, e.g. 1,2")
    ap.add_argument("--no-fleet", action="store_true", help="skip the 2 x 1,000-vehicle phase")
    ap.add_argument(
        "--traces",
        type=int,
        default=1,
        help="/v1/predict cycles over this many different 20-point traces (default 1: the first"
        " trip's first 20 points, every request the same)",
    )
    ap.add_argument(
        "--client",
        choices=("raw", "httpx"),
        default="raw",
        help="the /v1/predict load generator (default raw: see above)",
    )
    ap.add_argument("--out", type=Path, default=None, help="write the figures as JSON")
    args = ap.parse_args()
    if args.run is None:
        from roadpred.serve.sample import build_sample_run, sample_format

        net = None
        if args.helsinki:
            from roadpred.network import default_network

            net = default_network()
        # keyed by the formats: a sample of an older roadpred is never reused (nor deleted)
        name = "roadpred-bench-serve" + ("-helsinki" if args.helsinki else "") + "-"
        s = build_sample_run(
            Path(tempfile.gettempdir()) / (name + sample_format()),
            network=net,
            vehicles=20 if args.helsinki else 8,
        )
        args.run, args.network, args.trips = s.run_dir, s.network_dir, s.trips
    trips = pd.read_parquet(args.trips)
    bodies = _traces(trips, args.traces)
    fixes = [{"lon": a, "lat": b} for a, b in zip(trips["lon"], trips["lat"], strict=True)]
    out: dict[str, object] = {
        "cpu_count": os.cpu_count(),
        "loadavg_1m": os.getloadavg()[0],
        "client": args.client,
        "traces": len(bodies),
    }

    for w in [int(x) for x in args.workers.split(",")]:
        more = ["--workers", str(w)] if w != 1 else []  # (a checkout without --workers runs too)
        srv = Server(args.run, args.network, "--max-vehicles", "100000", *more)
        tag = f"w{w}_"
        try:
            for conc in (1, 8):
                cpu0, own0, t0 = srv.cpu(), time.process_time(), time.perf_counter()
                load = _raw_load if args.client == "raw" else _load
                lat, by_worker = asyncio.run(load(srv.url, bodies, args.requests, conc))
                wall = time.perf_counter() - t0
                n_req = len(lat) + 10
                out[f"{tag}predict_c{conc}"] = {
                    **_pct(lat),
                    "n": len(lat),
                    "req_per_s": round(n_req / wall),
                    "server_cpu_ms": round((srv.cpu() - cpu0) / n_req * 1000, 2),
                    "client_cpu_ms": round((time.process_time() - own0) / n_req * 1000, 2),
                    "requests_by_worker": dict(sorted(by_worker.items())),
                }
            with httpx.Client(base_url=srv.url, timeout=30) as c:
                lat = []
                cpu0 = srv.cpu()
                for i in range(500):
                    t0 = time.perf_counter()
                    vid = f"bench-{i % 4}"  # 4 vehicles: with 2 workers, on both of them
                    c.post(f"/v1/vehicles/{vid}/fixes", json={"fixes": [fixes[i % len(fixes)]]})
                    lat.append(time.perf_counter() - t0)
                cpu_ms = (srv.cpu() - cpu0) / len(lat) * 1000
                out[f"{tag}live_fix"] = {
                    **_pct(lat),
                    "n": len(lat),
                    "server_cpu_ms": round(cpu_ms, 2),
                }
                if w != 1:
                    continue
                wins = {"windows": _windows(args.run, 5000), "top_k": 1}
                first = {"windows": wins["windows"][:100]}
                c.post("/v1/predict/batch", json=first).raise_for_status()
                t0, cpu0 = time.perf_counter(), srv.cpu()
                for _ in range(3):
                    c.post("/v1/predict/batch", json=wins).raise_for_status()
                out["batch_windows_per_s"] = round(3 * 5000 / (time.perf_counter() - t0))
                out["batch_windows_per_server_cpu_s"] = round(3 * 5000 / (srv.cpu() - cpu0))
        finally:
            srv.close()
    # a fresh server per case: earlier phases leave freed heap behind
    for lru in () if args.no_fleet else (100_000, 200):
        srv = Server(args.run, args.network, "--max-vehicles", str(lru))
        try:
            with httpx.Client(base_url=srv.url, timeout=30) as c:
                out[f"fleet_max_vehicles_{lru}"] = _fleet(c, srv, fixes)
        finally:
            srv.close()
    out["loadavg_1m_end"] = os.getloadavg()[0]
    print(json.dumps(out, indent=2))
    if args.out:
        args.out.write_text(json.dumps(out, indent=2))


def _traces(trips: pd.DataFrame, n: int) -> list[dict]:
    """``n`` request bodies of 20 consecutive points: the trips of >= 20 points by id, each
    cut into 20-point pieces, the first ``n`` of those pieces (fewer if there are not so many)."""
    if n < 1:
        raise SystemExit(f"--traces {n}: must be >= 1")
    bodies = []
    for _, g in trips.groupby("trip_id"):
        for i in range(0, len(g) - 19, 20):
            piece = g.iloc[i : i + 20]
            pts = zip(piece["lon"], piece["lat"], strict=True)
            bodies.append({"points": [{"lon": a, "lat": b} for a, b in pts]})
            if len(bodies) == n:
                return bodies
    if not bodies:
        raise SystemExit("no trip of >= 20 points")
    return bodies


def _windows(run: Path, n: int) -> list[list[int]]:
    """``n`` real input windows (external ids) of the run's dataset, cycled if fewer."""
    from roadpred.train import load_run

    r = load_run(run)
    src = np.concatenate([r.dataset.part(p)[0] for p in ("test", "val", "train")])
    ids = r.dataset.graph.edge_id[src[np.arange(n) % len(src)]]
    return ids.tolist()  # type: ignore[no-any-return]


def _fleet(c: httpx.Client, srv: Server, fixes: list[dict[str, float]]) -> dict[str, object]:
    """Two rounds of 1,000 new vehicles fed 10 fixes each (round-robin, one fix per request):
    the server's RSS after a warm-up vehicle, after round 1 and after round 2."""
    for k in range(10):
        c.post("/v1/vehicles/warm-up/fixes", json={"fixes": [fixes[k]]}).raise_for_status()
    rss = [round(srv.rss(), 1)]
    live = []
    for rnd in range(2):
        for k in range(10):
            for v in range(1000):
                f = fixes[(v * 37 + k) % len(fixes)]
                c.post(f"/v1/vehicles/r{rnd}-{v}/fixes", json={"fixes": [f]}).raise_for_status()
        rss.append(round(srv.rss(), 1))
        live.append(c.get("/healthz").json()["live_vehicles"])
    return {"rss_mib": rss, "live_vehicles": live}


if __name__ == "__main__":
    main()
