"""The connectivity Filter, greedy decoding, beam search and the restricted loss."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from roadpred.decode import beam_search, greedy_decode
from roadpred.metrics import connected_share
from roadpred.models.base import ModelConfig, SegmentGraph, build_model
from roadpred.nn.filter import SuccessorFilter, restricted_loss
from synth import FakeNetwork


class RandomModel:
    """A SequenceModel whose logits are a fixed random function of (last segment, step)."""

    def __init__(self, n: int, seed: int = 0) -> None:
        g = torch.Generator().manual_seed(seed)
        self.table = torch.randn(n, 5, n, generator=g)

    def encode(self, src: torch.Tensor) -> Any:
        return src

    def decode_step(self, memory: Any, src: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        last = src[:, -1] if prefix.shape[1] == 0 else prefix[:, -1]
        return self.table[last, prefix.shape[1]] + 0.1 * src[:, :1].float()

    def select(self, memory: Any, index: torch.Tensor) -> Any:
        return memory.index_select(0, index)


def _graph(net: FakeNetwork) -> SegmentGraph:
    return SegmentGraph.from_network(net)


def test_filter_mask_is_the_successor_set(grid: FakeNetwork) -> None:
    g = _graph(grid)
    f = SuccessorFilter(g)
    prev = torch.arange(g.n_segments)
    allowed = f.allowed(prev).numpy()
    for i in range(g.n_segments):
        assert set(np.nonzero(allowed[i])[0]) == set(g.successors(i).tolist())
    out = f(torch.zeros(g.n_segments, g.n_segments), prev)
    assert torch.isinf(out[~torch.from_numpy(allowed)]).all()
    assert "max_out_degree" in repr(f)


def test_dead_end_rows_stay_unmasked() -> None:
    g = SegmentGraph.from_csr([0, 1, 1], [1])  # 0 -> 1, 1 is a dead end
    f = SuccessorFilter(g)
    assert f.allowed(torch.tensor([0, 1])).tolist() == [[False, True], [True, True]]


@pytest.mark.parametrize("beam", [1, 3])
def test_filter_never_emits_a_disconnected_step(grid: FakeNetwork, beam: int) -> None:
    g = _graph(grid)
    model = RandomModel(g.n_segments)
    src = torch.randint(0, g.n_segments, (64, 3), generator=torch.Generator().manual_seed(1))
    out = beam_search(model, src, l_out=4, beam=beam, filt=SuccessorFilter(g))
    assert connected_share(out.pred.numpy(), src.numpy(), g) == 100.0
    # without the Filter the random model does emit disconnected steps (the test can fail)
    raw = greedy_decode(model, src, l_out=4)
    assert connected_share(raw.pred.numpy(), src.numpy(), g) < 50.0


@pytest.mark.parametrize("use_filter", [False, True])
def test_beam_width_one_equals_greedy(grid: FakeNetwork, use_filter: bool) -> None:
    g = _graph(grid)
    f = SuccessorFilter(g) if use_filter else None
    src = torch.randint(0, g.n_segments, (50, 4), generator=torch.Generator().manual_seed(2))
    for model in (
        RandomModel(g.n_segments),
        build_model(
            ModelConfig(n_segments=g.n_segments, l_in=4, l_out=3, d_model=16, n_heads=2, d_ff=32),
            g,
        ).eval(),
    ):
        a = greedy_decode(model, src, l_out=3, filt=f)  # type: ignore[arg-type]
        b = beam_search(model, src, l_out=3, beam=1, filt=f)  # type: ignore[arg-type]
        assert torch.equal(a.pred, b.pred)
        assert torch.allclose(a.score, b.score)
        assert torch.equal(a.topk_first, b.topk_first)


def test_wider_beam_never_scores_worse(grid: FakeNetwork) -> None:
    g = _graph(grid)
    model, f = RandomModel(g.n_segments, seed=3), SuccessorFilter(g)
    src = torch.randint(0, g.n_segments, (64, 2), generator=torch.Generator().manual_seed(4))
    s1 = beam_search(model, src, l_out=4, beam=1, filt=f).score
    s4 = beam_search(model, src, l_out=4, beam=4, filt=f).score
    assert bool((s4 >= s1 - 1e-5).all()) and bool((s4 > s1 + 1e-5).any())


def test_restricted_loss_is_softmax_over_successors(grid: FakeNetwork) -> None:
    g = _graph(grid)
    f = SuccessorFilter(g)
    torch.manual_seed(0)
    head = torch.nn.Linear(8, g.n_segments)
    hidden = torch.randn(3, 2, 8)
    prev = torch.tensor([[0, 5], [7, 9], [11, 2]])
    target = torch.tensor([[int(g.successors(int(p))[-1]) for p in row] for row in prev.tolist()])
    loss, skipped = restricted_loss(hidden, head, prev, target, f)
    assert skipped == 0
    # reference: full logits, masked to successors, cross-entropy
    full = f(head(hidden).reshape(-1, g.n_segments), prev.reshape(-1))
    ref = F.cross_entropy(full, target.reshape(-1))
    assert torch.allclose(loss, ref, atol=1e-6)
    # a target that is not a successor is left out and counted
    bad = target.clone()
    bad[0, 0] = int(np.setdiff1d(np.arange(g.n_segments), g.successors(0))[0])
    _, skipped = restricted_loss(hidden, head, prev, bad, f)
    assert skipped == 1
