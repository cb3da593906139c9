"""STATVTPred and its batched local graphs (roadpred.models.statvtpred, roadpred.nn.graph)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from roadpred._errors import ConfigError, NetworkError
from roadpred.models.base import SequenceModel
from roadpred.models.statvtpred import STATVTPred, StatvtpredConfig
from roadpred.nn.graph import (
    EDGE_CENTER_TO_PRED,
    EDGE_CENTER_TO_SUCC,
    EDGE_PRED_TO_CENTER,
    EDGE_SELF,
    EDGE_SUCC_TO_CENTER,
    LocalGraphAttention,
    csr_to_tensors,
    local_graph,
)
from roadpred.segment_graph import predecessors_csr


@pytest.fixture(autouse=True, scope="module")
def _one_thread() -> Iterator[None]:
    """Tiny models run fastest on one thread; on a shared machine two threads mostly spin."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# ---- small graphs ------------------------------------------------------------------------------


@dataclass
class Graph:
    """The part of RoadNetwork the model reads: successor / predecessor CSR (uint32)."""

    succ_offsets: npt.NDArray[np.uint32]
    succ: npt.NDArray[np.uint32]
    pred_offsets: npt.NDArray[np.uint32]
    pred: npt.NDArray[np.uint32]

    @property
    def n_segments(self) -> int:
        return len(self.succ_offsets) - 1


def _csr(lists: list[list[int]]) -> tuple[npt.NDArray[np.uint32], npt.NDArray[np.uint32]]:
    off = np.zeros(len(lists) + 1, dtype=np.uint32)
    off[1:] = np.cumsum([len(x) for x in lists])
    flat = np.array([x for lst in lists for x in sorted(lst)], dtype=np.uint32)
    return off, flat


def graph_from_successors(succ: list[list[int]]) -> Graph:
    pred: list[list[int]] = [[] for _ in succ]
    for a, bs in enumerate(succ):
        for b in bs:
            pred[b].append(a)
    so, s = _csr(succ)
    po, p = _csr(pred)
    return Graph(so, s, po, p)


def grid_graph(n: int) -> Graph:
    """Directed segments of an ``n x n`` street grid (both ways); b follows a iff v(a) == u(b)."""
    u, v = [], []
    for i in range(n):
        for j in range(n):
            node = i * n + j
            if j + 1 < n:
                u += [node, node + 1]
                v += [node + 1, node]
            if i + 1 < n:
                u += [node, node + n]
                v += [node + n, node]
    uu, vv = np.array(u), np.array(v)
    succ = [np.flatnonzero(uu == vv[a]).tolist() for a in range(len(uu))]
    return graph_from_successors(succ)


def random_graph(rng: np.random.Generator, n: int, max_deg: int) -> Graph:
    succ = [
        rng.choice(n, size=min(n, int(rng.integers(0, max_deg + 1))), replace=False).tolist()
        for _ in range(n)
    ]
    return graph_from_successors(succ)


def random_walk_windows(
    g: Graph, *, n: int, l_in: int, l_out: int, seed: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Windows cut from random walks without U-turns; one target per distinct input."""
    rng = np.random.default_rng(seed)
    seen: dict[tuple[int, ...], list[int]] = {}
    while len(seen) < n:
        walk = [int(rng.integers(g.n_segments))]
        while len(walk) < l_in + l_out:
            a = walk[-1]
            # no U-turn: grid_graph stores the two directions of a street as segments 2k, 2k + 1
            nxt = [int(b) for b in g.succ[g.succ_offsets[a] : g.succ_offsets[a + 1]] if b != a ^ 1]
            walk.append(int(rng.choice(nxt)))
        seen.setdefault(tuple(walk[:l_in]), walk[l_in:])
    src = torch.tensor(list(seen.keys()), dtype=torch.int64)
    tgt = torch.tensor(list(seen.values()), dtype=torch.int64)
    return src, tgt


def tiny_config(n_segments: int, **kw: object) -> StatvtpredConfig:
    base: dict[str, object] = dict(
        n_segments=n_segments,
        d_model=32,
        heads=2,
        gat_heads=2,
        edge_dim=4,
        temporal_layers=1,
        fusion_layers=1,
        decoder_layers=1,
        d_ff=64,
        dropout=0.0,
        l_in=4,
        l_out=3,
    )
    base.update(kw)
    return StatvtpredConfig(**base)  # type: ignore[arg-type]


def greedy(model: STATVTPred, src: torch.Tensor, l_out: int) -> torch.Tensor:
    memory = model.encode(src)
    prefix = src.new_zeros((src.shape[0], 0))
    for _ in range(l_out):
        nxt = model.decode_step(memory, src, prefix).argmax(-1, keepdim=True)
        prefix = torch.cat([prefix, nxt], dim=1)
    return prefix


# ---- local graph -------------------------------------------------------------------------------


def reference_local_graph(
    centers: list[int], g: Graph
) -> tuple[list[int], list[int], set[tuple[int, int, int]]]:
    """Per-sample construction, written plainly: (segment per node, centre rows, typed edges)."""
    segment: list[int] = []
    center_rows: list[int] = []
    edges: set[tuple[int, int, int]] = set()
    for c in centers:
        row = len(segment)
        center_rows.append(row)
        preds = g.pred[g.pred_offsets[c] : g.pred_offsets[c + 1]].tolist()
        succs = g.succ[g.succ_offsets[c] : g.succ_offsets[c + 1]].tolist()
        segment.append(c)
        for p in preds:
            r = len(segment)
            segment.append(p)
            edges |= {(r, row, EDGE_PRED_TO_CENTER), (row, r, EDGE_CENTER_TO_PRED)}
        for s in succs:
            r = len(segment)
            segment.append(s)
            edges |= {(r, row, EDGE_SUCC_TO_CENTER), (row, r, EDGE_CENTER_TO_SUCC)}
        edges |= {(r, r, EDGE_SELF) for r in range(row, len(segment))}
    return segment, center_rows, edges


def _tensors(g: Graph) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    so, s = csr_to_tensors(g.succ_offsets, g.succ)
    po, p = csr_to_tensors(g.pred_offsets, g.pred)
    return so, s, po, p


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 30),
    max_deg=st.integers(0, 6),
    n_centers=st.integers(0, 40),
)
def test_local_graph_equals_per_sample_reference(
    seed: int, n: int, max_deg: int, n_centers: int
) -> None:
    rng = np.random.default_rng(seed)
    g = random_graph(rng, n, max_deg)
    centers = rng.integers(0, n, size=n_centers).tolist()  # repeats on purpose
    lg = local_graph(torch.tensor(centers, dtype=torch.int64), *_tensors(g))
    segment, center_rows, edges = reference_local_graph(centers, g)
    assert lg.segment.tolist() == segment
    assert lg.center.tolist() == center_rows
    got = list(zip(*lg.edge_index.tolist(), lg.edge_type.tolist(), strict=True))
    assert len(got) == len(set(got)) == len(edges)
    assert set(got) == edges


def test_local_graph_of_a_hand_made_graph() -> None:
    # 0 -> 1 -> 2 -> 0, and 0 -> 2
    g = graph_from_successors([[1, 2], [2], [0]])
    lg = local_graph(torch.tensor([0]), *_tensors(g))
    # centre 0, predecessor 2, successors 1 and 2
    assert lg.segment.tolist() == [0, 2, 1, 2]
    assert lg.center.tolist() == [0]
    assert lg.edge_index.shape == (2, 2 * 3 + 4)


def test_csr_to_tensors_rejects_bad_offsets() -> None:
    with pytest.raises(ValueError, match="end at len"):
        csr_to_tensors(np.array([0, 1, 3], dtype=np.uint32), np.array([1, 0], dtype=np.uint32))
    with pytest.raises(ValueError, match="non-decreasing"):
        csr_to_tensors(np.array([0, 2, 1, 2], dtype=np.uint32), np.array([1, 0], dtype=np.uint32))


def test_local_graph_attention_shapes_and_repr() -> None:
    g = graph_from_successors([[1, 2], [2], [0]])
    lg = local_graph(torch.tensor([0, 1, 1]), *_tensors(g))
    layer = LocalGraphAttention(16, heads=4, layers=2, edge_dim=8)
    out = layer(torch.randn(lg.num_nodes, 16), lg)
    assert out.shape == (lg.num_nodes, 16)
    assert repr(layer) == "LocalGraphAttention(16, heads=4, layers=2, edge_dim=8)"
    with pytest.raises(ValueError, match="divisible"):
        LocalGraphAttention(10, heads=4)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 25), max_deg=st.integers(0, 5))
def test_predecessors_csr(seed: int, n: int, max_deg: int) -> None:
    g = random_graph(np.random.default_rng(seed), n, max_deg)
    off, pred = predecessors_csr(g.succ_offsets, g.succ)
    assert off.tolist() == g.pred_offsets.tolist()
    assert pred.tolist() == g.pred.tolist()


# ---- the model ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def grid() -> Graph:
    return grid_graph(4)


def test_model_implements_sequence_model(grid: Graph) -> None:
    g = grid
    assert isinstance(STATVTPred(tiny_config(g.n_segments), g), SequenceModel)


@pytest.mark.parametrize(("b", "l_in", "l_out"), [(1, 1, 1), (3, 4, 3), (7, 8, 4), (16, 2, 5)])
def test_shapes(grid: Graph, b: int, l_in: int, l_out: int) -> None:
    g = grid
    torch.manual_seed(0)
    model = STATVTPred(tiny_config(g.n_segments, l_in=l_in, l_out=l_out), g).eval()
    src = torch.randint(0, g.n_segments, (b, l_in))
    tgt = torch.randint(0, g.n_segments, (b, l_out))
    memory = model.encode(src)
    assert memory.shape == (b, l_in, 32)
    for t in range(l_out):
        assert model.decode_step(memory, src, tgt[:, :t]).shape == (b, g.n_segments)
    assert model(src, tgt).shape == (b, l_out, 32)
    assert model.project(model(src, tgt)).shape == (b, l_out, g.n_segments)
    idx = torch.tensor([0, 0, b - 1])
    assert torch.equal(model.select(memory, idx), memory[idx])
    # Teacher forcing and step-by-step decoding agree position by position.
    with torch.no_grad():
        full = model.project(model(src, tgt))
        steps = torch.stack([model.decode_step(memory, src, tgt[:, :t]) for t in range(l_out)], 1)
    torch.testing.assert_close(full, steps, rtol=1e-5, atol=1e-5)


@dataclass
class SuccessorsOnly:
    succ_offsets: npt.NDArray[np.int64]
    succ: npt.NDArray[np.int64]


def test_graph_with_successors_only_gives_the_same_model(grid: Graph) -> None:
    g = grid
    src = torch.randint(0, g.n_segments, (5, 4), generator=torch.Generator().manual_seed(0))
    outs = []
    for graph in (g, SuccessorsOnly(g.succ_offsets.astype(np.int64), g.succ.astype(np.int64))):
        torch.manual_seed(0)
        model = STATVTPred(tiny_config(g.n_segments), graph).eval()  # type: ignore[arg-type]
        with torch.no_grad():
            outs.append(model.encode(src))
    assert torch.equal(outs[0], outs[1])


def test_batch_rows_are_independent(grid: Graph) -> None:
    """Sharing local graphs of repeated segments across a batch changes no row's output."""
    g = grid
    torch.manual_seed(1)
    model = STATVTPred(tiny_config(g.n_segments), g).eval()
    src = torch.randint(0, g.n_segments, (9, 4))
    src[3] = src[0]  # repeated segments across rows
    with torch.no_grad():
        together = model.encode(src)
        alone = torch.cat([model.encode(src[i : i + 1]) for i in range(9)])
    torch.testing.assert_close(together, alone, rtol=1e-5, atol=1e-5)


def test_spatial_feature_depends_on_neighbours_only(
    grid: Graph,
) -> None:
    g = grid
    torch.manual_seed(2)
    model = STATVTPred(tiny_config(g.n_segments), g).eval()
    c = 5
    neighbours = set(g.succ[g.succ_offsets[c] : g.succ_offsets[c + 1]].tolist())
    neighbours |= set(g.pred[g.pred_offsets[c] : g.pred_offsets[c + 1]].tolist())
    far = next(s for s in range(g.n_segments) if s != c and s not in neighbours)
    near = min(neighbours)
    src = torch.tensor([[c]])
    with torch.no_grad():
        before = model.spatial(src)
        model.embedding.weight[far] += 1.0
        assert torch.equal(model.spatial(src), before)
        model.embedding.weight[near] += 1.0
        assert not torch.allclose(model.spatial(src), before)


def _train(
    model: STATVTPred, src: torch.Tensor, tgt: torch.Tensor, steps: int, lr: float = 3e-3
) -> list[float]:
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    losses = []
    model.train()
    for _ in range(steps):
        opt.zero_grad()
        logits = model.project(model(src, tgt))
        loss = torch.nn.functional.cross_entropy(
            logits.reshape(-1, logits.shape[-1]), tgt.reshape(-1)
        )
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return losses


def test_overfits_a_tiny_dataset(grid: Graph) -> None:
    g = grid
    src, tgt = random_walk_windows(g, n=40, l_in=4, l_out=3, seed=0)
    torch.manual_seed(0)
    model = STATVTPred(tiny_config(g.n_segments), g)
    losses = _train(model, src, tgt, steps=150)
    assert losses[-1] < 0.1 * losses[0]
    model.eval()
    with torch.no_grad():
        pred = greedy(model, src, 3)
    assert (pred == tgt).float().mean().item() == 1.0


def test_checkpoint_round_trip(grid: Graph, tmp_path: Path) -> None:
    g = grid
    src, tgt = random_walk_windows(g, n=16, l_in=4, l_out=3, seed=1)
    torch.manual_seed(0)
    cfg = tiny_config(g.n_segments, dropout=0.1)
    model = STATVTPred(cfg, g)
    _train(model, src, tgt, steps=5)
    torch.save(model.state_dict(), tmp_path / "model.pt")
    torch.manual_seed(123)  # a different initialisation, overwritten by the checkpoint
    loaded = STATVTPred(cfg, g)
    loaded.load_state_dict(torch.load(tmp_path / "model.pt", weights_only=True))
    model.eval()
    loaded.eval()
    with torch.no_grad():
        assert torch.equal(model.project(model(src, tgt)), loaded.project(loaded(src, tgt)))
        assert torch.equal(greedy(model, src, 3), greedy(loaded, src, 3))
    assert not any("succ" in k or "pred" in k for k in model.state_dict())


def test_deterministic_with_a_seed(grid: Graph) -> None:
    g = grid
    src, tgt = random_walk_windows(g, n=16, l_in=4, l_out=3, seed=2)
    runs = []
    for _ in range(2):
        torch.manual_seed(7)
        model = STATVTPred(tiny_config(g.n_segments, dropout=0.1), g)
        runs.append(_train(model, src, tgt, steps=4))
    assert runs[0] == runs[1]


def test_repr(grid: Graph) -> None:
    g = grid
    model = STATVTPred(tiny_config(g.n_segments), g)
    assert repr(model) == (
        f"STATVTPred(n_segments={g.n_segments}, d_model=32, heads=2, gat_heads=2, gat_layers=2, "
        "layers=(1, 1, 1), l_in=4, l_out=3)"
    )


def test_default_config_is_the_papers() -> None:
    cfg = StatvtpredConfig(n_segments=10)
    cfg.validate()
    assert (cfg.d_model, cfg.gat_layers, cfg.dropout, cfg.l_in, cfg.l_out) == (256, 2, 0.1, 8, 4)


def test_bad_config_and_graph_are_rejected(grid: Graph) -> None:
    g = grid
    with pytest.raises(ConfigError, match="gat_heads = 3"):
        STATVTPred(tiny_config(g.n_segments, gat_heads=3), g)
    with pytest.raises(ConfigError, match="n_segments"):
        StatvtpredConfig().validate()
    with pytest.raises(NetworkError, match="n_segments = 5"):
        STATVTPred(tiny_config(5), g)
    with pytest.raises(ValueError, match="int64"):
        STATVTPred(tiny_config(g.n_segments), g).encode(torch.zeros(2, 3))


# ---- through the shared registry and training loop ---------------------------------------------


def test_built_by_the_registry_from_the_shared_config() -> None:
    from roadpred.models.base import ModelConfig, SegmentGraph, build_model
    from tests.synth import grid_network

    graph = SegmentGraph.from_network(grid_network(3, 3))
    mc = ModelConfig(kind="statvtpred", d_model=32, n_heads=2, n_layers=1, d_ff=64).resolved(
        n_segments=graph.n_segments, l_in=4, l_out=2
    )
    model = build_model(mc, graph)
    assert isinstance(model, STATVTPred)
    assert model.config is mc  # checkpoints rebuild the model from the shared config
    assert repr(model) == (
        f"STATVTPred(n_segments={graph.n_segments}, d_model=32, heads=2, gat_heads=4, "
        "gat_layers=2, layers=(1, 1, 1), l_in=4, l_out=2)"
    )
    src = torch.randint(0, graph.n_segments, (3, 4))
    assert model.decode_step(model.encode(src), src, src[:, :1]).shape == (3, graph.n_segments)


@pytest.mark.parametrize("loss", ["full", "restricted"])
def test_trains_end_to_end_through_train_py(tmp_path: Path, loss: str) -> None:
    from roadpred.dataset import DatasetConfig, dataset_build
    from roadpred.decode import predict
    from roadpred.metrics import amr
    from roadpred.models.base import ModelConfig
    from roadpred.nn.filter import SuccessorFilter
    from roadpred.train import TrainConfig, load_run, train
    from tests.synth import grid_network, random_walks, write_matched

    net = grid_network(3, 3)
    matched = write_matched(
        random_walks(net, n_trips=60, length=10, seed=0), tmp_path / "m.parquet"
    )
    dataset_build(matched, net, out_dir=tmp_path / "ds", config=DatasetConfig(l_in=4, l_out=2))
    result = train(
        tmp_path / "ds",
        out_dir=tmp_path / "run",
        config=TrainConfig(
            loss=loss,
            epochs=4,
            batch_size=64,
            lr=3e-3,
            patience=0,
            progress=False,
        ),
        model_config=ModelConfig(
            kind="statvtpred", d_model=32, n_heads=2, n_layers=1, d_ff=64, dropout=0.0
        ),
    )
    losses = [h["loss"] for h in result.history]
    assert losses[-1] < losses[0]
    run = load_run(tmp_path / "run")
    assert isinstance(run.model, STATVTPred)
    src, tgt = run.dataset.part("test")
    pred, _ = predict(run.model, src, l_out=2, filt=SuccessorFilter(run.dataset.graph))
    # Random walks without U-turns on a 3x3 grid: 1 to 3 choices per step, chance over all
    # 24 segments ~4 %; a model that learned the connectivity does far better.
    assert amr(pred, tgt) > 25.0


def test_on_the_default_network(helsinki: Any) -> None:
    """A real RoadNetwork (uint32 CSR with predecessors): local graphs and a forward pass."""
    g = Graph(helsinki.succ_offsets, helsinki.succ, helsinki.pred_offsets, helsinki.pred)
    centers = np.random.default_rng(0).integers(0, helsinki.n_segments, size=50).tolist()
    lg = local_graph(torch.tensor(centers), *_tensors(g))
    segment, center_rows, edges = reference_local_graph(centers, g)
    assert lg.segment.tolist() == segment
    assert lg.center.tolist() == center_rows
    assert set(zip(*lg.edge_index.tolist(), lg.edge_type.tolist(), strict=True)) == edges
    torch.manual_seed(0)
    model = STATVTPred(tiny_config(helsinki.n_segments), helsinki).eval()
    src = torch.tensor(centers[:32]).reshape(8, 4)
    assert model.decode_step(model.encode(src), src, src[:, :2]).shape == (8, helsinki.n_segments)
