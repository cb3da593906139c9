"""Several server processes behind one port (``roadpred serve --workers N``).

The parent binds the TCP port, starts ``N`` worker processes (``spawn``; each loads the run
itself and runs a uvicorn server on a private Unix socket) and accepts the TCP connections
itself: each new connection is handed to the next worker in turn (round robin, the socket sent
over a Unix socket pair, :class:`Dealer`), so ``k`` clients get ``k / N`` connections per
worker, whatever their addresses (the kernel's spread over one shared socket, or over one
``SO_REUSEPORT`` socket per worker, put 8 keep-alive clients 8 / 0, 7 / 1 or 2 / 6 on two
workers: docs/benchmarks.md). After the hand-off the worker owns the connection; the parent's
cost is one ``accept`` and one ``sendmsg`` per connection, none per request. The stateless
endpoints (``/v1/predict``, ``/v1/predict/batch``, the map page) are answered by the worker
that holds the connection.

Live vehicles keep their online matching state in one process: vehicle ``id`` belongs to
worker ``crc32(id) % N``, and a worker that receives a ``/v1/vehicles/{id}/...`` request of
another worker's vehicle forwards it, unchanged, over that worker's Unix socket
(:class:`Router`). Every fix of a vehicle therefore reaches the same state, whichever
connection it came on; the price is one local hop for ``(N - 1) / N`` of the vehicle requests.

Limits: each worker holds ``ceil(max_vehicles / N)`` vehicles (its share of the LRU);
``/healthz`` and ``/metrics`` describe the worker that answered (its index is in the
``x-roadpred-worker`` header and the model info); with ``--state sqlite:PATH`` the workers
share one database file (SQLite's own locking), each writing its own vehicles. A worker that
dies stops the whole service (the parent then stops the others and exits with an error); a
worker whose parent is gone stops too (its end of the hand-off socket closes).
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import multiprocessing
import os
import secrets
import signal
import socket
import tempfile
import threading
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from roadpred.matching import MatchConfig
    from roadpred.online import OnlineConfig
    from roadpred.serve.app import ServeConfig

__all__ = ["Dealer", "Router", "listen_socket", "owner_of", "serve_workers"]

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


# --------------------------------------------------------------------------- the hand-off
class Dealer:
    """The parent's acceptor: every connection accepted on ``listener`` is sent to the next of
    ``outs`` in turn (round robin; one ``SOCK_SEQPACKET`` message per connection, its socket as
    ``SCM_RIGHTS``), then closed here. Runs in a thread (:meth:`start`) until :meth:`stop`.
    ``dealt[i]``: connections handed to worker ``i``."""

    def __init__(self, listener: socket.socket, outs: list[socket.socket]) -> None:
        self.listener, self.outs = listener, outs
        self.dealt = [0] * len(outs)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="roadpred-dealer", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)

    @property
    def alive(self) -> bool:
        """Whether the thread still accepts (it ends only by :meth:`stop` or an error)."""
        return self._thread.is_alive()

    def _run(self) -> None:
        import select

        turn = 0
        while not self._stop.is_set():
            ready, _, _ = select.select([self.listener], [], [], 0.2)
            if not ready:
                continue
            try:
                conn, _ = self.listener.accept()
            except OSError as e:  # the client gave up before the accept, or the socket closed
                if e.errno in (errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM):
                    # out of descriptors or memory: wait for connections to close instead of
                    # spinning on a listener that stays readable (as asyncio's servers do)
                    self._stop.wait(0.1)
                continue
            with conn:
                try:
                    socket.send_fds(self.outs[turn], [b"c"], [conn.fileno()])
                except OSError:  # that worker is gone: the parent stops the service
                    continue
            self.dealt[turn] += 1
            turn = (turn + 1) % len(self.outs)


def _serve_handed(server: Any, handed: socket.socket, uds: socket.socket) -> None:
    """Run uvicorn ``server`` on the Unix socket ``uds`` and on every TCP connection the parent
    sends over ``handed`` (:class:`Dealer`): each is served by the protocol uvicorn gives the
    connections it accepts (its HTTP protocol, server state and app state), so it counts in
    uvicorn's connections and shutdown alike. ``handed`` closing (the parent is gone) stops the
    server."""
    import uvicorn

    class _Handed(uvicorn.Server):
        async def startup(self, sockets: list[socket.socket] | None = None) -> None:
            await super().startup(sockets=sockets)
            loop = asyncio.get_running_loop()
            cfg = self.config

            def protocol() -> asyncio.Protocol:
                return cfg.http_protocol_class(  # type: ignore[call-arg]
                    config=cfg, server_state=self.server_state, app_state=self.lifespan.state
                )

            def take() -> None:
                try:
                    msg, fds, _, _ = socket.recv_fds(handed, 16, 16)
                except BlockingIOError:
                    return
                except OSError:
                    msg, fds = b"", []
                if not msg and not fds:  # the parent closed its end
                    loop.remove_reader(handed.fileno())
                    self.should_exit = True
                    return
                for fd in fds:
                    conn = socket.socket(fileno=fd)
                    task = loop.create_task(loop.connect_accepted_socket(protocol, conn))
                    pending.add(task)  # (a task without a reference may be collected)
                    task.add_done_callback(pending.discard)

            pending: set[asyncio.Task[Any]] = set()
            handed.setblocking(False)
            loop.add_reader(handed.fileno(), take)

    _Handed(server).run(sockets=[uds])


# --------------------------------------------------------------------------- the processes
def _worker(
    index: int,
    n_workers: int,
    handed: socket.socket,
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
    _serve_handed(uvicorn.Config(app, log_level="warning", access_log=False), handed, uds)


def listen_socket(host: str, port: int) -> socket.socket:
    """The listening TCP socket of ``host:port`` (``port`` 0: a free one); a port that another
    server holds is refused (``OSError``)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, port))
        sock.listen(2048)
    except OSError:
        sock.close()
        raise
    return sock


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
    listener = listen_socket(config.host, config.port)
    pairs = [socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET) for _ in range(n)]
    dealer = Dealer(listener, [ours for ours, _ in pairs])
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
                args=(i, n, pairs[i][1], uds_socks[i], *shared),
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
            for _, theirs in pairs:  # the workers have their ends
                theirs.close()
            dealer.start()  # connections before a worker is up wait in its hand-off socket
            from multiprocessing.connection import wait

            while not stop["signal"] and dealer.alive and all(p.is_alive() for p in procs):
                wait([p.sentinel for p in procs], timeout=0.5)
        finally:
            dealer.stop()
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
            listener.close()
            for pair in pairs:
                for sock in pair:
                    sock.close()
            for uds in uds_socks:
                uds.close()
    if not stop["signal"]:
        dead = [p.name for p in procs if p.exitcode not in (0, None)]
        what = f"worker {', '.join(dead)}" if dead else "the connection dealer (or a worker)"
        raise SystemExit(f"roadpred serve: {what} stopped; shut down")
