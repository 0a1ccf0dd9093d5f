"""PSB retrieval metrics against rankings computed by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sirf_viewer.engine.retrieval.metrics import (
    RetrievalError,
    evaluate_retrieval,
    ranked_lists,
)

# shapes 0-2 class A, 3-4 class B, 5 alone in class C
LABELS = ["A", "A", "A", "B", "B", "C"]


def distances_from_rankings(rankings: dict[int, list[int]], n: int) -> np.ndarray:
    """Distance matrix whose row q ranks the other shapes as rankings[q] (default: by index)."""
    D = np.zeros((n, n))
    for q in range(n):
        order = rankings.get(q, [j for j in range(n) if j != q])
        for rank, j in enumerate(order):
            D[q, j] = rank + 1.0
    return D


def test_one_query_by_hand():
    # query 0 (C = 2) sees B, A, B, A, C: hits at ranks 2 and 4
    D = distances_from_rankings({0: [3, 1, 4, 2, 5]}, 6)
    scores = evaluate_retrieval(D, LABELS)
    q = {name: values[0] for name, values in scores.per_query.items()}
    assert q["NN"] == 0.0
    assert q["FT"] == pytest.approx(1 / 2)  # top 2 = [3, 1]: one hit
    assert q["ST"] == pytest.approx(2 / 2)  # top 4 holds both
    p, r = 2 / 5, 2 / 2  # E over min(32, 5) = 5 results
    assert q["E"] == pytest.approx(2 * p * r / (p + r))
    assert q["DCG"] == pytest.approx((1 / math.log2(2) + 1 / math.log2(4)) / (1 + 1 / math.log2(2)))


def test_ties_break_by_index():
    # query 3 (class B, C = 1) at the same distance from everyone: order 0, 1, 2, 4, 5
    D = distances_from_rankings({}, 6)
    D[3] = 1.0
    D[3, 3] = 0.0
    assert ranked_lists(D)[3].tolist() == [0, 1, 2, 4, 5]
    scores = evaluate_retrieval(D, LABELS)
    q = {name: values[3] for name, values in scores.per_query.items()}
    assert (q["NN"], q["FT"], q["ST"]) == (0.0, 0.0, 0.0)  # the class mate is 4th
    p, r = 1 / 5, 1.0
    assert q["E"] == pytest.approx(2 * p * r / (p + r))
    assert q["DCG"] == pytest.approx(1 / math.log2(4))
    # the same tie with the class mate at a lower index ranks it first
    # query 4 with shapes 3 (its class mate) and 5 tied nearest: 3 wins, being the lower index
    D2 = distances_from_rankings({4: [3, 5, 0, 1, 2]}, 6)
    D2[4, 5] = D2[4, 3]
    assert evaluate_retrieval(D2, LABELS).per_query["NN"][4] == 1.0
    # and the class mate loses a tie against a lower index
    D3 = distances_from_rankings({3: [4, 0, 1, 2, 5]}, 6)
    D3[3, 0] = D3[3, 4]
    assert evaluate_retrieval(D3, LABELS).per_query["NN"][3] == 0.0


def test_class_of_one_is_left_out_of_every_average():
    D = distances_from_rankings({}, 6)
    scores = evaluate_retrieval(D, LABELS)
    assert all(np.isnan(values[5]) for values in scores.per_query.values())
    assert scores.evaluated.tolist() == [True] * 5 + [False]
    means = scores.mean()
    for name, values in scores.per_query.items():
        assert means[name] == pytest.approx(values[:5].mean())
    assert math.isnan(scores.per_class()["C"]["NN"])
    assert scores.per_class()["C"]["size"] == 1


def test_default_order_by_hand():
    # every query ranks the others by index
    scores = evaluate_retrieval(distances_from_rankings({}, 6), LABELS)
    nn = scores.per_query["NN"]
    assert nn[:5].tolist() == [1, 1, 1, 0, 0]  # queries 0-2 start with a class mate, 3 and 4 with shape 0
    # query 4 (B) sees 0, 1, 2, 3, 5: the hit is 4th
    assert scores.per_query["FT"][4] == 0.0
    assert scores.per_query["DCG"][4] == pytest.approx(0.5)
    # query 2 (A) sees 0, 1, 3, 4, 5: perfect
    assert scores.per_query["FT"][2] == 1.0 and scores.per_query["DCG"][2] == pytest.approx(1.0)


def test_perfect_ranking_with_a_deep_class():
    # 41 shapes of one class and 10 of another, ranked class mates first
    labels = ["X"] * 41 + ["Y"] * 10
    n = len(labels)
    D = np.ones((n, n))
    same = np.equal.outer(labels, labels)
    D[same] = 0.5
    np.fill_diagonal(D, 0.0)
    scores = evaluate_retrieval(D, labels)
    assert scores.per_query["FT"][0] == 1.0 and scores.per_query["ST"][0] == 1.0
    p, r = 32 / 32, 32 / 40  # only 32 of the 40 class mates are in the first 32
    assert scores.per_query["E"][0] == pytest.approx(2 * p * r / (p + r))
    p, r = 9 / 32, 9 / 9
    assert scores.per_query["E"][45] == pytest.approx(2 * p * r / (p + r))
    assert np.allclose(scores.precision, 1.0)
    assert scores.mean()["DCG"] == pytest.approx(1.0)


def test_precision_recall_by_hand():
    # every query of class A sees A's at ranks 2 and 4 (x, y, z are alone: not evaluated), so the
    # averaged curve is that of one query: precision 1/2 at recall 1/2 and 2/4 at recall 1
    labels = ["A", "x", "A", "y", "A", "z"]
    D = distances_from_rankings({0: [1, 2, 3, 4, 5], 2: [1, 0, 3, 4, 5], 4: [1, 0, 3, 2, 5]}, 6)
    assert np.allclose(evaluate_retrieval(D, labels).precision, 0.5)
    # every A sees A, x, y, A, A: P = 1, 2/4, 3/5 at R = 1/3, 2/3, 1
    labels = ["A", "A", "A", "A", "x", "y"]
    D = distances_from_rankings({0: [1, 4, 5, 2, 3], 1: [0, 4, 5, 2, 3], 2: [0, 4, 5, 1, 3], 3: [0, 4, 5, 1, 2]}, 6)
    curve = evaluate_retrieval(D, labels).precision
    levels = np.linspace(0.05, 1, 20)
    assert np.allclose(curve[levels <= 1 / 3 + 1e-9], 1.0)
    assert np.allclose(curve[levels > 1 / 3 + 1e-9], 3 / 5)  # max precision at recall >= r
    # averaged over queries: q0 0.5 (hits at ranks 2, 4), q1 and q2 1, q3 and q4 1/4 (hit 4th)
    scores = evaluate_retrieval(distances_from_rankings({0: [3, 1, 4, 2, 5]}, 6), LABELS)
    assert np.allclose(scores.precision, (0.5 + 1 + 1 + 0.25 + 0.25) / 5)


def test_bad_input_is_refused():
    with pytest.raises(RetrievalError, match="square"):
        evaluate_retrieval(np.zeros((2, 3)), ["a", "a"])
    with pytest.raises(RetrievalError, match="labels"):
        evaluate_retrieval(np.zeros((3, 3)), ["a", "a"])
    D = np.zeros((2, 2))
    D[0, 1] = np.nan
    with pytest.raises(RetrievalError, match="NaN"):
        evaluate_retrieval(D, ["a", "a"])
