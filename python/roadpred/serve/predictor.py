"""The prediction code path shared by ``roadpred serve`` and ``roadpred predict``.

GPS trace -> map matching (Rust core, the batch matcher's model) -> the last ``L_in`` segments
of the trace's last matched piece -> the decoders of :mod:`roadpred.decode` (the Filter always
on) -> the top-k continuations of ``L_out`` segments with their probabilities under the model.
A history shorter than ``L_in`` is left-padded with its first segment.

The top-1 continuation is :func:`roadpred.decode.predict`'s prediction with ``beam`` (what
``roadpred evaluate --beam`` predicts on the same window); the others are the next most likely
paths of a width-``top_k`` beam search, both from one search
(:func:`roadpred.decode.predict_with_topk`).
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from roadpred import _core
from roadpred._errors import ConfigError, MatchError
from roadpred.matching import POINT_STATUS, MatchConfig, core_match_options, ubodt_cached
from roadpred.online import OnlineConfig, OnlineMatcher

if TYPE_CHECKING:
    from roadpred.network import RoadNetwork

__all__ = [
    "Continuation",
    "Predictor",
    "Trace",
    "TracePrediction",
    "predict_file",
]

#: A GPS trace: ``(lon, lat, t or None)``.
Trace = tuple[npt.ArrayLike, npt.ArrayLike, npt.ArrayLike | None]


@dataclass
class Continuation:
    """One predicted continuation: dense segment indices and its probability."""

    segments: npt.NDArray[np.int64]
    probability: float


@dataclass
class TracePrediction:
    """What :meth:`Predictor.predict_traces` returns per trace."""

    cpath: npt.NDArray[np.int64]  # dense indices of the last matched piece ([] if none)
    status: list[str]  # per input point
    continuations: list[Continuation]


def _load_run(run_dir: Path) -> Any:
    try:  # the run loader is moving to its own module
        from roadpred.runs import load_run  # type: ignore[import-not-found,unused-ignore]
    except ImportError:
        from roadpred.train import load_run
    return load_run(run_dir)


class Predictor:
    """A trained run, its network, the matchers and the decoder, ready to answer requests.

    Parameters
    ----------
    run_dir
        A run directory (``roadpred train``).
    network
        A saved network directory (``roadpred network build``) or a :class:`RoadNetwork`;
        default: the built-in network, if it is the one the run was trained on.
    match, online
        Options of the batch and the online matcher.
    beam
        Beam width of the top-1 continuation (as ``roadpred evaluate --beam``).
    """

    def __init__(
        self,
        run_dir: str | Path,
        *,
        network: str | Path | RoadNetwork | None = None,
        match: MatchConfig | None = None,
        online: OnlineConfig | None = None,
        beam: int = 1,
    ) -> None:
        import torch

        from roadpred.network import RoadNetwork, default_network, network_load
        from roadpred.nn.filter import SuccessorFilter

        self.run_dir = Path(run_dir)
        self.run = _load_run(self.run_dir)
        if isinstance(network, RoadNetwork):
            net, cache = network, None
        elif network is not None:
            net, cache = network_load(network), Path(network)
        else:
            net, cache = default_network(), None
        graph = self.run.dataset.graph
        if net.fingerprint != graph.fingerprint:
            given = (
                "the built-in Helsinki network (no --network)"
                if network is None
                else f"network {network}"
                if not isinstance(network, RoadNetwork)
                else "the given network"
            )
            raise ConfigError(
                f"{given} is not the network the run {self.run_dir} was trained on "
                f"(fingerprint {net.fingerprint[:12]} vs {graph.fingerprint[:12]}); "
                "pass --network with the run's network directory"
            )
        self.net = net
        self.match_config = match or MatchConfig()
        self.match_config.validate()
        self.ubodt = ubodt_cached(
            net, delta_m=self.match_config.delta_m, cache_dir=cache, threads=1
        )
        self.online = OnlineMatcher(net, self.ubodt, config=self.match_config, online=online)
        # A lag beyond any trace: the online matcher then gives exactly the batch matcher's
        # pieces (tested), without the batch call's thread pool, which costs milliseconds of
        # thread hand-off on busy cores; used for requests with a few traces.
        self._oneshot = OnlineMatcher(
            net,
            self.ubodt,
            config=self.match_config,
            online=OnlineConfig(lag=4096, keep_segments=0),
        )
        self.model = self.run.model
        self.model.eval()
        self.filt = SuccessorFilter(graph)
        self.l_in = int(self.run.dataset.l_in)
        self.l_out = int(self.run.dataset.l_out)
        self.model_name = str(self.run.model_config.kind)
        if beam < 1:
            raise ConfigError(f"beam = {beam} is invalid: must be >= 1")
        self.beam = beam
        self._torch = torch
        self._lock = threading.Lock()  # models are not guaranteed to be re-entrant
        self._midpoints = self._segment_midpoints()

    # ------------------------------------------------------------------ matching
    def to_dense(self, edge_ids: npt.ArrayLike) -> npt.NDArray[np.int64]:
        """Dense indices of external segment ids (:class:`NetworkError` names an unknown id)."""
        return self.net.index_of(edge_ids)

    def match(
        self,
        traces: Sequence[Trace],
    ) -> list[tuple[npt.NDArray[np.int64], list[str]]]:
        """Match traces of ``(lon, lat, t or None)``; per trace the last piece's ``cpath``
        (dense) and the status of each point. Many traces go in one (parallel) batch call, a
        few through the online matcher with an unbounded lag: the same pieces either way."""
        if not traces:
            return []
        timed = [t is not None for _, _, t in traces]
        if any(timed) and not all(timed):
            raise MatchError("either every trace has times or none has")
        if len(traces) <= 4 and all(len(np.asarray(a)) <= 4096 for a, _, _ in traces):
            return [self._match_one(*tr) for tr in traces]
        lon = np.concatenate([np.asarray(a, np.float64) for a, _, _ in traces])
        lat = np.concatenate([np.asarray(b, np.float64) for _, b, _ in traces])
        x, y = self.net.to_metric(lon, lat)
        counts = [len(np.asarray(a)) for a, _, _ in traces]
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.uint64)
        t = np.concatenate([np.asarray(c, np.float64) for _, _, c in traces]) if timed[0] else None
        raw = _core.match_batch(
            self.net.core,
            self.ubodt,
            np.ascontiguousarray(x, np.float64),
            np.ascontiguousarray(y, np.float64),
            offsets,
            t,
            route_cache_bytes=0,  # one request: its own rows only
            threads=1,
            chunk=4096,
            options=core_match_options(self.match_config, self.net),
        )
        last_piece: dict[int, int] = {}
        for i, trip in enumerate(raw["piece_trip"].tolist()):
            last_piece[trip] = i
        out = []
        cpo = raw["piece_cpath_offsets"]
        status = raw["status"]
        for i in range(len(traces)):
            st = [POINT_STATUS[s] for s in status[offsets[i] : offsets[i + 1]].tolist()]
            p = last_piece.get(i)
            cp = (
                np.zeros(0, np.int64)
                if p is None
                else raw["cpath"][cpo[p] : cpo[p + 1]].astype(np.int64)
            )
            out.append((cp, st))
        return out

    def _match_one(
        self, lon: npt.ArrayLike, lat: npt.ArrayLike, t: npt.ArrayLike | None
    ) -> tuple[npt.NDArray[np.int64], list[str]]:
        tr = self._oneshot.trace()
        status = [POINT_STATUS[s] for s in tr.push(lon, lat, t).tolist()]
        raw = tr.finish()
        off = raw["piece_cpath_offsets"]
        cp = raw["cpath"][off[-2] : off[-1]] if len(off) > 1 else raw["cpath"][:0]
        return cp.astype(np.int64), status

    # ------------------------------------------------------------------ prediction
    def windows(self, cpaths: list[npt.NDArray[np.int64]]) -> npt.NDArray[np.int64]:
        """The last ``L_in`` segments of each non-empty ``cpath`` (left-padded with its first)."""
        src = np.empty((len(cpaths), self.l_in), np.int64)
        for i, cp in enumerate(cpaths):
            tail = cp[-self.l_in :]
            src[i, : self.l_in - len(tail)] = tail[0]
            src[i, self.l_in - len(tail) :] = tail
        return src

    def forecast(
        self, src: npt.NDArray[np.int64], *, top_k: int, batch_size: int = 512
    ) -> list[list[Continuation]]:
        """Top-k connected continuations of each window ``src [N, L_in]`` (dense), best first:
        the top-1 of :func:`roadpred.decode.predict`, then the other beams of a width-``top_k``
        search, from one search (:func:`roadpred.decode.predict_with_topk`)."""
        from roadpred.decode import predict_with_topk

        out: list[list[Continuation]] = []
        for i in range(0, len(src), batch_size):
            s = np.asarray(src[i : i + batch_size], np.int64)
            with self._lock, self._torch.inference_mode():
                r = predict_with_topk(
                    self.model, s, l_out=self.l_out, k=top_k, beam=self.beam, filt=self.filt
                )
            same = (r.paths == r.best[:, None, :]).all(axis=2) & np.isfinite(r.logp)
            # plain floats and lists: cheaper to turn into JSON than numpy scalars
            best_p, p = np.exp(r.best_logp).tolist(), np.exp(r.logp).tolist()
            fin_best, fin = np.isfinite(r.best_logp), np.isfinite(r.logp)
            for j in range(len(s)):
                row = [(r.best[j], best_p[j])] if fin_best[j] else []
                row += [
                    (r.paths[j, c], p[j][c]) for c in range(top_k) if fin[j, c] and not same[j, c]
                ]
                out.append([Continuation(seg, prob) for seg, prob in row[:top_k] if prob > 0])
        return out

    def predict_traces(
        self,
        traces: Sequence[Trace],
        *,
        top_k: int,
    ) -> list[TracePrediction]:
        """Match each trace and forecast from the end of its last matched piece."""
        matched = self.match(traces)
        have = [i for i, (cp, _) in enumerate(matched) if len(cp)]
        conts = self.forecast(self.windows([matched[i][0] for i in have]), top_k=top_k)
        by_trace = dict(zip(have, conts, strict=True))
        return [TracePrediction(cp, st, by_trace.get(i, [])) for i, (cp, st) in enumerate(matched)]

    # ------------------------------------------------------------------ geometry
    def _segment_midpoints(self) -> npt.NDArray[np.float64]:
        off = self.net.geom_offsets.astype(np.int64)
        return 0.5 * (self.net.xy[off[:-1]] + self.net.xy[off[1:] - 1])

    def segments_near(self, lon: float, lat: float, radius_m: float, limit: int) -> list[int]:
        """Dense indices of segments whose midpoint is within ``radius_m`` (nearest first)."""
        x, y = self.net.to_metric(np.array([lon]), np.array([lat]))
        d2 = (self._midpoints[:, 0] - x[0]) ** 2 + (self._midpoints[:, 1] - y[0]) ** 2
        idx = np.flatnonzero(d2 <= radius_m * radius_m)
        idx = idx[np.argsort(d2[idx], kind="stable")][:limit]
        return idx.tolist()

    def lonlat(self, seg: int) -> list[list[float]]:
        """The lon/lat polyline of dense segment ``seg``."""
        return np.round(self.net.segment_lonlat(int(seg)), 7).tolist()

    def edge_ids(self, dense: npt.ArrayLike) -> list[int]:
        return self.net.edge_id[np.asarray(dense, np.int64)].tolist()


def predict_file(pred: Predictor, trips: str | Path, out: str | Path, *, top_k: int) -> int:
    """``roadpred predict``: every trip of ``trips`` through :meth:`Predictor.predict_traces`
    (in chunks), written to the Parquet file ``out``: ``trip_id``, ``cpath``, ``prediction``
    (top-1), ``topk`` (list of continuations) and ``probability`` (one per continuation), all
    with external segment ids. Returns the number of trips."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from roadpred._io import atomic_path
    from roadpred.matching import _T_COLS, _seconds
    from roadpred.trips import TRIP_ID_NAMES, read_trips

    if not 1 <= top_k <= 100:
        raise ConfigError(f"top_k = {top_k} is invalid: must be in 1..100")
    df = read_trips(trips)
    idc = next((c for c in TRIP_ID_NAMES if c in df.columns), None)
    if idc is None or "lon" not in df or "lat" not in df:
        raise MatchError(f"{trips}: need trip_id, lon and lat columns; got {list(df.columns)}")
    tc = next((c for c in _T_COLS if c in df.columns), None)
    t_all = _seconds(df[tc]) if tc else None
    groups = df.groupby(idc, sort=False).indices
    ids: list[object] = []
    traces: list[Trace] = []
    for tid, rows in groups.items():
        ids.append(tid)
        traces.append(
            (
                df["lon"].to_numpy(np.float64)[rows],
                df["lat"].to_numpy(np.float64)[rows],
                None if t_all is None else t_all[rows],
            )
        )
    res: list[TracePrediction] = []
    for i in range(0, len(traces), 2048):
        res += pred.predict_traces(traces[i : i + 2048], top_k=top_k)
    ll = pa.list_(pa.int64())
    table = pa.table(
        {
            "trip_id": pa.array([str(x) for x in ids]),
            "cpath": pa.array([pred.edge_ids(r.cpath) for r in res], ll),
            "prediction": pa.array(
                [
                    pred.edge_ids(r.continuations[0].segments) if r.continuations else []
                    for r in res
                ],
                ll,
            ),
            "topk": pa.array(
                [[pred.edge_ids(c.segments) for c in r.continuations] for r in res], pa.list_(ll)
            ),
            "probability": pa.array(
                [[c.probability for c in r.continuations] for r in res], pa.list_(pa.float64())
            ),
        }
    )
    with atomic_path(Path(out)) as tmp:
        pq.write_table(table, tmp)
    return len(ids)
