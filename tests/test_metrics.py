"""AMR / DE and the other metrics on hand-computed cases (paper IV-C)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from roadpred.metrics import (
    adjacent_in,
    amr,
    connected_share,
    context_breakdown,
    de,
    edit_distances,
    per_position_accuracy,
    sequence_metrics,
    topk_accuracy,
)
from roadpred.models.base import SegmentGraph


def test_amr_hand_case() -> None:
    true = [[1, 2, 3, 4], [5, 6, 7, 8]]
    pred = [[1, 2, 9, 4], [6, 7, 8, 9]]  # 3 matches + 0 matches of 8 positions
    assert amr(pred, true) == pytest.approx(100 * 3 / 8)


def test_de_hand_case() -> None:
    true = [[1, 2, 3, 4], [5, 6, 7, 8]]
    pred = [[1, 2, 9, 4], [6, 7, 8, 9]]
    # row 1: one substitution; row 2: delete 5 at the front, insert 9 at the end = 2
    assert edit_distances(pred, true).tolist() == [1, 2]
    assert de(pred, true) == pytest.approx(100 * 3 / 8)
    # shift by one costs 2 in DE but 4 in AMR mismatches: the two metrics differ
    assert amr([[6, 7, 8, 9]], [[5, 6, 7, 8]]) == 0.0
    assert de([[6, 7, 8, 9]], [[5, 6, 7, 8]]) == pytest.approx(50.0)


def test_de_large_ids_are_symbols_not_characters() -> None:
    # ids beyond any character range are compared as whole symbols
    big = 10**12
    assert de([[big, big + 1]], [[big, big + 2]]) == pytest.approx(50.0)


def test_perfect_and_empty() -> None:
    x = np.arange(12).reshape(3, 4)
    assert amr(x, x) == 100.0
    assert de(x, x) == 0.0
    assert math.isnan(amr(np.zeros((0, 4)), np.zeros((0, 4))))
    with pytest.raises(ValueError, match="must both be"):
        amr([[1, 2]], [[1, 2, 3]])


def test_per_position_and_topk() -> None:
    true = np.array([[1, 2], [3, 4], [5, 6], [7, 8]])
    pred = np.array([[1, 2], [3, 0], [0, 6], [0, 0]])
    assert per_position_accuracy(pred, true) == [50.0, 50.0]
    top = np.array([[1, 9, 9], [9, 3, 9], [9, 9, 5], [9, 9, 9]])
    acc = topk_accuracy(top, true[:, 0], ks=(1, 2, 3, 5))
    assert acc == {"top1": 25.0, "top2": 50.0, "top3": 75.0}


def test_connected_share() -> None:
    # 0 -> 1 -> 2 -> 0 ring, 1 -> 3
    g = SegmentGraph.from_csr([0, 1, 3, 4, 4], [1, 2, 3, 0])
    src = np.array([[2, 0], [2, 0], [0, 1]])
    pred = np.array([[1, 2], [1, 3], [2, 0]])  # ok; ok; 1 -> 2 ok, 2 -> 0 ok
    assert connected_share(pred, src, g) == 100.0
    pred_bad = np.array([[1, 0], [2, 0], [3, 0]])  # 1->0 no; 0->2 no; 1->3 ok but 3->0 no
    assert connected_share(pred_bad, src, g) == 0.0
    m = sequence_metrics(pred, pred, src=src, graph=g, topk_first=pred[:, :1])
    assert m["amr"] == 100.0 and m["connected_pct"] == 100.0 and m["n_windows"] == 3


def test_context_breakdown_hand_case() -> None:
    true = [[1, 2], [3, 4], [5, 6]]
    pred = [[1, 2], [3, 9], [0, 0]]
    b = context_breakdown(pred, true, [True, False, False])
    assert b["seen"] == {
        "n_windows": 1,
        "share_pct": pytest.approx(100 / 3),
        "amr": 100.0,
        "de": 0.0,
    }
    assert b["unseen"]["n_windows"] == 2 and b["unseen"]["amr"] == pytest.approx(25.0)
    assert b["unseen"]["de"] == pytest.approx(75.0)  # edit distances 1 + 2 over 4 positions
    with pytest.raises(ValueError, match="seen"):
        context_breakdown(pred, true, [True])


def test_rows_in_is_exact_row_membership() -> None:
    from roadpred.dataset import rows_in

    ref = np.array([[1, 2, 3], [4, 5, 6]])
    rows = np.array([[1, 2, 3], [3, 2, 1], [4, 5, 6], [4, 5, 7]], dtype=np.int32)
    assert rows_in(rows, ref).tolist() == [True, False, True, False]
    assert rows_in(rows, ref[:0]).tolist() == [False] * 4
    assert rows_in(rows[:0], ref).tolist() == []


def test_context_breakdown_splits_unseen_by_adjacency() -> None:
    true = [[1, 2], [3, 4], [5, 6], [7, 8]]
    pred = [[1, 2], [3, 4], [5, 0], [0, 0]]
    b = context_breakdown(pred, true, [True, False, False, False], [True, True, False, False])
    assert b["unseen"]["n_windows"] == 3 and b["unseen"]["amr"] == pytest.approx(50.0)
    assert b["unseen_adjacent"] == {"n_windows": 1, "share_pct": 25.0, "amr": 100.0, "de": 0.0}
    assert b["unseen_novel"]["n_windows"] == 2 and b["unseen_novel"]["amr"] == pytest.approx(25.0)
    assert "unseen_adjacent" not in context_breakdown(pred, true, [False] * 4)


def test_adjacent_in_hand_case() -> None:
    # training path 1 2 3 4 5 6 as windows of 2 -> 1: (1 2|3) (2 3|4) (4 5|6)
    tr_src, tr_tgt = np.array([[1, 2], [2, 3], [4, 5]]), np.array([[3], [4], [6]])
    src = np.array([[3, 4], [5, 6], [9, 9], [3, 4]])
    tgt = np.array([[5], [7], [9], [9]])
    # (3 4|5): one later is (4 5) -> yes; (5 6|7): one earlier would be (4 5|6) -> yes;
    # (9 9|9): no; (3 4|9): later (4 9) no, earlier (2 3|4) -> yes
    assert adjacent_in(src, tgt, tr_src, tr_tgt).tolist() == [True, True, False, True]
