"""Map-matching accuracy against hand-corrected ground truth.

* Kubicka et al. (``../shared/data/kubicka_mapmatching_worldwide``): 50 tracks worldwide, each
  with its own map and a true route (arc ids). Matched at the full ~1 Hz rate and subsampled to
  one fix per 30, 60 or 180 s (``subsample``: the first fix of every window and the track's
  last fix; ``--drop-last`` leaves the last fix out, the protocol before the ninth round).
  The maps have a node at every shape point, so chains of pass-through nodes are first merged
  into segments (matching works on intersections; the UBODT would otherwise hold every shape
  point); matched segments are expanded back to arcs for scoring.
* Beijing sparse taxi (``../shared/data/beijing_sparsetaxi_mapmatching_groundtruth``): 34 sparse
  trajectories (10-28 points, hundreds of metres apart) with their true edge paths. True edges
  off the drivable network are reported, and a case whose fixes run against its true path
  (case 6: its timestamps rise from the end of the hand-traced path to its start, which is
  mostly one-way the other way) is scored both with and without it (``beijing_truth``).
* ``sim``: the simulator's own truth (``roadpred.simulate_eval``), fixes every 10 s
  (``--diagnose``: where on the true paths each variant loses segments the first one has).

Scores are length-weighted route precision (true length of the matched arcs / matched length)
and recall (matched length of the true arcs / true length), per track and overall.

Usage::

    python benchmarks/bench_match_accuracy.py kubicka [--rates 1,30,60,180] [--drop-last]
    python benchmarks/bench_match_accuracy.py beijing [--times] [--driven-ends]
    python benchmarks/bench_match_accuracy.py sim [--diagnose --variants "a: b:min_step_m=15"]
"""

from __future__ import annotations

import argparse
import dataclasses
import gzip
import json
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from roadpred.matching import MatchConfig, build_ubodt, match_trips
from roadpred.network import NetworkConfig, TableConfig, network_from_arrays, network_from_table

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
KUBICKA = SHARED / "kubicka_mapmatching_worldwide"
BEIJING = SHARED / "beijing_sparsetaxi_mapmatching_groundtruth" / "derived_lonlat"
ALL = NetworkConfig(keep_largest_scc=False)


def _read(path: Path) -> list[list[str]]:
    with gzip.open(path, "rt") as f:
        return [ln.split() for ln in f if ln.strip()]


def contract_chains(
    n_nodes: int, src: np.ndarray, dst: np.ndarray
) -> tuple[list[list[int]], list[list[int]]]:
    """Merge arcs through pass-through nodes into segments.

    A node passes through when it has one arc in and one out (to another node), or two in and
    two out that are the two directions of one street. Returns, per segment, its arcs and its
    node sequence.
    """
    outs: list[list[int]] = [[] for _ in range(n_nodes)]
    ins: list[list[int]] = [[] for _ in range(n_nodes)]
    for e, (a, b) in enumerate(zip(src.tolist(), dst.tolist(), strict=True)):
        outs[a].append(e)
        ins[b].append(e)

    def passes(n: int) -> bool:
        o, i = outs[n], ins[n]
        if len(o) == 1 and len(i) == 1:
            return bool(src[i[0]] != dst[o[0]])
        if len(o) == 2 and len(i) == 2:
            fr = {int(src[e]) for e in i}
            to = {int(dst[e]) for e in o}
            return len(fr) == 2 and fr == to and n not in fr
        return False

    through = np.array([passes(n) for n in range(n_nodes)])
    seen = np.zeros(len(src), bool)
    chains: list[list[int]] = []
    nodes: list[list[int]] = []

    def follow(e: int) -> None:
        arcs, ns = [e], [int(src[e]), int(dst[e])]
        seen[e] = True
        while through[ns[-1]]:
            n = ns[-1]
            nxt = [x for x in outs[n] if dst[x] != src[arcs[-1]]]
            if len(nxt) != 1 or seen[nxt[0]]:
                break
            arcs.append(nxt[0])
            ns.append(int(dst[nxt[0]]))
            seen[nxt[0]] = True
        chains.append(arcs)
        nodes.append(ns)

    for e in range(len(src)):
        if not seen[e] and not through[src[e]]:
            follow(e)
    for e in range(len(src)):  # rings made only of pass-through nodes
        if not seen[e]:
            follow(e)
    return chains, nodes


def kubicka_network(
    nodes: np.ndarray, src: np.ndarray, dst: np.ndarray, tid: str
) -> tuple[list[list[int]], Any]:
    """A Kubicka cut-out as a network: one segment per chain of arcs through pass-through nodes
    (the chains are returned too, to map arc-level truth onto segments)."""
    chains, chain_nodes = contract_chains(len(nodes), src, dst)
    coords = np.concatenate([nodes[ns] for ns in chain_nodes])
    offsets = np.concatenate([[0], np.cumsum([len(ns) for ns in chain_nodes])])
    net = network_from_arrays(
        edge_id=np.arange(len(chains)),
        u=np.array([ns[0] for ns in chain_nodes]),
        v=np.array([ns[-1] for ns in chain_nodes]),
        geom_offsets=offsets,
        coords=coords,
        config=ALL,
        source=f"kubicka/{tid}",
    )
    return chains, net


def _haversine(lon: np.ndarray, lat: np.ndarray) -> np.ndarray:
    lo, la = np.radians(lon), np.radians(lat)
    a = (
        np.sin(np.diff(la) / 2) ** 2
        + np.cos(la[:-1]) * np.cos(la[1:]) * np.sin(np.diff(lo) / 2) ** 2
    )
    return 2 * 6371008.8 * np.arcsin(np.sqrt(a))


def score(matched: set[int], truth: set[int], length: np.ndarray) -> tuple[float, float]:
    inter = sum(length[e] for e in matched & truth)
    m = sum(length[e] for e in matched)
    t = sum(length[e] for e in truth)
    return (inter / m if m else 0.0), (inter / t if t else 0.0)


def _arcs_of(
    cpath: list[int], lo: float, hi: float, chains: list[list[int]], arc_len: np.ndarray
) -> set[int]:
    """Arcs of a matched segment sequence; the trip starts at offset ``lo`` of the first segment
    and ends at ``hi`` on the last, so only the arcs of those chains that are covered count."""
    out: set[int] = set()
    for j, seg in enumerate(cpath):
        a_lo = lo if j == 0 else -np.inf
        a_hi = hi if j == len(cpath) - 1 else np.inf
        cum = np.concatenate([[0], np.cumsum(arc_len[chains[seg]])])
        for a, arc in enumerate(chains[seg]):
            if cum[a + 1] >= a_lo and cum[a] <= a_hi:
                out.add(arc)
    return out


def _fastmm_arcs(
    net: Any, pts: np.ndarray, cfg: MatchConfig, matcher: Any, chains: list[list[int]], arc_len: Any
) -> set[int]:
    import fastmm

    x, y = net.to_metric(pts[:, 0], pts[:, 1])
    traj = fastmm.Trajectory.from_xy_tuples(list(zip(x.tolist(), y.tolist(), strict=True)))
    res = matcher.match(
        traj,
        max_candidates=cfg.k,
        candidate_search_radius=cfg.radius_m,
        gps_error=cfg.gps_error_m,
        reverse_tolerance=cfg.reverse_tolerance_m,
    )
    matched: set[int] = set()
    for sub in res.subtrajectories:
        if sub.error_code != fastmm.MatchErrorCode.SUCCESS or not sub.segments:
            continue
        cp: list[int] = []
        for seg in sub.segments:
            for e in seg.edges:
                if not cp or cp[-1] != e.edge_id:
                    cp.append(int(e.edge_id))
        lo = sub.segments[0].p0.offset_from_start_of_edge
        hi = sub.segments[-1].p1.offset_from_start_of_edge
        # fastmm's offsets are along the metric polyline; scale to the geodesic arc lengths.
        first, last = cp[0], cp[-1]
        lo *= net.length_m[first] / max(_planar(net, first), 1e-9)
        hi *= net.length_m[last] / max(_planar(net, last), 1e-9)
        matched |= _arcs_of(cp, lo, hi, chains, arc_len)
    return matched


def _planar(net: Any, e: int) -> float:
    xy = net.xy[net.geom_offsets[e] : net.geom_offsets[e + 1]]
    return float(np.hypot(*np.diff(xy, axis=0).T).sum())


#: The causes of a wrongly matched arc (``_diagnose``), worst first.
CAUSES = ("reverse", "off_radius", "k", "choice", "route")
#: Wrong length on a piece's first / last ``cpath`` segment (a subset of the causes' total),
#: and of it the part the matched path drives (from the first fix's offset to the segment's
#: end; on the last segment from its start to the last fix's offset). Where the scores count
#: whole segments (Beijing), ``*_m`` minus ``*_driven_m`` is the scoring's share.
ENDS = ("start_m", "start_driven_m", "end_m", "end_driven_m")


def _diagnose(
    net: Any,
    pts: np.ndarray,
    res: Any,
    chains: list[list[int]],
    arc_len: np.ndarray,
    truth: set[int],
    arc_ends: tuple[np.ndarray, np.ndarray],
    cfg: MatchConfig,
) -> dict[str, Any]:
    """Why each wrongly matched arc is wrong, in metres per cause (``CAUSES``).

    Every position of a piece's ``cpath`` belongs to the transition between two consecutive
    matched fixes. A wrong arc there is ``reverse`` when its reverse arc is true (the right
    road, the wrong direction); else ``route`` when both fixes were matched to true segments
    (the route between right candidates is wrong); else, for the wrongly matched fix(es):
    ``choice`` when a true segment was among its candidates (k nearest within the radius:
    the scores chose another), ``k`` when a true segment lies within the radius but beyond
    the k nearest (too few candidates), ``off_radius`` when no true segment lies within the
    radius (the car off the mapped roads, or a GPS error beyond the radius). Also the rank of
    the nearest true segment among each matched fix's candidates (what an oracle candidate set
    would need)."""
    src, dst = arc_ends
    true_seg = np.array([any(a in truth for a in ch) for ch in chains])
    rev = {(int(a), int(b)): e for e, (a, b) in enumerate(zip(src, dst, strict=True))}
    x, y = net.to_metric(pts[:, 0], pts[:, 1])
    pi, seg, _d, *_ = net.core.nearest(
        np.asarray(x, np.float64), np.asarray(y, np.float64), k=1024, radius_m=cfg.radius_m
    )
    rank = np.full(len(pts), -1)  # rank of the nearest true segment (-1: none within radius)
    for i in range(len(pts)):
        hit = np.flatnonzero(true_seg[seg[pi == i]])
        if len(hit):
            rank[i] = int(hit[0])

    def fix_cause(i: int) -> str:
        if rank[i] < 0:
            return "off_radius"
        return "choice" if rank[i] < cfg.k else "k"

    out = dict.fromkeys(CAUSES, 0.0) | dict.fromkeys(ENDS, 0.0)
    ranks: list[int] = []
    for p in res:
        cp, ci, op, pts_i = p.cpath.tolist(), p.cpath_index.tolist(), p.opath.tolist(), p.points
        ranks += [int(rank[j]) for j in pts_i]
        lo, hi = p.offset[0], p.offset[-1]
        for j, s in enumerate(cp):
            a_lo, a_hi = lo if j == 0 else -np.inf, hi if j == len(cp) - 1 else np.inf
            arcs = _arcs_of([s], a_lo, a_hi, chains, arc_len)
            wrong = [a for a in arcs if a not in truth]
            if not wrong:
                continue
            if j in (0, len(cp) - 1):
                # the piece's first / last segment: how much of its wrong length the matched
                # path drives (between the fix's offset and the segment's end)
                cum = np.concatenate([[0], np.cumsum(arc_len[chains[s]])])
                for a, arc in enumerate(chains[s]):
                    if arc in wrong:
                        w = float(arc_len[arc])
                        cov = max(0.0, min(cum[a + 1], a_hi) - max(cum[a], a_lo))
                        side = "start" if j == 0 else "end"
                        out[f"{side}_m"] += w
                        out[f"{side}_driven_m"] += float(min(cov, w))
            # the transition (i, i + 1) whose route holds position j
            i = max(0, min(int(np.searchsorted(ci, j, side="right")) - 1, len(ci) - 2))
            ends = [i] if len(ci) == 1 else [i, i + 1]
            bad = [e for e in ends if not true_seg[op[e]]]
            for a in wrong:
                if (int(dst[a]), int(src[a])) in rev and rev[(int(dst[a]), int(src[a]))] in truth:
                    c = "reverse"
                elif not bad:
                    c = "route"
                else:
                    c = min((fix_cause(int(pts_i[e])) for e in bad), key=CAUSES.index)
                out[c] += float(arc_len[a])
    r = np.array(ranks)
    out["fixes"] = len(r)
    out["true_cand_share"] = float(np.mean((r >= 0) & (r < cfg.k))) if len(r) else 0.0
    out["true_beyond_k"] = int(np.sum(r >= cfg.k))
    out["true_off_radius"] = int(np.sum(r < 0))
    return out


def _unobserved(
    route: list[int], nodes: np.ndarray, arcs: np.ndarray, arc_len: np.ndarray, pts: np.ndarray
) -> tuple[float, float]:
    """Length of the true arcs only before the first or only after the last fix of ``pts``
    (metres): the route is cut at the arc nearest each of the two fixes (the first such arc for
    the first fix, the last for the last), so a matcher that stops at its fixes cannot recall
    these; ``1 - (before + after) / true length`` is the recall such a matcher can reach."""
    a, b = nodes[arcs[route, 0]], nodes[arcs[route, 1]]
    lat0 = np.radians(float(np.mean(nodes[:, 1])))
    scale = np.array([np.cos(lat0), 1.0]) * 6371008.8 * np.pi / 180

    def nearest(p: np.ndarray) -> np.ndarray:
        pa, ab = (p - a) * scale, (b - a) * scale
        t = np.clip((pa * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-12), 0, 1)
        d = np.hypot(*(pa - t[:, None] * ab).T)
        return np.flatnonzero(d <= d.min() + 1e-6)

    first, last = nearest(pts[0, :2])[0], nearest(pts[-1, :2])[-1]
    before = set(route[:first]) - set(route[first:])
    after = set(route[last + 1 :]) - set(route[: last + 1])
    return float(sum(arc_len[e] for e in before)), float(sum(arc_len[e] for e in after))


def subsample(t: np.ndarray, rate: int, *, keep_last: bool = True) -> np.ndarray:
    """The benchmark's cut of a track to one fix per ``rate`` seconds: a mask over ``t`` (the
    fixes' seconds, non-decreasing) that keeps the first fix of every ``rate``-second window
    from the first fix, and, with ``keep_last`` (the protocol since the ninth round), the
    track's last fix too: a real trace ends at its last GPS report, so the subsampled trace
    ends where the recording does. ``keep_last=False`` is the old protocol (``--drop-last``),
    under which up to ``rate`` seconds of the route after the last kept fix are in the truth
    and in no fix. ``rate <= 1`` keeps every fix."""
    t = np.asarray(t, dtype=np.float64)
    if rate <= 1 or len(t) == 0:
        return np.ones(len(t), bool)
    bins = np.floor((t - t[0]) / rate)
    keep = np.concatenate([[True], bins[1:] != bins[:-1]])
    keep[-1] |= keep_last
    return keep


def kubicka_track(
    tid: str,
    cfgs: dict[tuple[str, int], MatchConfig],
    *,
    with_fastmm: bool = False,
    keep_last: bool = True,
    diagnose: bool = False,
) -> list[dict[str, Any]]:
    """Match one track at every (variant, rate) of ``cfgs`` (one network, UBODTs shared),
    each rate's trace cut by ``subsample`` (``keep_last``: the track's last fix kept)."""
    d = KUBICKA / tid
    nodes = np.array(_read(d / f"{tid}.nodes.gz"), dtype=np.float64)
    arcs = np.array(_read(d / f"{tid}.arcs.gz"), dtype=np.int64)
    track = np.array(_read(d / f"{tid}.track.gz"), dtype=np.float64)
    route = [int(r[0]) for r in _read(d / f"{tid}.route.gz")]
    src, dst = arcs[:, 0], arcs[:, 1]
    arc_len = _haversine(
        np.stack([nodes[src, 0], nodes[dst, 0]], 1).ravel(),
        np.stack([nodes[src, 1], nodes[dst, 1]], 1).ravel(),
    )[::2]
    chains, net = kubicka_network(nodes, src, dst, tid)
    truth = set(route)
    out = []
    ubodts: dict[float, Any] = {}
    fmm_matchers: dict[float, Any] = {}
    fmm_net: Any = None
    fmm_cache = Path(tempfile.mkdtemp(prefix="fastmm-"))
    if with_fastmm:
        import fastmm

        fmm_net = fastmm.Network()
        for e in range(net.n_segments):
            xy = net.xy[net.geom_offsets[e] : net.geom_offsets[e + 1]]
            fmm_net.add_edge(
                e,
                source=int(net.u[e]),
                target=int(net.v[e]),
                geom=[(float(a), float(b)) for a, b in xy],
            )
        fmm_net.finalize()
    for (variant, rate), cfg in cfgs.items():
        pts = track[subsample(track[:, 2], rate, keep_last=keep_last)]
        if cfg.delta_m not in ubodts:
            ubodts[cfg.delta_m] = build_ubodt(net, delta_m=cfg.delta_m)
        t0 = time.perf_counter()
        res = match_trips(
            net,
            {
                "trip_id": np.zeros(len(pts), np.int64),
                "lon": pts[:, 0],
                "lat": pts[:, 1],
                "t": pts[:, 2],
            },
            cfg,
            ubodt=ubodts[cfg.delta_m],
        )
        secs = time.perf_counter() - t0
        matched: set[int] = set()
        for p in res:
            matched |= _arcs_of(p.cpath.tolist(), p.offset[0], p.offset[-1], chains, arc_len)
        prec, rec = score(matched, truth, arc_len)
        s = res.summary()
        extra: dict[str, Any] = {}
        if diagnose:
            extra = _diagnose(net, pts, res, chains, arc_len, truth, (src, dst), cfg)
            before, after = _unobserved(route, nodes, arcs, arc_len, pts)
            extra |= {"before_first_m": before, "after_last_m": after}
        if with_fastmm:
            import fastmm

            if cfg.delta_m not in fmm_matchers:
                fmm_matchers[cfg.delta_m] = fastmm.FastMapMatch(
                    fmm_net,
                    fastmm.TransitionMode.SHORTEST,
                    max_distance_between_candidates=cfg.delta_m,
                    cache_dir=str(fmm_cache),
                )
            got = _fastmm_arcs(net, pts, cfg, fmm_matchers[cfg.delta_m], chains, arc_len)
            fp, fr = score(got, truth, arc_len)
            extra |= {"fastmm_precision": fp, "fastmm_recall": fr}
        out.append(
            {
                **extra,
                "track": tid,
                "variant": variant,
                "rate_s": rate,
                "points": len(pts),
                "segments": net.n_segments,
                "arcs": len(src),
                "precision": prec,
                "recall": rec,
                "pieces": s["pieces"],
                "skipped": s["skipped"],
                "seconds": secs,
                "true_m": float(sum(arc_len[e] for e in truth)),
            }
        )
    shutil.rmtree(fmm_cache, ignore_errors=True)
    return out


SCORING = (
    "transition_beta_m",
    "heading_weight",
    "uturn_penalty",
    "speed_weight",
    "route_time_weight",
    "transition_beta_gap",
    "heading_max_gap_m",
    "transition_beta_min_gap_m",
    "transition_beta_max_gap_m",
    "transition_beta_min_dt_s",
    "class_prior_weight",
    "sparse_radius_m",
    "sparse_gap_m",
    "turn_cost_m",
    "posterior_temperature",
    "emission_huber_m",
    "transition_beta_per_s",
    "junction_penalty",
    "route_shape_weight",
    "min_step_m",
)


def _scoring(args: argparse.Namespace) -> dict[str, Any]:
    """The options beyond FMM given on the command line (the rest keep MatchConfig's defaults)."""
    names = (*SCORING, "fallback_delta_m", "reverse_tolerance_m")
    out: dict[str, Any] = {n: getattr(args, n) for n in names if getattr(args, n) is not None}
    if args.fmm_exact:
        out["fmm_exact"] = True
    return out


#: Options of ``--variants`` that are integers.
INTS = ("k", "sparse_k")


def _variants(args: argparse.Namespace) -> list[tuple[str, dict[str, Any]]]:
    """``--variants "exact:fmm_exact=1 nk:transition_beta_m=200,heading_weight=1"``: named
    option sets over the command line's, run on the same network and UBODT."""
    if not args.variants:
        return [("cli", {})]
    out = []
    for item in args.variants.split():
        name, _, opts = item.partition(":")
        kv: dict[str, Any] = {}
        for pair in filter(None, opts.split(",")):
            k, _, v = pair.partition("=")
            kv[k] = bool(int(v)) if k == "fmm_exact" else int(v) if k in INTS else float(v)
        out.append((name, kv))
    return out


def run_kubicka(args: argparse.Namespace) -> None:
    lo, hi = (int(x) for x in args.tracks.split("-"))
    rates = [int(r) for r in args.rates.split(",")]
    base = dict(k=args.k, radius_m=args.radius_m, gps_error_m=args.gps_error_m)
    cfgs = {
        (name, r): MatchConfig(
            **{
                **base,
                "delta_m": 1000.0 if r == 1 else 3000.0,
                **_scoring(args),
                **kv,
            }
        )
        for name, kv in _variants(args)
        for r in rates
    }
    if args.fastmm and any(c.reverse_tolerance_m for c in cfgs.values()):
        # fastmm's reverse_tolerance is a fraction of the edge, ours metres: compare at 0 only.
        raise SystemExit("--fastmm: pass --reverse-tolerance-m 0 (fastmm's unit differs)")
    rows = []
    import csv

    with (KUBICKA / "index.csv").open() as f:
        n_nodes = {r["track_id"]: int(r["n_nodes"]) for r in csv.DictReader(f)}
    for i in range(lo, hi + 1):
        if args.max_nodes and n_nodes.get(f"{i:08d}", 0) > args.max_nodes:
            continue
        for row in kubicka_track(
            f"{i:08d}",
            cfgs,
            with_fastmm=args.fastmm,
            keep_last=args.keep_last,
            diagnose=args.diagnose,
        ):
            rows.append(row)
            print(
                json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()}),
                flush=True,
            )
    print(f"\nconfigs: {[(r, c.__dict__) for r, c in cfgs.items()]}")
    print(
        "subsampled traces: "
        + ("the track's last fix kept (the protocol)" if args.keep_last else "--drop-last")
    )
    print(
        "| variant | rate | tracks | precision (mean) | recall (mean) | "
        "precision (length-weighted) | recall (length-weighted) | splits |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name, r in cfgs:
        sel = _rows_of(rows, name, r)
        w = np.array([x["true_m"] for x in sel])
        p = np.array([x["precision"] for x in sel])
        c = np.array([x["recall"] for x in sel])
        splits = sum(x["pieces"] - 1 for x in sel)
        print(
            f"| {name} | {r} s | {len(sel)} | {p.mean():.4f} | {c.mean():.4f} | "
            f"{np.average(p, weights=w):.4f} | {np.average(c, weights=w):.4f} | {splits} |"
        )
        if args.fastmm:
            fp = np.array([x["fastmm_precision"] for x in sel])
            fc = np.array([x["fastmm_recall"] for x in sel])
            print(
                f"| {r} s fastmm | {len(sel)} | {fp.mean():.4f} | {fc.mean():.4f} | "
                f"{np.average(fp, weights=w):.4f} | {np.average(fc, weights=w):.4f} | |"
            )
    if args.diagnose:
        _print_causes(rows, [*cfgs])
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


def _rows_of(rows: list[dict[str, Any]], variant: str, rate: int) -> list[dict[str, Any]]:
    """The per-track rows of one variant at one rate."""
    return [x for x in rows if x["rate_s"] == rate and x["variant"] == variant]


def _print_causes(rows: list[dict[str, Any]], keys: list[tuple[str, int]]) -> None:
    """The ``--diagnose`` table: wrongly matched km by cause, and the tracks that hold most."""
    print(
        "\n| variant | rate | wrong km | " + " | ".join(CAUSES) + " | fixes with a true candidate "
        "| true beyond k | no true within radius | worst tracks (wrong km) |"
    )
    print("|---|---|---|" + "---|" * len(CAUSES) + "---|---|---|---|")
    for name, r in keys:
        sel = _rows_of(rows, name, r)
        km = {c: sum(x[c] for x in sel) / 1000 for c in CAUSES}
        tot = sum(km.values())
        n = sum(x["fixes"] for x in sel)
        share = sum(x["true_cand_share"] * x["fixes"] for x in sel) / max(n, 1)
        per = sorted(((sum(x[c] for c in CAUSES) / 1000, x["track"]) for x in sel), reverse=True)
        worst = ", ".join(f"{t[-2:]} {w:.1f}" for w, t in per[:6])
        cells = " | ".join(f"{km[c]:.1f} ({km[c] / max(tot, 1e-9):.0%})" for c in CAUSES)
        print(
            f"| {name} | {r} s | {tot:.1f} | {cells} | {share:.1%} | "
            f"{sum(x['true_beyond_k'] for x in sel)} | {sum(x['true_off_radius'] for x in sel)} "
            f"| {worst} |"
        )
    print(
        "\n| variant | rate | wrong km on a first segment (driven) | on a last segment (driven) "
        "| true km before the first fix | after the last fix | recall reachable (mean) |"
    )
    print("|---|---|---|---|---|---|---|")
    for name, r in keys:
        sel = _rows_of(rows, name, r)
        km = {c: sum(x[c] for x in sel) / 1000 for c in ENDS}
        cells = f"{km['start_m']:.1f} ({km['start_driven_m']:.1f}) | {km['end_m']:.1f} "
        cells += f"({km['end_driven_m']:.1f})"
        if sel and "after_last_m" in sel[0]:
            b, a = (sum(x[c] for x in sel) / 1000 for c in ("before_first_m", "after_last_m"))
            unseen = [(x["before_first_m"] + x["after_last_m"]) / x["true_m"] for x in sel]
            reach = 1 - float(np.mean(unseen))
            cells += f" | {b:.1f} | {a:.1f} | {reach:.4f}"
        else:
            cells += " | | |"
        print(f"| {name} | {r} s | {cells} |")


def beijing_truth(cases: list[dict[str, Any]], net: Any) -> tuple[list[set[int]], dict[str, Any]]:
    """The true edge set of every case (on the network), checked against its input.

    * True edges the drivable network leaves out (cycleway, footway, platform) cannot be
      matched: they are not in the true sets (as before) and their length is reported
      (``absent_m``) rather than silently dropped.
    * A case whose fixes run against its true path (the order of their projections along the
      path falls, while the fixes' timestamps in ``sparse_trajectories/`` rise) is listed in
      ``against`` with the share of its true edges whose reverse exists: where it is small the
      path is one-way against the fixes, so no matcher that follows them can reach the truth.
    """
    import pandas as pd
    from shapely.geometry import LineString, Point

    table = pd.read_csv(
        BEIJING / "edges.csv.gz", usecols=["edge_id", "src_node_id", "dst_node_id", "length_m"]
    )
    pairs = set(zip(table.src_node_id, table.dst_node_id, strict=True))
    ends = {
        int(e): (int(a), int(b))
        for e, a, b in zip(table.edge_id, table.src_node_id, table.dst_node_id, strict=True)
    }
    full_len = dict(zip(table.edge_id.tolist(), table.length_m.tolist(), strict=True))
    nodes = pd.read_csv(BEIJING / "nodes.csv.gz", usecols=["node_id", "lon", "lat"])
    nxy = dict(
        zip(nodes.node_id, zip(*net.to_metric(nodes.lon, nodes.lat), strict=True), strict=True)
    )
    in_net = set(net.edge_id.tolist())
    truths: list[set[int]] = []
    info: dict[str, Any] = {"against": [], "absent_m": 0.0, "absent_cases": {}}
    for i, c in enumerate(cases):
        edges = [e for e in c["true_path_edge_ids"] if e is not None]
        line = LineString([nxy[n] for n in c["true_path_node_ids"]])
        x, y = net.to_metric(*np.array(c["sparse_points_lonlat"]).T)
        along = [line.project(Point(a, b)) for a, b in zip(x, y, strict=True)]
        order = float(np.corrcoef(np.arange(len(along)), along)[0, 1])
        if order < -0.5:
            two_way = sum((ends[e][1], ends[e][0]) in pairs for e in edges)
            info["against"].append((i, round(order, 2), f"{two_way}/{len(edges)} two-way"))
        absent = [e for e in edges if e not in in_net]
        if absent:
            info["absent_cases"][i] = round(sum(full_len[e] for e in absent))
            info["absent_m"] += sum(full_len[e] for e in absent)
        truths.append({e for e in edges if e in in_net})
    return truths, info


def beijing_times(cases: list[dict[str, Any]]) -> list[float]:
    """The fixes' timestamps (s), from the source files (``trajectories_lonlat.csv``; the
    cases leave them out). The ``sparse`` set is every 60 s; ``set60`` has real gaps,
    duplicate times among them (the matcher skips those points as duplicates)."""
    import pandas as pd

    tab = pd.read_csv(BEIJING / "trajectories_lonlat.csv")
    out: list[float] = []
    for c in cases:
        f = f"sparse_trajectories/heavyTraj_{c['set']}.coor.txt"
        rows = tab[(tab.file == f) & (tab.traj_index == c["traj_index"])]
        pts = np.array(c["sparse_points_lonlat"])
        if len(rows) != len(pts) or not np.allclose(rows[["lon", "lat"]].to_numpy(), pts):
            raise SystemExit(f"{f} trajectory {c['traj_index']}: fixes differ from the case's")
        out += rows.timestamp_or_placeholder.astype(float).tolist()
    return out


def run_beijing(args: argparse.Namespace) -> None:
    net = network_from_table(
        BEIJING / "edges.csv.gz",
        table=TableConfig(id="edge_id", source="src_node_id", target="dst_node_id", geometry="wkt"),
        config=ALL,
    )
    cases = [
        json.loads(ln) for ln in (BEIJING / "groundtruth_benchmark.jsonl").read_text().splitlines()
    ]
    base = dict(
        k=args.k,
        radius_m=args.radius_m,
        gps_error_m=args.gps_error_m,
        delta_m=args.delta_m,
        threads=args.threads,
        **_scoring(args),
    )
    t0 = time.perf_counter()
    ub = build_ubodt(net, delta_m=args.delta_m)
    print(
        f"beijing: {net.n_segments} segments; UBODT {ub.n_rows} rows "
        f"in {time.perf_counter() - t0:.1f} s"
    )
    ids, lon, lat = [], [], []
    for i, c in enumerate(cases):
        pts = np.array(c["sparse_points_lonlat"])
        ids += [i] * len(pts)
        lon += pts[:, 0].tolist()
        lat += pts[:, 1].tolist()
    trips: dict[str, Any] = {"trip_id": ids, "lon": lon, "lat": lat}
    if args.times:
        trips["t"] = beijing_times(cases)
    length = dict(zip(net.edge_id.tolist(), net.length_m.tolist(), strict=True))
    truths, info = beijing_truth(cases, net)
    true_m = sum(length[e] for t in truths for e in t)
    print(
        f"true paths: {true_m / 1000:.1f} km on the network; {info['absent_m']:.0f} m on classes "
        f"the drivable network leaves out (by case: {info['absent_cases']}), not counted; "
        f"cases whose fixes run against their true path (case, order, two-way true edges), "
        f"left out of the last two columns: {info['against']}"
    )
    against = {i for i, *_ in info["against"]}
    print(
        "| variant | splits | precision (mean / length-weighted) "
        "| recall (mean / length-weighted) | the same without the cases against their path | "
        f"| points/s ({args.threads or 'all'} threads) |"
    )
    print("|---|---|---|---|---|---|---|")
    causes: list[dict[str, Any]] = []
    for name, kv in _variants(args):
        cfg = MatchConfig(**{**base, **kv})
        res = match_trips(net, trips, cfg, ubodt=ub)
        # matched metres per segment: whole segments, or with --driven-ends a piece's first
        # and last segment only from / to its fix's offset
        matched: dict[int, dict[int, float]] = {i: {} for i in range(len(cases))}
        for p in res:
            got = matched[int(p.trip_id)]
            cp = p.cpath.tolist()
            for j, e in enumerate(cp):
                a = p.offset[0] if args.driven_ends and j == 0 else 0.0
                b = p.offset[-1] if args.driven_ends and j == len(cp) - 1 else length[e]
                got[e] = max(got.get(e, 0.0), min(max(b - a, 0.0), length[e]))
        per = []
        for i, truth in enumerate(truths):
            got = matched[i]
            inter = sum(m for e, m in got.items() if e in truth)
            per.append((inter, sum(got.values()), sum(length[e] for e in truth)))
        cells = []
        for sel in (range(len(cases)), [i for i in range(len(cases)) if i not in against]):
            a = np.array([per[i] for i in sel])
            p = np.where(a[:, 1] > 0, a[:, 0] / np.maximum(a[:, 1], 1e-9), 0.0)
            r = np.where(a[:, 2] > 0, a[:, 0] / np.maximum(a[:, 2], 1e-9), 0.0)
            tp, mm, tt = a.sum(0)
            cells += [f"{p.mean():.4f} / {tp / mm:.4f}", f"{r.mean():.4f} / {tp / tt:.4f}"]
        cells.append(f"{len(ids) / res.seconds:,.0f}")
        print(f"| {name} | {res.summary()['splits']} | " + " | ".join(cells) + " |", flush=True)
        if args.diagnose:
            causes += _beijing_causes(net, cases, res, truths, cfg, name)
    if args.diagnose:
        _print_causes(causes, list(dict.fromkeys((x["variant"], 0) for x in causes)))


def _beijing_causes(
    net: Any,
    cases: list[dict[str, Any]],
    res: Any,
    truths: list[set[int]],
    cfg: MatchConfig,
    variant: str,
) -> list[dict[str, Any]]:
    """``--diagnose`` on Beijing: the causes of ``_diagnose`` per case (its arcs are the
    network's segments, each its own chain, so a matched segment counts whole, as the
    scores here count it)."""
    index = {int(e): i for i, e in enumerate(net.edge_id.tolist())}
    chains = [[i] for i in range(net.n_segments)]
    arc_len = np.asarray(net.length_m, np.float64)
    ends = (np.asarray(net.u), np.asarray(net.v))
    pieces: dict[int, list[Any]] = {i: [] for i in range(len(cases))}
    for p in res:
        to_index = np.vectorize(index.__getitem__, otypes=[np.int64])
        pieces[int(p.trip_id)].append(
            dataclasses.replace(p, cpath=to_index(p.cpath), opath=to_index(p.opath))
        )
    out = []
    for i, c in enumerate(cases):
        truth = {index[e] for e in truths[i]}
        pts = np.array(c["sparse_points_lonlat"], np.float64)
        row = _diagnose(net, pts, pieces[i], chains, arc_len, truth, ends, cfg)
        out.append({**row, "variant": variant, "rate_s": 0, "track": f"{i:02d}"})
    return out


def run_sim(args: argparse.Namespace) -> None:
    """The simulator's truth (the setting of ``tests/test_simulate_eval.py``: Helsinki, 3
    vehicles x 0.5 h, a fix every 10 s, seed 2, cleaned; radius 150 m, GPS error 20 m)."""
    import pandas as pd

    from roadpred.cleaning import clean_trips
    from roadpred.network import default_network
    from roadpred.simulate import SimConfig, read_truth, simulate
    from roadpred.simulate_eval import lost_true_segments, matched_segments, matching_accuracy

    net = default_network()
    with tempfile.TemporaryDirectory() as tmp:
        sim = Path(tmp) / "sim"
        simulate(net, sim, config=SimConfig(vehicles=3, hours=0.5, interval_s=10.0, seed=2))
        cleaned, _ = clean_trips(pd.read_parquet(sim / "trips.parquet"))
        paths, fixes = read_truth(sim)
    print("| variant | fix-segment accuracy % | route precision % | route recall % |")
    print("|---|---|---|---|")
    matched = {}
    for name, kv in _variants(args):
        opts = {"radius_m": 150.0, "gps_error_m": 20.0, "threads": 1, **_scoring(args), **kv}
        res = match_trips(net, cleaned, MatchConfig(**opts))
        acc = matching_accuracy(net, res, cleaned, paths, fixes)
        print(
            f"| {name} | {acc['fix_segment_accuracy_pct']:.2f} | "
            f"{acc['route_precision_pct']['overall']:.2f} | "
            f"{acc['route_recall_pct']['overall']:.2f} |",
            flush=True,
        )
        matched[name] = matched_segments(net, res, cleaned)
    if not args.diagnose or len(matched) < 2:
        return
    # The true segments the first variant matched and each other one does not, by where they
    # lie on the true path (``lost_true_segments``): a path that stops short loses them at the end.
    length = np.asarray(net.length_m)
    true_paths = dict(zip(paths["trip_id"].to_numpy(), paths["path"], strict=True))
    base_name, *others = matched
    print(
        f"\n| variant | true segments lost against {base_name}: at the start | inside | at the end "
        "| their length m (of the true paths') |"
    )
    print("|---|---|---|---|---|")
    total = sum(
        float(length[net.index_of(np.unique(np.asarray(p)))].sum()) for p in true_paths.values()
    )
    for name in others:
        lost = {"start": [], "inside": [], "end": []}
        for sid, tp in true_paths.items():
            by = lost_true_segments(
                tp, matched[base_name].get(sid, set()), matched[name].get(sid, set())
            )
            for w, segs in by.items():
                lost[w] += segs
        segs = [s for v in lost.values() for s in v]
        m = float(length[net.index_of(np.asarray(segs, dtype=np.int64))].sum()) if segs else 0.0
        print(
            f"| {name} | {len(lost['start'])} | {len(lost['inside'])} | {len(lost['end'])} "
            f"| {m:.0f} ({m / total:.2%}) |"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("dataset", choices=["kubicka", "beijing", "sim"])
    ap.add_argument("--tracks", default="0-49")
    ap.add_argument("--rates", default="1,30,60")
    ap.add_argument("--k", type=int, default=8)
    ap.add_argument("--radius-m", type=float, default=300.0)
    ap.add_argument("--gps-error-m", type=float, default=50.0)
    ap.add_argument("--delta-m", type=float, default=3000.0, help="Beijing only")
    ap.add_argument(
        "--reverse-tolerance-m", type=float, default=None, help="default: MatchConfig's"
    )
    ap.add_argument("--fallback-delta-m", type=float, default=None)
    for n in SCORING:
        ap.add_argument("--" + n.replace("_", "-"), type=float, default=None)
    ap.add_argument("--fmm-exact", action="store_true", help="score exactly as FMM")
    ap.add_argument("--variants", default="", help="name:opt=v,opt=v ... (space-separated)")
    ap.add_argument("--json", default=None)
    last = ap.add_mutually_exclusive_group()
    last.add_argument(
        "--keep-last",
        dest="keep_last",
        action="store_true",
        default=True,
        help="Kubicka (the default): subsampled traces keep the track's last fix, so they end "
        "where the recording does, as a real trace ends at its last GPS report",
    )
    last.add_argument(
        "--drop-last",
        dest="keep_last",
        action="store_false",
        help="Kubicka: the old protocol (before the ninth round): only the first fix of every "
        "window, so up to one interval of the route after the last kept fix is never observed",
    )
    ap.add_argument("--threads", type=int, default=0, help="Beijing: matcher threads (0 = all)")
    ap.add_argument(
        "--times", action="store_true", help="Beijing: give the fixes' timestamps to the matcher"
    )
    ap.add_argument(
        "--driven-ends",
        action="store_true",
        help="Beijing: count a matched piece's first and last segment only from / to its fix's "
        "offset (the driven part), not whole (an extra view; the true edges stay whole)",
    )
    ap.add_argument(
        "--diagnose",
        action="store_true",
        help="Kubicka and Beijing: wrongly matched length by cause (reverse, off radius, k, "
        "choice, route), the wrong length on the pieces' first / last segments, and (Kubicka) "
        "the true length before the first / after the last kept fix (the recall reachable); "
        "sim: the true segments the first variant matched and each other one does not, at the "
        "start, inside or at the end of the true paths",
    )
    ap.add_argument("--max-nodes", type=int, default=0, help="Kubicka: skip maps with more nodes")
    ap.add_argument(
        "--fastmm", action="store_true", help="Kubicka: also score fastmm, same options"
    )
    args = ap.parse_args()
    if args.dataset == "kubicka":
        run_kubicka(args)
    elif args.dataset == "sim":
        run_sim(args)
    else:
        run_beijing(args)


if __name__ == "__main__":
    main()
