"""The successor-scoring model, its n-gram counts and candidate decoding (issue 11); tiny."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from roadpred._errors import ConfigError
from roadpred.candidates import candidate_decode, candidate_table
from roadpred.dataset import DatasetConfig, dataset_build
from roadpred.decode import decode, predict
from roadpred.evaluate import EvalConfig, evaluate_run
from roadpred.features import NgramCounts, fold_of_rows, segment_attributes
from roadpred.metrics import connected_share
from roadpred.models.base import ModelConfig, SegmentGraph, build_model
from roadpred.models.markov import MarkovChain
from roadpred.models.successor import Side
from roadpred.network import network_from_arrays
from roadpred.nn.filter import SuccessorFilter
from roadpred.train import TrainConfig, train
from synth import FakeNetwork, random_walks, write_matched


def _planar_grid(n: int = 4, spacing: float = 100.0):  # type: ignore[no-untyped-def]
    xy = np.array([(i * spacing, j * spacing) for j in range(n) for i in range(n)], float)
    pairs = []
    for j in range(n):
        for i in range(n):
            a = j * n + i
            if i + 1 < n:
                pairs += [(a, a + 1), (a + 1, a)]
            if j + 1 < n:
                pairs += [(a, a + n), (a + n, a)]
    u = np.array([p[0] for p in pairs])
    v = np.array([p[1] for p in pairs])
    coords = np.empty((2 * len(u), 2))
    coords[0::2], coords[1::2] = xy[u], xy[v]
    hw = ["primary" if (k // 4) % 2 else "residential_link" for k in range(len(u))]
    return network_from_arrays(
        edge_id=np.arange(len(u)) * 3 + 5, u=u, v=v,
        geom_offsets=np.arange(0, 2 * len(u) + 1, 2), coords=coords, planar=True,
        highway=hw, maxspeed_kmh=np.full(len(u), 50.0),
    )  # fmt: skip


def fit_on_grid(tmp: Path, groups: str, decoder: str = "mbr") -> tuple[Any, np.ndarray, Side]:
    """A successor model fitted briefly on walks over a planar grid (network saved in
    ``tmp / "net"``), its held-out windows and their vehicles / times (a third without a
    vehicle)."""
    net = _planar_grid(5)
    net.save(tmp / "net")
    g = SegmentGraph.from_network(net)
    walks = random_walks(net, n_trips=80, length=14, seed=3, n_vehicles=6)
    seqs, trip, veh = [], [], []
    for t, p in enumerate(walks["cpath"]):
        p = g.index_of(p)
        for s in range(0, len(p) - 11, 2):
            seqs.append(p[s : s + 12])
            trip.append(t)
            veh.append(int(walks["vehicle_id"][t]))
    seqs_a, trip_a, veh_a = np.array(seqs), np.array(trip), np.array(veh)
    tim = 1.2e9 + 600.0 * trip_a
    cfg = ModelConfig(
        kind="successor", succ_network=str(tmp / "net"), succ_groups=groups, succ_id_dim=4,
        succ_epochs=1, succ_batch=64, succ_beam=8, succ_decoder=decoder,
    ).resolved(n_segments=g.n_segments, l_in=8, l_out=4)  # fmt: skip
    model: Any = build_model(cfg, g)
    train = trip_a < 60
    model.fit(
        seqs_a[train, :8], seqs_a[train, 8:], trip_a[train], vehicle=veh_a[train], time=tim[train]
    )
    veh_t = veh_a[~train].copy()
    veh_t[::3] = -1
    return model, seqs_a[~train, :8], Side.of(int((~train).sum()), veh_t, tim[~train])


def test_backoff_scores_equal_the_markov_chain(grid: FakeNetwork) -> None:
    g = SegmentGraph.from_network(grid)
    walks = random_walks(grid, n_trips=30, length=12, seed=1)
    seqs = np.array([g.index_of(p) for p in walks["cpath"]])
    for order in (1, 2, 3):
        mc = MarkovChain(ModelConfig(markov_order=order, n_segments=g.n_segments), g)
        mc.fit(seqs[:, :8], seqs[:, 8:])
        counts = NgramCounts.from_windows(seqs, g.n_segments, order)
        q = seqs[:5, :6]
        cand = np.tile(np.arange(g.n_segments), (5, 1))
        gram, ctx = counts.lookup(q, cand)
        mine = counts.backoff_scores(gram, ctx, cand, order=order, alpha=0.4)
        theirs = mc.decode_step(None, torch.as_tensor(q[:, :4]), torch.as_tensor(q[:, 4:]))
        np.testing.assert_allclose(mine, theirs.numpy(), rtol=1e-5, atol=1e-5)


def test_markov_predict_fast_equals_filtered_greedy(grid: FakeNetwork) -> None:
    g = SegmentGraph.from_network(grid)
    walks = random_walks(grid, n_trips=40, length=12, seed=2)
    seqs = np.array([g.index_of(p) for p in walks["cpath"]])
    mc = MarkovChain(ModelConfig(markov_order=2, n_segments=g.n_segments), g)
    mc.fit(seqs[:30, :8], seqs[:30, 8:])
    slow = decode(mc, torch.as_tensor(seqs[30:, :8]), l_out=4, filt=SuccessorFilter(g))
    fast, top = mc.predict_fast(seqs[30:, :8], l_out=4)
    np.testing.assert_array_equal(fast, slow.pred.numpy())
    assert connected_share(fast, seqs[30:, :8], g) == 100.0
    assert top.shape == (10, 5)


def test_candidate_decoders_and_folds() -> None:
    g = SegmentGraph.from_csr([0, 2, 3, 4, 4], [1, 2, 3, 3])  # 0 -> 1 | 2, 1 -> 3, 2 -> 3
    table, deg = candidate_table(g)
    assert table[3, 0] == 3 and deg[3] == 1  # a dead end continues on itself

    def step(seq):  # type: ignore[no-untyped-def]
        cand = table[seq[:, -1], :2]
        lp = np.where(cand == 1, np.log(0.4), np.log(0.6))  # 0 -> 2 likelier
        return cand, np.where(cand >= 0, np.where(cand == 3, 0.0, lp), -np.inf)

    src = np.zeros((1, 1), np.int64)
    greedy, _ = candidate_decode(step, src, l_out=2)
    beam, _ = candidate_decode(step, src, l_out=2, width=4)
    mbr, _ = candidate_decode(step, src, l_out=2, width=4, mbr=True)
    assert greedy.tolist() == beam.tolist() == mbr.tolist() == [[2, 3]]
    groups = np.repeat(np.arange(20), 3)
    fold = fold_of_rows(groups, 4)
    assert all(len(set(fold[groups == k])) == 1 for k in range(20))
    assert set(fold) == {0, 1, 2, 3}


def test_successor_trains_evaluates_and_reloads(tmp_path: Path) -> None:
    net = _planar_grid()
    net.save(tmp_path / "net")
    attrs = segment_attributes(net)
    assert attrs.has_geometry and attrs.link.sum() > 0 and attrs.length.min() > 0
    m = write_matched(random_walks(net, n_trips=40, length=14, seed=0), tmp_path / "m.parquet")
    dataset_build(m, net, out_dir=tmp_path / "data", config=DatasetConfig(l_in=5, l_out=3))
    mcfg = ModelConfig(
        kind="successor",
        succ_network=str(tmp_path / "net"), succ_epochs=2, succ_batch=64,
        succ_groups="counts,geom,road,fourier,context,id", succ_id_dim=4,
    )  # fmt: skip
    run = tmp_path / "run"
    train(tmp_path / "data", out_dir=run, model_config=mcfg,
          config=TrainConfig(progress=False))  # fmt: skip
    res = evaluate_run(run, config=EvalConfig(split="test"))
    assert res["connected_pct"] == 100.0 and 0 <= res["amr"] <= 100
    from roadpred.train import load_run

    loaded = load_run(run)
    model = loaded.model
    src, _ = loaded.dataset.part("test")
    fast, _ = predict(model, src, l_out=3)  # type: ignore[arg-type]
    slow = decode(model, torch.as_tensor(src), l_out=3)  # type: ignore[arg-type]
    greedy, _ = model.predict_fast(src, l_out=3, decoder="greedy")  # type: ignore[operator]
    np.testing.assert_array_equal(greedy, slow.pred.numpy())
    assert fast.shape == greedy.shape
    again = build_model(loaded.model_config, loaded.dataset.graph)
    again.load_state_dict(model.state_dict())
    np.testing.assert_array_equal(again.predict_fast(src, l_out=3)[0], fast)  # type: ignore[operator]


def test_vehicle_counts_are_out_of_fold_by_trip(grid: FakeNetwork) -> None:
    """A training window's vehicle counts hold its vehicle's *other* trips, never its own."""
    from roadpred.models.successor import Side

    g = SegmentGraph.from_network(grid)
    walks = random_walks(grid, n_trips=60, length=14, seed=4, n_vehicles=5)
    paths = [g.index_of(p) for p in walks["cpath"]]
    seqs, trip, veh = [], [], []
    for t, p in enumerate(paths):
        for s in range(len(p) - 11):
            seqs.append(p[s : s + 12])
            trip.append(t)
            veh.append(int(walks["vehicle_id"][t]))
    seqs_a, trip_a, veh_a = np.array(seqs), np.array(trip), np.array(veh)
    veh_a[trip_a == 0] = -1  # one trip of unknown vehicle: never counted, never found
    cfg = ModelConfig(kind="successor", succ_groups="counts,vehicle", succ_vehicle_orders=2)
    model = build_model(cfg.resolved(n_segments=g.n_segments, l_in=8, l_out=4), g)
    side = Side.of(len(seqs_a), veh_a)
    fold, _, vfolds = model.count_folds(seqs_a, trip_a, side, 3)  # type: ignore[operator]
    rows = np.arange(len(seqs_a))
    ctx, nxt = seqs_a[:, 6:8], seqs_a[:, 8]  # order 2 at the first output position
    oof = np.zeros(len(seqs_a))
    for f in range(3):
        r = rows[fold == f]
        gram, _ = vfolds[f].lookup_flat(seqs_a[r, :8], np.arange(len(r)), nxt[r], key=veh_a[r])
        oof[r] = gram[1]
    full, _ = model.vcounts.lookup_flat(seqs_a[:, :8], rows, nxt, key=veh_a)
    # brute force: the same (vehicle, last two, next) in windows of other folds, any position
    want = np.zeros(len(seqs_a))
    for i in rows[veh_a >= 0]:
        other = (fold != fold[i]) & (veh_a == veh_a[i])
        s = seqs_a[other]
        for p in range(2, 12):
            want[i] += np.sum((s[:, p - 2 : p] == ctx[i]).all(axis=1) & (s[:, p] == nxt[i]))
    np.testing.assert_array_equal(oof, want)
    assert (oof[veh_a < 0] == 0).all() and (full[1][veh_a < 0] == 0).all()
    # the full table counts every window's own trip, the fold tables never do
    known = veh_a >= 0
    assert (full[1][known] > oof[known]).all()
    assert (oof[known] > 0).any()  # the vehicle's other trips do show up


def test_new_groups_train_reload_and_degrade_without_vehicle(tmp_path: Path) -> None:
    net = _planar_grid()
    net.save(tmp_path / "net")
    df = random_walks(net, n_trips=40, length=14, seed=0, n_vehicles=6)
    df["cpath_index"] = [list(range(len(c))) for c in df["cpath"]]
    df["t"] = [[1.2e9 + 3600.0 * i + 10 * j for j in range(len(c))] for i, c in enumerate(df.cpath)]
    m = write_matched(df, tmp_path / "m.parquet")
    dcfg = DatasetConfig(l_in=5, l_out=3, split="trip")
    dataset_build(m, net, out_dir=tmp_path / "data", config=dcfg)
    mcfg = ModelConfig(
        kind="successor", succ_network=str(tmp_path / "net"), succ_epochs=1, succ_batch=64,
        succ_groups="counts,geom,vehicle,time,smooth,gru,ahead", succ_heads=2,
    )  # fmt: skip
    run = tmp_path / "run"
    train(tmp_path / "data", out_dir=run, model_config=mcfg, config=TrainConfig(progress=False))
    res = evaluate_run(run, config=EvalConfig(split="test"))
    assert res["connected_pct"] == 100.0 and 0 <= res["amr"] <= 100
    from roadpred.train import load_run

    loaded = load_run(run)
    model = loaded.model
    d = loaded.dataset
    src, _ = d.part("test")
    te = d.split == 2
    with_side, _ = model.predict_fast(src, l_out=3, vehicle=d.vehicle[te], time=d.time[te])  # type: ignore[operator]
    without, _ = model.predict_fast(src, l_out=3)  # type: ignore[operator]
    unknown, _ = model.predict_fast(src, l_out=3, vehicle=np.full(len(src), -1))  # type: ignore[operator]
    np.testing.assert_array_equal(without, unknown)  # None = "no vehicle history"
    assert with_side.shape == without.shape
    f = model.features(src, model.counts)  # type: ignore[operator]
    assert np.isfinite(f.feats).all() and f.path.shape == (len(src), 8, 6)
    again = build_model(loaded.model_config, d.graph)
    again.load_state_dict(model.state_dict())
    again_pred, _ = again.predict_fast(src, l_out=3, vehicle=d.vehicle[te], time=d.time[te])  # type: ignore[operator]
    np.testing.assert_array_equal(again_pred, with_side)


def test_discounted_probabilities_sum_to_one_over_the_candidates() -> None:
    from roadpred.features import discounted_logp

    # one context seen 10 times: continuations a 7, b 3, c 0 (3 candidates); order 2 unseen
    gram = np.array([[7.0, 3.0, 0.0], [0.0, 0.0, 0.0]])
    ctx = np.array([[10.0] * 3, [0.0] * 3])
    types = np.array([[2.0] * 3, [0.0] * 3])
    lp = discounted_logp(gram, ctx, types, np.full(3, 3.0), discount=0.75)
    p1 = np.exp(lp[0])
    np.testing.assert_allclose(p1, [(6.25 + 0.5) / 10, (2.25 + 0.5) / 10, 0.5 / 10])
    np.testing.assert_allclose(p1.sum(), 1.0)
    np.testing.assert_allclose(lp[1], lp[0])  # unseen order 2: order 1's estimate


def test_ahead_features_are_out_of_fold_by_trip(grid: FakeNetwork) -> None:
    """The lookahead counts of a training window come from the other folds' trips only: the
    best ``log P(n | last, cand)`` over the candidate's successors ``n`` equals a brute-force
    count over the windows of the other folds, and differs from the all-windows table (where
    the window's own trip leaks in)."""
    g = SegmentGraph.from_network(grid)
    walks = random_walks(grid, n_trips=60, length=14, seed=5)
    paths = [g.index_of(p) for p in walks["cpath"]]
    seqs, trip = [], []
    for t, p in enumerate(paths):
        for s in range(len(p) - 11):
            seqs.append(p[s : s + 12])
            trip.append(t)
    seqs_a, trip_a = np.array(seqs), np.array(trip)
    cfg = ModelConfig(kind="successor", succ_groups="ahead", succ_ahead_orders=2)
    model = build_model(cfg.resolved(n_segments=g.n_segments, l_in=8, l_out=4), g)
    from roadpred.models.successor import Side

    fold, folds, _ = model.count_folds(seqs_a, trip_a, Side.unknown(len(seqs_a)), 3)  # type: ignore[operator]
    col = 4 + 4  # after the step one-hot: order 1 (4 columns), then order 2's best log P
    rows = np.arange(len(seqs_a))
    leaked = 0
    for i in rows[:: max(1, len(rows) // 40)]:
        src = seqs_a[i : i + 1, :8]
        f = model.features(src, folds[fold[i]])  # type: ignore[operator]
        full = model.features(src, model.counts)  # type: ignore[operator]
        other = seqs_a[fold != fold[i]]
        last = src[0, -1]
        for j, c in enumerate(f.cand[0, f.col]):
            best = -np.inf
            ctx = sum(
                int(np.sum((other[:, p - 2] == last) & (other[:, p - 1] == c)))
                for p in range(2, 12)
            )
            for n in g.successors(int(c)):
                gram = sum(
                    int(
                        np.sum(
                            (other[:, p - 2] == last) & (other[:, p - 1] == c) & (other[:, p] == n)
                        )
                    )
                    for p in range(2, 12)
                )
                if gram:
                    best = max(best, np.log(gram / ctx))
            want = (best if np.isfinite(best) else -10.0) / 5.0
            np.testing.assert_allclose(f.feats[j, col], want, rtol=1e-5, atol=1e-6)
            leaked += int(full.feats[j, col] != f.feats[j, col])
    assert leaked > 0  # the all-windows table does see the window's own trip


def test_ensemble_heads_average_probabilities(grid: FakeNetwork) -> None:
    """``succ_heads``: every head trains on its own loss; the model's distribution is the mean of
    the heads' probabilities (normalised over the candidates)."""
    g = SegmentGraph.from_network(grid)
    walks = random_walks(grid, n_trips=30, length=12, seed=6)
    seqs = np.array([g.index_of(p) for p in walks["cpath"]])
    cfg = ModelConfig(kind="successor", succ_groups="counts,geom", succ_heads=3, succ_epochs=1)
    torch.manual_seed(0)
    model = build_model(cfg.resolved(n_segments=g.n_segments, l_in=8, l_out=4), g)
    model.fit(seqs[:, :8], seqs[:, 8:], np.arange(len(seqs)))  # type: ignore[operator]
    f = model.features(seqs[:, :8], model.counts)  # type: ignore[operator]
    with torch.no_grad():
        heads = model.score(f, per_head=True)  # type: ignore[operator]
        mixed = model.score(f)  # type: ignore[operator]
    assert heads.shape == (3, *f.cand.shape)
    want = torch.log(torch.exp(heads).mean(dim=0))
    ok = torch.from_numpy(f.cand >= 0)
    torch.testing.assert_close(mixed[ok], want[ok])
    torch.testing.assert_close(
        torch.exp(mixed).sum(dim=1), torch.ones(len(seqs), dtype=mixed.dtype)
    )
    assert not torch.allclose(heads[0][ok], heads[1][ok])  # different initialisations


def _check_group_needs_its_columns(  # type: ignore[no-untyped-def]
    model, src, tgt, m, net, mcfg, tmp_path: Path, *, width: int, column: str, **given
) -> None:
    """A group that reads a dataset's per-window ``column`` (the last ``width`` features):
    zero without it, decodes with it (``given``), and a dataset built without the column
    cannot train it: the error names the flag (``--fixes`` for ``fix``, ``--prefix``)."""
    bare = model.features(src, model.counts)
    assert (bare.feats[:, -width:] == 0).all()
    got, _ = model.predict_fast(src, l_out=3, **given)
    assert got.shape == tgt.shape
    plain = dataset_build(
        m, net, out_dir=tmp_path / "plain", config=DatasetConfig(l_in=5, l_out=3, split="trip")
    )
    assert np.isnan(getattr(plain, column)).all()
    flag = {"fix": "--fixes", "prefix": "--prefix"}[column]
    with pytest.raises(ConfigError, match=flag):
        train(tmp_path / "plain", out_dir=tmp_path / "run2", model_config=mcfg,
              config=TrainConfig(progress=False))  # fmt: skip


def test_speed_group_uses_the_windows_fixes(tmp_path: Path) -> None:
    """The ``speed`` group: the speed between the window's last two fixes (dataset ``fix``),
    the metres past the last fix growing with the predicted steps; unknown without fixes."""
    from roadpred.models.successor import N_SPEED, Side

    net = _planar_grid()  # 100 m segments, maxspeed 50 km/h
    net.save(tmp_path / "net")
    df = random_walks(net, n_trips=30, length=14, seed=1, n_vehicles=3)
    # a fix every second segment, 10 s apart (20 m/s over 200 m), 25 m into its segment
    df["cpath_index"] = [list(range(0, len(c), 2)) for c in df["cpath"]]
    df["t"] = [[1.2e9 + 10.0 * j for j in range(len(p))] for p in df["cpath_index"]]
    df["offsets"] = [[25.0] * len(p) for p in df["cpath_index"]]
    m = write_matched(df, tmp_path / "m.parquet")
    dcfg = DatasetConfig(l_in=5, l_out=3, split="trip", fixes=True)
    d = dataset_build(m, net, out_dir=tmp_path / "data", config=dcfg)
    np.testing.assert_allclose(d.fix[:, 1:3], [[10.0, 200.0]] * len(d))
    mcfg = ModelConfig(
        kind="successor", succ_network=str(tmp_path / "net"), succ_epochs=1, succ_batch=64,
        succ_groups="counts,speed",
    )  # fmt: skip
    run = tmp_path / "run"
    train(tmp_path / "data", out_dir=run, model_config=mcfg, config=TrainConfig(progress=False))
    res = evaluate_run(run, config=EvalConfig(split="test"))
    assert res["connected_pct"] == 100.0
    from roadpred.train import load_run

    loaded = load_run(run)
    model = loaded.model
    src, tgt = d.part("test")
    fix = d.fix[d.split == 2]
    side = Side.of(len(src), fix=fix)
    f = model.features(src, model.counts, side)  # type: ignore[operator]
    sp = f.feats[:, -N_SPEED:]
    np.testing.assert_allclose(sp[:, 0], 1.0)  # known
    np.testing.assert_allclose(sp[:, 1], 20.0 / 15.0, rtol=1e-6)
    np.testing.assert_allclose(sp[:, 4], 20.0 / (50.0 / 3.6), rtol=1e-5)
    ahead = fix[f.row, 3]
    np.testing.assert_allclose(sp[:, 3], np.log1p(ahead) / 7.0, rtol=1e-5)
    # one step further: the step's segment (100 m) is added to the metres past the last fix
    f2 = model.features(np.concatenate([src, tgt[:, :1]], axis=1), model.counts, side)  # type: ignore[operator]
    np.testing.assert_allclose(
        f2.feats[:, -N_SPEED + 3], np.log1p(fix[f2.row, 3] + 100.0) / 7.0, rtol=1e-5
    )
    # without fixes: the whole group is zero ("unknown"); a dataset without --fixes refuses it
    _check_group_needs_its_columns(
        model, src, tgt, m, net, mcfg, tmp_path, width=N_SPEED, column="fix", fix=fix
    )


def test_route_group_finds_the_detour_of_a_hand_made_path(tmp_path: Path) -> None:
    """The ``route`` group on the grid (100 m segments, right angles): the path
    0->1->2->6->5->9 (east, east, north, west, north), then each successor of its end (node 9).
    From the end of the anchor 4 back (1->2, node 2) the path via 9->13 or 9->8 is as short as
    any route there (400 m), via 9->10 or 9->5 it is a 200 m detour (both nodes are 200 m from
    node 2); turn-priced (100 m a radian) via 9->13 it is 3 pi / 2 of turns against the pi of the
    best route (two lefts). Nothing but the path and the network is used; the checkpoint keeps
    the graph."""
    from roadpred.models.successor import N_ROUTE, ROUTE_BACK

    net = _planar_grid()
    net.save(tmp_path / "net")
    m = write_matched(random_walks(net, n_trips=30, length=14, seed=2), tmp_path / "m.parquet")
    d = dataset_build(m, net, out_dir=tmp_path / "data",
                      config=DatasetConfig(l_in=5, l_out=3, split="trip"))  # fmt: skip
    mcfg = ModelConfig(
        kind="successor", succ_network=str(tmp_path / "net"), succ_epochs=1, succ_batch=64,
        succ_groups="counts,route",
    )  # fmt: skip
    run = tmp_path / "run"
    train(tmp_path / "data", out_dir=run, model_config=mcfg, config=TrainConfig(progress=False))
    assert evaluate_run(run, config=EvalConfig(split="test"))["connected_pct"] == 100.0
    from roadpred.train import load_run

    model = load_run(run).model  # the route graph from the checkpoint, not the network
    uv = {(int(a), int(b)): i for i, (a, b) in enumerate(zip(net.u, net.v, strict=True))}
    path = [uv[p] for p in ((0, 1), (1, 2), (2, 6), (6, 5), (5, 9))]
    f = model.features(np.array([path]), model.counts)  # type: ignore[operator]
    r = f.feats[:, -N_ROUTE:]
    end = {int(net.v[c]): i for i, c in enumerate(f.cand[0, f.col])}
    assert sorted(end) == [5, 8, 10, 13]
    a4 = 3 * 2 * ROUTE_BACK.index(4)  # the anchor 4 back, plain length: detour, ratio, flag
    detour = np.expm1(r[:, a4] * 7.0)
    for node, want in ((13, 0.0), (8, 0.0), (10, 200.0), (5, 200.0)):
        np.testing.assert_allclose(detour[end[node]], want, atol=1e-3)
        np.testing.assert_allclose(r[end[node], a4 + 1], (400.0 - want) / 400.0, rtol=1e-6)
        assert r[end[node], a4 + 2] == (want == 0.0)
    # turn-priced: 400 m + 3 pi/2 * 100 along, 400 m + pi * 100 at least
    turned = np.expm1(r[end[13], a4 + 3] * 7.0)
    np.testing.assert_allclose(turned, 50.0 * np.pi, rtol=1e-4)
    assert r[end[13], a4 + 5] == 0.0
    # the anchor 2 back (6->5, node 5): 9->5 returns there, a 200 m detour over no route at all
    a2 = 3 * 2 * ROUTE_BACK.index(2)
    np.testing.assert_allclose(np.expm1(r[end[5], a2] * 7.0), 200.0, atol=1e-3)
    np.testing.assert_allclose(r[end[5], a2 + 1], 0.0, atol=1e-6)
    # a row's features do not depend on the other rows of the batch, and at the next step the
    # predicted segment is part of the path (9->10 then from node 10: back toward node 9 is a
    # detour from every anchor)
    both = model.features(np.array([path, path[::-1]]), model.counts)  # type: ignore[operator]
    np.testing.assert_array_equal(both.feats[both.row == 0], f.feats)
    step2 = model.features(np.array([[*path, uv[(9, 10)]]]), model.counts)  # type: ignore[operator]
    ends2 = {int(net.v[c]): i for i, c in enumerate(step2.cand[0, step2.col])}
    assert step2.feats[ends2[9], -N_ROUTE + a4 + 2] == 0.0
    # without a network the group cannot be fitted: the error names succ_network
    bare = build_model(ModelConfig(kind="successor", succ_groups="counts,route").resolved(
        n_segments=d.n_segments, l_in=5, l_out=3), d.graph)  # fmt: skip
    src, tgt = d.part("train")
    with pytest.raises(ConfigError, match="succ_network"):
        bare.fit(src, tgt)  # type: ignore[operator]


def test_prefix_group_uses_the_piece_so_far(tmp_path: Path) -> None:
    """The ``prefix`` group (dataset ``prefix``, ``dataset build --prefix``): the anchors known
    as far as the piece goes back, the straightness and metres of the path so far growing with
    the predicted steps, the age; zero ("unknown") without the columns; a dataset built without
    ``--prefix`` cannot train it."""
    from roadpred.models.successor import N_PREFIX, Side

    net = _planar_grid(6)  # 100 m segments
    net.save(tmp_path / "net")
    df = random_walks(net, n_trips=30, length=40, seed=4, n_vehicles=3)
    df["cpath_index"] = [list(range(0, len(c), 2)) for c in df["cpath"]]
    df["t"] = [[1.2e9 + 10.0 * j for j in range(len(p))] for p in df["cpath_index"]]
    df["offsets"] = [[25.0] * len(p) for p in df["cpath_index"]]
    m = write_matched(df, tmp_path / "m.parquet")
    dcfg = DatasetConfig(l_in=5, l_out=3, split="trip", prefix=True)
    d = dataset_build(m, net, out_dir=tmp_path / "data", config=dcfg)
    assert np.isfinite(d.prefix[:, 2]).any() and np.isnan(d.prefix[:, 2]).any()
    mcfg = ModelConfig(
        kind="successor", succ_network=str(tmp_path / "net"), succ_epochs=1, succ_batch=64,
        succ_groups="counts,geom,prefix",
    )  # fmt: skip
    run = tmp_path / "run"
    train(tmp_path / "data", out_dir=run, model_config=mcfg, config=TrainConfig(progress=False))
    assert evaluate_run(run, config=EvalConfig(split="test"))["connected_pct"] == 100.0
    from roadpred.train import load_run

    model = load_run(run).model
    src, tgt = d.part("test")
    pre = d.prefix[d.split == 2]
    side = Side.of(len(src), prefix=pre)
    f = model.features(src, model.counts, side)  # type: ignore[operator]
    x = f.feats[:, -N_PREFIX:].astype(np.float64)
    a = model.attrs  # type: ignore[attr-defined]
    r = f.row
    np.testing.assert_array_equal(x[:, 0], 1.0)  # the piece's first segment: always known
    np.testing.assert_array_equal(x[:, 10], np.isfinite(pre[r, 1]))  # 16 back
    np.testing.assert_array_equal(x[:, 13], np.isfinite(pre[r, 2]))  # 32 back
    assert (x[~np.isfinite(pre[r, 2]), 14:16] == 0).all()
    dist = np.hypot(*(a.end[src[:, -1]] - a.start[pre[:, 0].astype(np.int64)]).T)
    np.testing.assert_allclose(x[:, 6], np.minimum(dist / pre[:, 4], 1.5)[r], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(x[:, 7], np.log1p(pre[r, 4]) / 10.0, rtol=1e-5)
    np.testing.assert_allclose(x[:, 9], np.log1p(pre[r, 3]) / 5.0, rtol=1e-5)
    np.testing.assert_array_equal(x[:, 16], 1.0)  # a fix on the piece's first segment
    np.testing.assert_allclose(x[:, 17], np.log1p(pre[r, 5]) / 8.0, rtol=1e-5)
    # the heading against the long bearing: the candidate's heading minus the bearing
    ang = (
        a.head[f.cand[r, f.col]]
        - np.arctan2(*(a.end[src[:, -1]] - a.start[pre[:, 0].astype(np.int64)]).T[::-1])[r]
    )
    far = dist[r] >= 1.0
    np.testing.assert_allclose(x[far, 1], np.cos(ang[far]), atol=1e-5)
    # one step further: its 100 m segment and one segment more on the path so far
    f2 = model.features(np.concatenate([src, tgt[:, :1]], axis=1), model.counts, side)  # type: ignore[operator]
    x2 = f2.feats[:, -N_PREFIX:].astype(np.float64)
    np.testing.assert_allclose(x2[:, 7], np.log1p(pre[f2.row, 4] + 100.0) / 10.0, rtol=1e-5)
    np.testing.assert_allclose(x2[:, 9], np.log1p(pre[f2.row, 3] + 1.0) / 5.0, rtol=1e-5)
    # without the columns: the whole group is zero ("unknown"); without --prefix: refused
    _check_group_needs_its_columns(
        model, src, tgt, m, net, mcfg, tmp_path, width=N_PREFIX, column="prefix", prefix=pre
    )
