"""Several server processes behind one port (``roadpred serve --workers N``).

The parent binds the TCP port and starts ``N`` worker processes (``spawn``), each a uvicorn
server on its own ``SO_REUSEPORT`` socket of that port on Linux (the kernel spreads the
connections over them; :func:`listen_sockets`), or on one shared socket elsewhere (the kernel
hands each new connection to one of them, as uvicorn's and gunicorn's own workers do), and on a
private Unix socket. Each worker loads the
run itself. The stateless endpoints (``/v1/predict``, ``/v1/predict/batch``, the map page)
are answered by whichever worker accepted the connection.

Live vehicles keep their online matching state in one process: vehicle ``id`` belongs to
worker ``crc32(id) % N``, and a worker that receives a ``/v1/vehicles/{id}/...`` request of
another worker's vehicle forwards it, unchanged, over that worker's Unix socket
(:class:`Router`). Every fix of a vehicle therefore reaches the same state, whichever
connection it came on; the price is one local hop for ``(N - 1) / N`` of the vehicle requests.

Limits: each worker holds ``ceil(max_vehicles / N)`` vehicles (its share of the LRU);
``/healthz`` and ``/metrics`` describe the worker that answered (its index is in the
``x-roadpred-worker`` header and the model info); with ``--state sqlite:PATH`` the workers
share one database file (SQLite's own locking), each writing its own vehicles. A worker that
dies stops the whole service (the parent then stops the others and exits with an error).
"""

from __future__ import annotations

import asyncio
import contextlib
import multiprocessing
import os
import secrets
import signal
import socket
import sys
import tempfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from roadpred.matching import MatchConfig
    from roadpred.online import OnlineConfig
    from roadpred.serve.app import ServeConfig

__all__ = ["Router", "listen_sockets", "owner_of", "serve_workers"]

#: The header that marks a request forwarded by another worker (its value: the deployment's
#: random secret, so that a client cannot make a worker take a vehicle that is not its own).
FORWARD_HEADER = b"x-roadpred-forwarded"
VEHICLES_PREFIX = "/v1/vehicles/"


def owner_of(vehicle_id: str, n_workers: int) -> int:
    """The worker that keeps vehicle ``vehicle_id`` (stable across processes and restarts)."""
    return zlib.crc32(vehicle_id.encode()) % n_workers


@dataclass
class Router:
    """Where a worker's vehicle requests go: this worker (``index``) or another one.

    Forwarding is a minimal HTTP/1.1 exchange over a pooled Unix-socket connection, written
    here rather than taken from an HTTP client library: the server has no runtime HTTP client
    dependency, the peer is always our own uvicorn (whose responses carry ``content-length``),
    and a client library's per-request cost (~1 ms for httpx) would be most of the hop.
    """

    index: int
    n_workers: int
    sockets: list[str]
    secret: str
    _pool: dict[int, list[tuple[asyncio.StreamReader, asyncio.StreamWriter]]] = field(
        default_factory=dict
    )

    def owner(self, path: str) -> int | None:
        """The owning worker of a vehicle path, or None for any other path."""
        if not path.startswith(VEHICLES_PREFIX):
            return None
        vid = path[len(VEHICLES_PREFIX) :].split("/", 1)[0]
        return owner_of(vid, self.n_workers)

    def is_forwarded(self, headers: list[tuple[bytes, bytes]]) -> bool:
        want = self.secret.encode()
        return any(k == FORWARD_HEADER and secrets.compare_digest(v, want) for k, v in headers)

    async def forward(
        self, owner: int, scope: dict[str, Any], body: bytes
    ) -> tuple[int, list[tuple[bytes, bytes]], bytes]:
        """Send the request to worker ``owner``; its ``(status, headers, body)``."""
        target = scope["raw_path"] if scope.get("raw_path") else scope["path"].encode()
        if scope.get("query_string"):
            target += b"?" + scope["query_string"]
        skip = {b"host", b"content-length", b"connection", b"transfer-encoding", FORWARD_HEADER}
        head = [f"{scope['method']} ".encode() + target + b" HTTP/1.1", b"host: worker"]
        head += [k + b": " + v for k, v in scope["headers"] if k.lower() not in skip]
        head += [
            FORWARD_HEADER + b": " + self.secret.encode(),
            f"content-length: {len(body)}".encode(),
        ]
        request = b"\r\n".join(head) + b"\r\n\r\n" + body
        for attempt in range(2):  # a pooled connection the peer closed: retry once on a new one
            conn = self._take(owner) if attempt == 0 else None
            if conn is None:
                conn = await asyncio.open_unix_connection(self.sockets[owner])
            reader, writer = conn
            try:
                writer.write(request)
                await writer.drain()
                status, headers, payload, keep = await _read_response(reader)
            except (ConnectionError, asyncio.IncompleteReadError, OSError):
                writer.close()
                if attempt == 1:
                    raise
                continue
            if keep:
                self._pool.setdefault(owner, []).append(conn)
            else:
                writer.close()
            return status, headers, payload
        raise ConnectionError("unreachable")  # pragma: no cover (the loop returns or raises)

    def _take(self, owner: int) -> tuple[asyncio.StreamReader, asyncio.StreamWriter] | None:
        pool = self._pool.get(owner)
        return pool.pop() if pool else None


async def _read_response(
    reader: asyncio.StreamReader,
) -> tuple[int, list[tuple[bytes, bytes]], bytes, bool]:
    head = await reader.readuntil(b"\r\n\r\n")
    lines = head.split(b"\r\n")
    status = int(lines[0].split(b" ", 2)[1])
    headers: list[tuple[bytes, bytes]] = []
    length, keep = 0, True
    for line in lines[1:]:
        if not line:
            continue
        k, _, v = line.partition(b":")
        k, v = k.strip().lower(), v.strip()
        if k == b"content-length":
            length = int(v)
        elif k == b"connection" and v.lower() == b"close":
            keep = False
        if k not in (b"content-length", b"connection", b"date", b"server"):
            headers.append((k, v))
    payload = await reader.readexactly(length) if length else b""
    return status, headers, payload, keep


# --------------------------------------------------------------------------- the processes
def _worker(
    index: int,
    n_workers: int,
    sock: socket.socket,
    uds: socket.socket,
    uds_paths: list[str],
    secret: str,
    run: Path,
    network: Path | None,
    config: ServeConfig,
    online: OnlineConfig,
    match: MatchConfig,
) -> None:
    import dataclasses

    import torch
    import uvicorn

    from roadpred.serve.app import create_app
    from roadpred.serve.predictor import Predictor

    torch.set_num_threads(config.torch_threads)
    share = -(-config.max_vehicles // n_workers)
    cfg = dataclasses.replace(config, max_vehicles=share)
    pred = Predictor(run, network=network, match=match, online=online, beam=config.beam)
    router = Router(index, n_workers, uds_paths, secret)
    app = create_app(pred, cfg, router=router)
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", access_log=False))
    server.run(sockets=[sock, uds])


def listen_sockets(host: str, port: int, n: int) -> list[socket.socket]:
    """Listening TCP sockets on ``host:port`` for ``n`` workers: on Linux one per worker, bound
    with ``SO_REUSEPORT`` (the kernel spreads new connections over them by their addresses'
    hash, so a handful of keep-alive clients does not all land on the worker that happened to
    be awake, as with one shared socket); elsewhere, or for one worker, one socket they share.
    ``port`` 0 takes a free port. A port that another server holds is refused (``OSError``)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    per_worker = n > 1 and sys.platform.startswith("linux") and hasattr(socket, "SO_REUSEPORT")
    if per_worker:
        # A plain bind first: it fails ("address in use") where another server holds the port,
        # also one whose sockets are SO_REUSEPORT, which the group's binds would silently join.
        with socket.socket(family, socket.SOCK_STREAM) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            probe.bind((host, port))
            port = probe.getsockname()[1]
    socks: list[socket.socket] = []
    try:
        for _ in range(n if per_worker else 1):
            sock = socket.socket(family, socket.SOCK_STREAM)
            socks.append(sock)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if per_worker:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            sock.bind((host, port))
            sock.listen(2048)
            sock.set_inheritable(True)
    except OSError:
        for sock in socks:
            sock.close()
        raise
    return socks


def serve_workers(
    run: Path,
    network: Path | None,
    *,
    config: ServeConfig,
    online: OnlineConfig,
    match: MatchConfig,
) -> None:
    """Run ``config.workers`` server processes on ``config.host:config.port`` until
    interrupted (SIGINT/SIGTERM) or until a worker dies (then raise ``SystemExit(1)``)."""
    n = config.workers
    socks = listen_sockets(config.host, config.port, n)
    secret = secrets.token_hex(16)
    ctx = multiprocessing.get_context("spawn")
    with tempfile.TemporaryDirectory(prefix="roadpred-serve-") as tmp:
        uds_paths = [str(Path(tmp) / f"w{i}.sock") for i in range(n)]
        # The parent binds every worker's Unix socket before any worker starts: a worker
        # that is up first may forward a vehicle request to a peer still loading its run,
        # and the connection then waits in that socket's backlog instead of failing.
        uds_socks = []
        for path in uds_paths:
            uds = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            uds.bind(path)
            uds.listen(128)
            uds.set_inheritable(True)
            uds_socks.append(uds)
        shared = (uds_paths, secret, run, network, config, online, match)
        procs = [
            ctx.Process(
                target=_worker,
                args=(i, n, socks[i % len(socks)], uds_socks[i], *shared),
                name=f"roadpred-serve-{i}",
            )
            for i in range(n)
        ]
        stop = {"signal": 0}

        def _stop(signum: int, _frame: object) -> None:
            stop["signal"] = signum

        old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            for p in procs:
                p.start()
            from multiprocessing.connection import wait

            while not stop["signal"] and all(p.is_alive() for p in procs):
                wait([p.sentinel for p in procs], timeout=0.5)
        finally:
            for p in procs:
                if p.is_alive() and p.pid is not None:
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(p.pid, signal.SIGTERM)
            for p in procs:
                p.join(20)
                if p.is_alive():
                    p.kill()
                    p.join()
            for s, h in old.items():
                signal.signal(s, h)
            for sock in socks:
                sock.close()
            for uds in uds_socks:
                uds.close()
    if not stop["signal"]:
        dead = [p.name for p in procs if p.exitcode not in (0, None)]
        raise SystemExit(f"roadpred serve: worker {', '.join(dead) or '?'} stopped; shut down")
