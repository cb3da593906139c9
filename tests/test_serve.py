"""The HTTP API on a real uvicorn server (127.0.0.1), the predict command, limits and state."""

# ruff: noqa: F811  (the fixtures imported from _serving)

from __future__ import annotations

from pathlib import Path

import httpx
import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from _serving import predictor, running, sample  # noqa: F401
from roadpred._errors import ConfigError
from roadpred.cli import app as cli_app
from roadpred.serve.app import ServeConfig, create_app
from roadpred.serve.predictor import Predictor
from roadpred.serve.sample import SampleRun
from roadpred.serve.state import VehicleStore
from roadpred.serve.workers import Dealer


@pytest.fixture(scope="module")
def url(predictor: Predictor):  # type: ignore[no-untyped-def]
    cfg = ServeConfig(max_points=50, max_body_bytes=200_000, max_vehicles=3, max_windows=100)
    with running(create_app(predictor, cfg)) as u:
        yield u


@pytest.fixture(scope="module")
def trip(sample: SampleRun) -> pd.DataFrame:
    trips = pd.read_parquet(sample.trips)
    sizes = trips.groupby("trip_id").size()
    return trips[trips["trip_id"] == sizes[sizes >= 20].index[0]].iloc[:20]


def _points(trip: pd.DataFrame, timed: bool = False) -> list[dict[str, float]]:
    t = (trip["t"] - trip["t"].iloc[0]).dt.total_seconds()
    return [
        {"lon": a, "lat": b, **({"t": c} if timed else {})}
        for a, b, c in zip(trip["lon"], trip["lat"], t, strict=True)
    ]


def test_predict_matches_and_forecasts(url: str, trip: pd.DataFrame, predictor: Predictor) -> None:
    r = httpx.post(f"{url}/v1/predict", json={"points": _points(trip, timed=True), "top_k": 3})
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["model"] == "markov" and out["l_out"] == 4 and len(out["status"]) == 20
    cp = predictor.to_dense(out["cpath"])
    assert len(cp) >= 2 and all(predictor.net.v_idx[cp[:-1]] == predictor.net.u_idx[cp[1:]])
    conts = out["continuations"]
    assert 1 <= len(conts) <= 3
    probs = [c["probability"] for c in conts]
    # The top-1 is the evaluate decoder's (greedy here); the others are beams, best first.
    assert probs[1:] == sorted(probs[1:], reverse=True) and 0 < sum(probs) <= 1 + 1e-6
    for c in conts:  # every continuation is connected to the end of the history
        seq = predictor.to_dense([out["cpath"][-1], *c["segments"]])
        assert all(predictor.net.v_idx[seq[:-1]] == predictor.net.u_idx[seq[1:]])
    g = httpx.post(f"{url}/v1/predict?format=geojson", json={"points": _points(trip)}).json()
    assert g["type"] == "FeatureCollection"
    roles = [f["properties"]["role"] for f in g["features"]]
    assert roles.count("history") == len(out["cpath"]) and "prediction" in roles


def test_the_benchmarks_raw_client_sends_real_checked_requests(
    url: str, trip: pd.DataFrame
) -> None:
    """`benchmarks/bench_serve.py --client raw` (pre-built HTTP/1.1 bytes on keep-alive
    connections): every request is answered 200 and a request the server refuses fails it."""
    import asyncio

    from benchmarks.bench_serve import _raw_load

    lat, by_worker = asyncio.run(_raw_load(url, [{"points": _points(trip)}], 16, 4))
    assert len(lat) == 16 and all(x > 0 for x in lat) and by_worker == {"0": 16}
    with pytest.raises(RuntimeError, match="422"):
        asyncio.run(_raw_load(url, [{"points": []}], 4, 2))


def test_batch_equals_single_predictions(url: str, trip: pd.DataFrame) -> None:
    one = httpx.post(f"{url}/v1/predict", json={"points": _points(trip), "top_k": 2}).json()
    win = one["cpath"][-8:]
    if len(win) < 8:
        pytest.skip("trip too short for a full window")
    r = httpx.post(f"{url}/v1/predict/batch", json={"windows": [win, win], "top_k": 2})
    assert r.status_code == 200, r.text
    preds = r.json()["predictions"]
    assert len(preds) == 2 and preds[0] == preds[1] == one["continuations"]


@pytest.mark.parametrize(
    ("path", "body", "field"),
    [
        ("/v1/predict", {"points": [{"lon": 500.0, "lat": 1.0}]}, "lon"),
        ("/v1/predict", {"points": [{"lon": 1.0, "lat": 1.0, "speed": 3}]}, "speed"),
        ("/v1/predict", {"points": []}, "points"),
        ("/v1/predict", {"points": [{"lon": 1.0, "lat": 1.0}] * 51}, "points"),
        ("/v1/predict", {"points": [{"lon": 1, "lat": 1, "t": 0}, {"lon": 1, "lat": 1}]}, "points"),
        ("/v1/predict", {"points": [{"lon": 1.0, "lat": 1.0}], "top_k": 11}, "top_k"),
        ("/v1/predict/batch", {"windows": [[10, 20]]}, "windows"),
        ("/v1/predict/batch", {"windows": [[7] * 8]}, "windows"),
        ("/v1/vehicles/a%20b/fixes", {"fixes": [{"lon": 1.0, "lat": 1.0}]}, "vehicle_id"),
    ],
)
def test_bad_input_is_422_naming_the_field(url: str, path: str, body: object, field: str) -> None:
    r = httpx.post(url + path, json=body)
    assert r.status_code == 422, r.text
    assert field in r.text


def test_predict_body_is_documented_and_errors_name_the_body(url: str) -> None:
    """/v1/predict parses its body itself (one pydantic pass): the OpenAPI document still gives
    its model (the fuzzer generates from it), and undecodable JSON is a 422 at ``body``."""
    doc = httpx.get(f"{url}/openapi.json").json()
    body = doc["paths"]["/v1/predict"]["post"]["requestBody"]
    assert body["required"] is True
    assert body["content"]["application/json"]["schema"] == {
        "$ref": "#/components/schemas/PredictRequest"
    }
    schemas = doc["components"]["schemas"]
    assert set(schemas["PredictRequest"]["properties"]) == {"points", "top_k"}
    assert schemas["PredictRequest"]["properties"]["points"]["items"] == {
        "$ref": "#/components/schemas/Fix"
    }
    assert "Fix" in schemas
    r = httpx.post(
        f"{url}/v1/predict", content=b'{"points": [', headers={"content-type": "application/json"}
    )
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body"]
    assert "input" not in r.json()["detail"][0]  # the raw body is not echoed
    ok = b'{"points": [{"lon": 1.0, "lat": 1.0}]}'
    for ctype in ("text/plain", None):  # as FastAPI's body parameters: JSON only
        r = httpx.post(
            f"{url}/v1/predict", content=ok, headers={"content-type": ctype} if ctype else {}
        )
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body"], r.text
    r = httpx.post(
        f"{url}/v1/predict", content=ok, headers={"content-type": "application/json; charset=utf-8"}
    )
    assert r.status_code == 200, r.text


def test_limits_nan_and_unknown_routes(url: str) -> None:
    big = b'{"points": [' + b'{"lon": 1.0, "lat": 1.0},' * 20_000 + b"]}"
    r = httpx.post(f"{url}/v1/predict", content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413
    r = httpx.post(
        f"{url}/v1/predict",
        content=b'{"points": [{"lon": NaN, "lat": 1.0}]}',
        headers={"content-type": "application/json"},
    )
    assert r.status_code == 422
    assert httpx.get(f"{url}/v1/vehicles/nobody/forecast").status_code == 404
    assert httpx.get(f"{url}/etc/passwd").status_code == 404
    assert httpx.get(f"{url}/static/../../pyproject.toml").status_code == 404


def test_live_vehicle_follows_the_batch_match(url: str, trip: pd.DataFrame) -> None:
    pts = _points(trip, timed=True)
    for p in pts:
        r = httpx.post(f"{url}/v1/vehicles/car-1/fixes", json={"fixes": [p]})
        assert r.status_code == 200, r.text
    assert r.json()["n_points"] == len(pts)
    fc = httpx.get(f"{url}/v1/vehicles/car-1/forecast", params={"top_k": 2}).json()
    one = httpx.post(f"{url}/v1/predict", json={"points": pts, "top_k": 2}).json()
    # the online path (decided + tentative) is the batch path when nothing was forced
    if fc["forced"] == 0:
        assert fc["cpath"] == one["cpath"]
        assert fc["continuations"] == one["continuations"]
    assert 0 <= fc["decided"] <= len(fc["cpath"])
    assert fc["last_fix"]["lon"] == pytest.approx(pts[-1]["lon"])
    g = httpx.get(f"{url}/v1/vehicles/car-1/forecast", params={"format": "geojson"}).json()
    assert any(f["properties"]["role"] == "prediction" for f in g["features"])


def test_vehicles_are_bounded_by_the_lru(url: str, trip: pd.DataFrame) -> None:
    p = _points(trip)[:2]
    for v in ("lru-a", "lru-b", "lru-c", "lru-d"):  # max_vehicles = 3
        assert httpx.post(f"{url}/v1/vehicles/{v}/fixes", json={"fixes": p}).status_code == 200
    assert httpx.get(f"{url}/v1/vehicles/lru-a/forecast").status_code == 404
    assert httpx.get(f"{url}/v1/vehicles/lru-d/forecast").status_code == 200
    assert httpx.get(f"{url}/healthz").json()["live_vehicles"] == 3
    assert httpx.delete(f"{url}/v1/vehicles/lru-d").status_code == 204
    assert httpx.delete(f"{url}/v1/vehicles/lru-d").status_code == 404


def test_ttl_and_sqlite_state_survive_a_restart(
    predictor: Predictor, trip: pd.DataFrame, tmp_path: Path
) -> None:
    now = [1000.0]
    db = tmp_path / "state.sqlite"
    fixes = [(p["lon"], p["lat"], None) for p in _points(trip)]
    s = VehicleStore(
        predictor.online, max_vehicles=10, ttl_s=60, sqlite_path=db, clock=lambda: now[0]
    )
    v, _status = s.add_fixes("bus", fixes)
    before = v.trace.cpath()[0].tolist()
    s.close()
    s2 = VehicleStore(
        predictor.online, max_vehicles=10, ttl_s=60, sqlite_path=db, clock=lambda: now[0]
    )
    v2 = s2.get("bus")
    assert v2 is not None and v2.trace.cpath()[0].tolist() == before
    now[0] += 61
    assert s2.get("bus") is None  # expired, in memory and in SQLite
    s2.close()
    s3 = VehicleStore(
        predictor.online, max_vehicles=10, ttl_s=60, sqlite_path=db, clock=lambda: now[0]
    )
    assert s3.get("bus") is None
    s3.close()


def test_metrics_and_health(url: str) -> None:
    httpx.get(f"{url}/healthz")
    text = httpx.get(f"{url}/metrics").text
    for name in (
        "roadpred_requests_total",
        "roadpred_request_seconds_bucket",
        "roadpred_live_vehicles",
        'roadpred_model_info{l_in="8",model="markov"',
    ):
        assert name in text
    assert httpx.get(f"{url}/openapi.json").json()["info"]["title"] == "roadpred"


def test_token_is_required_off_loopback_and_checked(predictor: Predictor) -> None:
    with pytest.raises(ConfigError, match="token"):
        ServeConfig(host="0.0.0.0").validate()
    with running(create_app(predictor, ServeConfig(token="s3cret"))) as u:
        assert httpx.get(f"{u}/healthz").status_code == 200
        assert httpx.get(f"{u}/metrics").status_code == 401
        bad = {"Authorization": "Bearer nope"}
        assert httpx.get(f"{u}/v1/sample-trip", headers=bad).status_code == 401
        ok = {"Authorization": "Bearer s3cret"}
        assert httpx.get(f"{u}/metrics", headers=ok).status_code == 200


def test_predict_command_shares_the_service_path(
    sample: SampleRun, predictor: Predictor, tmp_path: Path
) -> None:
    trips = pd.read_parquet(sample.trips)
    first = trips["trip_id"].drop_duplicates().iloc[:5]
    sub = trips[trips["trip_id"].isin(first)]
    sub.to_parquet(tmp_path / "trips.parquet")
    out = tmp_path / "pred.parquet"
    res = CliRunner().invoke(
        cli_app,
        [
            "predict",
            str(sample.run_dir),
            str(tmp_path / "trips.parquet"),
            "-o",
            str(out),
            "--network",
            str(sample.network_dir),
            "--top-k",
            "2",
        ],
    )
    assert res.exit_code == 0, res.output
    df = pd.read_parquet(out)
    assert len(df) == 5 and set(df.columns) >= {"trip_id", "cpath", "prediction", "topk"}
    g = sub[sub["trip_id"] == first.iloc[0]]
    t = (g["t"] - g["t"].iloc[0]).dt.total_seconds().to_numpy()
    (direct,) = predictor.predict_traces([(g["lon"], g["lat"], t)], top_k=2)
    row = df[df["trip_id"] == str(first.iloc[0])].iloc[0]
    assert list(row["prediction"]) == predictor.edge_ids(direct.continuations[0].segments)
    assert np.allclose(list(row["probability"]), [c.probability for c in direct.continuations])


def test_serve_command_refuses_an_open_bind_without_token(sample: SampleRun) -> None:
    res = CliRunner().invoke(cli_app, ["serve", str(sample.run_dir), "--host", "0.0.0.0"])
    assert res.exit_code != 0
    assert "token" in str(res.exception) + res.output


@pytest.mark.parametrize("beam", [1, 3])
def test_service_top1_is_what_evaluate_predicts(
    sample: SampleRun, predictor: Predictor, tmp_path: Path, beam: int
) -> None:
    """The service's (and `roadpred predict`'s) top-1 on a split's windows equals the
    prediction `roadpred evaluate --beam B --filter on` writes for them."""
    from roadpred.evaluate import EvalConfig, evaluate_run

    out = tmp_path / "eval.parquet"
    cfg = EvalConfig(split="test", filter="on", beam=beam, predictions=str(out))
    evaluate_run(sample.run_dir, config=cfg)
    ev = pd.read_parquet(out)
    src = predictor.to_dense(np.stack(ev["input"].to_numpy()).ravel()).reshape(len(ev), -1)
    p = Predictor(sample.run_dir, network=sample.network_dir, beam=beam)
    got = p.forecast(src, top_k=3)
    top1 = [predictor.edge_ids(c[0].segments) for c in got]
    assert top1 == [list(x) for x in ev["prediction"]]
    # The other continuations are distinct from the top-1 and no more likely than each other's
    # predecessors; each probability is the path's probability under the decoder.
    from roadpred.decode import path_logp

    for cs, w in zip(got[:50], src[:50], strict=True):
        segs = np.stack([c.segments for c in cs])
        assert len({tuple(x) for x in segs.tolist()}) == len(cs)
        lp = path_logp(p.model, np.repeat(w[None], len(cs), 0), segs, filt=p.filt)
        assert np.allclose(np.exp(lp), [c.probability for c in cs])


def test_forecast_is_the_former_two_searches_in_one(predictor: Predictor) -> None:
    """`Predictor.forecast` (one search, `decode.predict_with_topk`) answers what it answered
    with two searches (`decode.predict`, then `decode.predict_topk`) on every window of the
    sample run: the same top-1 and the same probabilities; the paths too but for the order of
    equally probable ones (the Markov chain's beams now come from its float64 candidate-set
    search, the one `evaluate --beam` runs, not the float32 `[B, V]` one)."""
    import decode_reference as ref

    p = predictor
    src = np.concatenate([p.run.dataset.part(x)[0] for x in ("test", "val", "train")])
    src = src.astype(np.int64)
    got = p.forecast(src, top_k=3)
    best, best_lp, paths, logp = ref.two_searches(
        p.model, src, l_out=p.l_out, k=3, beam=1, filt=p.filt
    )
    n_same = 0
    for r, cs in enumerate(got):
        assert np.array_equal(cs[0].segments, best[r])
        old = [(best[r], best_lp[r])] + [
            (paths[r, j], logp[r, j])
            for j in range(3)
            if np.isfinite(logp[r, j]) and not np.array_equal(paths[r, j], best[r])
        ]
        old = [(seg, float(np.exp(lp))) for seg, lp in old[:3] if np.exp(lp) > 0]
        assert np.allclose([c.probability for c in cs], [q for _, q in old], rtol=1e-5)
        n_same += all(np.array_equal(c.segments, seg) for c, (seg, _) in zip(cs, old, strict=True))
    assert n_same >= 0.95 * len(got)  # measured: 161 of 166


def test_one_window_requests_answer_what_the_batch_answers(predictor: Predictor) -> None:
    """A served request (one window: the Markov chain's per-context search,
    `candidates._small_search`) gets the continuations and probabilities the vectorised search
    gives the same window in a batch, on every window of the sample run (cold and warm cache)."""
    p = predictor
    src = np.concatenate([p.run.dataset.part(x)[0] for x in ("test", "val", "train")])
    src = src.astype(np.int64)
    p.model.clear_context_cache()
    batch = p.forecast(src, top_k=3)
    for _ in range(2):
        for w, want in zip(src, batch, strict=True):
            (got,) = p.forecast(w[None], top_k=3)
            assert [c.segments.tolist() for c in got] == [c.segments.tolist() for c in want]
            np.testing.assert_allclose(
                [c.probability for c in got], [c.probability for c in want], rtol=1e-9, atol=0
            )


@pytest.mark.slow
def test_workers_keep_each_vehicle_in_one_state(sample: SampleRun, trip: pd.DataFrame) -> None:
    """`roadpred serve --workers 2`: both workers answer, and a vehicle fed one fix per new
    connection (so its requests land on either worker) ends in the state a single process
    gives, for vehicles owned by either worker."""
    import subprocess
    import sys
    import time

    from _serving import free_port
    from roadpred.serve.workers import owner_of

    port = free_port()
    url = f"http://127.0.0.1:{port}"
    cmd = [sys.executable, "-m", "roadpred", "serve", str(sample.run_dir), "--network"]
    cmd += [str(sample.network_dir), "--port", str(port), "--workers", "2"]
    proc = subprocess.Popen(cmd)
    try:
        deadline = time.monotonic() + 180
        while True:
            try:
                if httpx.get(f"{url}/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline and proc.poll() is None, "server did not start"
            time.sleep(0.3)
        # 8 keep-alive clients: 4 on each worker (the parent deals the connections in turn)
        clients = [httpx.Client(base_url=url) for _ in range(8)]
        try:
            by = [c.get("/healthz").headers["x-roadpred-worker"] for c in clients]
            assert sorted(by) == ["0"] * 4 + ["1"] * 4, by
            again = [c.get("/healthz").headers["x-roadpred-worker"] for c in clients]
            assert again == by  # each connection stays with its worker
        finally:
            for c in clients:
                c.close()
        pts = _points(trip, timed=True)
        vids = ["car-0", "car-1", "car-4", "car-5"]
        assert {owner_of(v, 2) for v in vids} == {0, 1}
        seen: set[str] = set()
        for p in pts:
            for v in vids:
                r = httpx.post(f"{url}/v1/vehicles/{v}/fixes", json={"fixes": [p]})
                assert r.status_code == 200, r.text
                seen.add(r.headers["x-roadpred-worker"])
        assert seen == {"0", "1"}  # requests were answered by both workers
        want = httpx.post(f"{url}/v1/predict", json={"points": pts, "top_k": 2}).json()
        for v in vids:
            fc = httpx.get(f"{url}/v1/vehicles/{v}/forecast", params={"top_k": 2}).json()
            assert fc["last_fix"]["lon"] == pytest.approx(pts[-1]["lon"])
            if fc["forced"] == 0:
                assert fc["cpath"] == want["cpath"]
                assert fc["continuations"] == want["continuations"]
            assert httpx.delete(f"{url}/v1/vehicles/{v}").status_code == 204
            assert httpx.get(f"{url}/v1/vehicles/{v}/forecast").status_code == 404
    finally:
        proc.terminate()
        proc.wait(30)
    assert proc.returncode == 0


def _dealt(dealer: Dealer, want: list[int], timeout_s: float = 5.0) -> bool:
    """Whether the dealer's counts reach ``want`` within ``timeout_s``: it counts a connection
    after handing it over, so a worker can hold the socket a moment before the count moves."""
    import time

    end = time.monotonic() + timeout_s
    while dealer.dealt != want and time.monotonic() < end:
        time.sleep(0.01)
    return bool(dealer.dealt == want)


def test_the_dealer_hands_connections_round_robin_and_a_taken_port_is_refused() -> None:
    """`serve --workers N`: the parent accepts and hands each connection to the next worker in
    turn, so 8 clients are 4 / 4 on two workers whatever their ports (the kernel's hash over
    SO_REUSEPORT sockets gave 2 / 6 or 4 / 4 from run to run); the handed socket is the client's
    connection; a port another server holds is refused."""
    import socket

    from roadpred.serve.workers import Dealer, listen_socket

    listener = listen_socket("127.0.0.1", 0)
    port = listener.getsockname()[1]
    pairs = [socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET) for _ in range(2)]
    dealer = Dealer(listener, [a for a, _ in pairs])
    dealer.start()
    clients = []
    try:
        got: list[list[socket.socket]] = [[], []]
        for i in range(8):
            clients.append(socket.create_connection(("127.0.0.1", port)))
            clients[-1].sendall(b"client %d" % i)
            _, fds, _, _ = socket.recv_fds(pairs[i % 2][1], 16, 4)  # worker i % 2 gets it
            assert len(fds) == 1
            got[i % 2].append(socket.socket(fileno=fds[0]))
        assert _dealt(dealer, [4, 4])
        for w in (0, 1):  # each handed socket is that client's connection
            for j, conn in enumerate(got[w]):
                assert conn.recv(64) == b"client %d" % (2 * j + w)
                conn.close()
        with pytest.raises(OSError):
            listen_socket("127.0.0.1", port)
        assert dealer.alive
    finally:
        dealer.stop()
        for c in clients:
            c.close()
        listener.close()
        for pair in pairs:
            for sock in pair:
                sock.close()
    assert not dealer.alive


def test_the_dealer_waits_when_out_of_descriptors() -> None:
    """An ``accept`` that fails with EMFILE (no descriptor left) leaves the listener readable:
    the dealer waits for connections to close instead of spinning on it, and goes on
    dealing afterwards."""
    import errno
    import socket
    import time

    from roadpred.serve.workers import Dealer, listen_socket

    class Starved(socket.socket):
        fail = True
        calls = 0

        def accept(self):  # type: ignore[no-untyped-def]
            Starved.calls += 1
            if Starved.fail:
                raise OSError(errno.EMFILE, "Too many open files")
            return super().accept()

    real = listen_socket("127.0.0.1", 0)
    listener = Starved(fileno=real.detach())
    port = listener.getsockname()[1]
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    dealer = Dealer(listener, [a])
    dealer.start()
    client = socket.create_connection(("127.0.0.1", port))
    try:
        time.sleep(0.5)
        assert 1 <= Starved.calls <= 10  # ~0.1 s apart, not a busy loop
        Starved.fail = False
        _, fds, _, _ = socket.recv_fds(b, 16, 4)
        assert len(fds) == 1 and _dealt(dealer, [1])
        socket.socket(fileno=fds[0]).close()
    finally:
        dealer.stop()
        client.close()
        listener.close()
        a.close()
        b.close()


def test_forward_waits_for_a_peer_still_starting(tmp_path: Path) -> None:
    """`serve --workers N` binds every worker's Unix socket before any worker starts, so a
    request forwarded to a peer still loading its run waits in the socket's backlog and is
    answered once the peer serves (it failed with 'No such file' when each worker bound its
    own socket after loading)."""
    import asyncio
    import socket

    from roadpred.serve.workers import Router

    path = str(tmp_path / "w1.sock")
    uds = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    uds.bind(path)
    uds.listen(8)

    async def answer(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        await reader.readuntil(b"\r\n\r\n")
        writer.write(b"HTTP/1.1 200 OK\r\nconnection: close\r\ncontent-length: 2\r\n\r\nok")
        await writer.drain()
        writer.close()

    async def main() -> tuple[int, bytes]:
        router = Router(0, 2, ["unused", path], "s3cret")
        scope = {"method": "GET", "path": "/v1/vehicles/x/forecast", "headers": []}
        sent = asyncio.create_task(router.forward(1, scope, b""))
        await asyncio.sleep(0.3)  # the peer is still "loading": nothing accepts yet
        assert not sent.done()
        server = await asyncio.start_unix_server(answer, sock=uds)
        async with server:
            status, _, body = await asyncio.wait_for(sent, 10)
        return status, body

    assert asyncio.run(main()) == (200, b"ok")


def test_a_sample_of_other_formats_is_refused_not_reused(sample: SampleRun, tmp_path: Path) -> None:
    """`build_sample_run` reuses a sample of this code's formats and refuses, by name, one of
    other formats (or from before sample.json) instead of loading it; it deletes nothing."""
    from roadpred.serve.sample import build_sample_run, sample_format

    assert build_sample_run(sample.root) == sample  # ours: reused as it is
    root = tmp_path / "old"
    (root / "run").mkdir(parents=True)
    (root / "run" / "best.pt").write_bytes(b"")
    (root / "truth.parquet").write_bytes(b"")
    with pytest.raises(ConfigError, match=r"no sample\.json.*delete it"):
        build_sample_run(root)
    (root / "sample.json").write_text('{"format": "n1-d1-c1"}')
    with pytest.raises(ConfigError, match=f"format n1-d1-c1, not {sample_format()}"):
        build_sample_run(root)
    assert (root / "run" / "best.pt").exists() and (root / "truth.parquet").exists()
