"""Retrieval metrics of the Princeton Shape Benchmark (Shilane et al. 2004).

Every shape of a collection is used in turn as the query; the other shapes are
ranked by their distance to it. With ``C = (size of the query's class) - 1``
(the number of relevant shapes):

* **NN** (nearest neighbour): 1 if the top-ranked shape is in the query's class.
* **FT** (first tier): relevant shapes among the first ``C`` results, divided by ``C``.
* **ST** (second tier): relevant shapes among the first ``2C`` results, divided by ``C``.
* **E** (E-measure): ``2PR / (P + R)`` over the first ``K = 32`` results, with
  ``P = hits/K`` and ``R = hits/C`` (0 when there is no hit). When fewer than 32
  other shapes exist, ``K`` is the number of other shapes.
* **DCG**: ``G_1 + sum_{i>=2} G_i / log2(i)`` over the whole ranked list (``G_i`` = 1
  for a relevant result at rank ``i``), divided by the ideal value (all ``C``
  relevant shapes ranked first).

Conventions (chosen here, stated so results can be reproduced):

* The query is removed from its own list (even when another shape is at distance 0).
* **Ties** are broken deterministically by a stable sort on distance: among shapes
  at the same distance the one with the smaller index (position in ``labels``)
  ranks first. No averaging over tie orders is made.
* A **class of one shape** (``C = 0``) has no relevant result: such a query is left
  out of *every* average (NN included) and its per-query values are NaN. The
  shape still appears in the other queries' lists, as a non-relevant result.
* Means are over queries (each query counts once, the PSB "micro" average);
  per-class means are over the queries of that class.
* Values are fractions in [0, 1]; multiply by 100 for the percentages of Table 1.

The precision-recall curve is averaged over queries at recall levels
``1/20, 2/20, ..., 1`` with the usual interpolation (precision at recall ``r`` is
the largest precision reached at any recall ``>= r``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

METRIC_NAMES = ("NN", "FT", "ST", "E", "DCG")
E_MEASURE_DEPTH = 32
RECALL_LEVELS = np.linspace(0.05, 1.0, 20)


class RetrievalError(ValueError):
    """The distance matrix or the labels cannot be evaluated."""


@dataclass(frozen=True, eq=False)
class RetrievalScores:
    """Scores of every query and their means.

    Attributes
    ----------
    labels : (n_shapes,) object
        Class label of each shape.
    per_query : dict str -> (n_shapes,) float64
        One value per query for each name in :data:`METRIC_NAMES`, in [0, 1];
        NaN for a query whose class has one shape.
    recall : (n_levels,) float64
        Recall levels of the precision-recall curve.
    precision : (n_levels,) float64
        Interpolated precision at each recall level, averaged over queries.
    """

    labels: np.ndarray
    per_query: dict
    recall: np.ndarray
    precision: np.ndarray

    @property
    def evaluated(self) -> np.ndarray:
        """(n_shapes,) bool: queries that enter the averages (class size >= 2)."""
        return ~np.isnan(self.per_query["NN"])

    def mean(self) -> dict[str, float]:
        """Mean of each metric over the evaluated queries, fractions in [0, 1]."""
        keep = self.evaluated
        if not keep.any():
            return {name: float("nan") for name in METRIC_NAMES}
        return {name: float(self.per_query[name][keep].mean()) for name in METRIC_NAMES}

    def per_class(self) -> dict[str, dict[str, float]]:
        """For each class (sorted by name): its size and the mean of each metric over its queries."""
        table: dict[str, dict[str, float]] = {}
        for label in sorted(set(self.labels.tolist())):
            members = self.labels == label
            row: dict[str, float] = {"size": int(members.sum())}
            for name in METRIC_NAMES:
                values = self.per_query[name][members]
                row[name] = float(values.mean()) if not np.isnan(values).all() else float("nan")
            table[label] = row
        return table


def ranked_lists(distances: np.ndarray) -> np.ndarray:
    """(n_shapes, n_shapes - 1) int64: for each query, the other shapes from nearest to farthest.

    Ties are ordered by index (stable sort); the query itself is removed.

    Parameters
    ----------
    distances : (n_shapes, n_shapes) float
        ``distances[q, j]`` is the distance from query ``q`` to shape ``j``; it need not be symmetric.
    """
    D = _check_distances(distances)
    n = D.shape[0]
    order = np.argsort(D, axis=1, kind="stable")
    keep = order != np.arange(n)[:, None]
    return order[keep].reshape(n, n - 1).astype(np.int64)


def evaluate_retrieval(distances: np.ndarray, labels: Sequence) -> RetrievalScores:
    """Score a distance matrix against class labels with the PSB metrics.

    Parameters
    ----------
    distances : (n_shapes, n_shapes) float
        Pairwise distances (row = query); finite, n_shapes >= 2.
    labels : sequence of n_shapes hashables
        Class of each shape.

    Returns
    -------
    RetrievalScores
    """
    labels_arr = np.asarray([str(x) for x in labels], dtype=object)
    D = _check_distances(distances)
    if labels_arr.shape[0] != D.shape[0]:
        raise RetrievalError(f"{labels_arr.shape[0]} labels for a {D.shape[0]} x {D.shape[0]} distance matrix")
    relevant = labels_arr[ranked_lists(D)] == labels_arr[:, None]  # (n, n-1) bool
    per_query = {name: np.full(D.shape[0], np.nan) for name in METRIC_NAMES}
    curves = []
    for q in range(D.shape[0]):
        hits = relevant[q]
        n_relevant = int(hits.sum())
        if n_relevant == 0:
            continue
        for name, value in _query_scores(hits, n_relevant).items():
            per_query[name][q] = value
        curves.append(_interpolated_precision(hits, n_relevant))
    precision = np.mean(curves, axis=0) if curves else np.full(RECALL_LEVELS.size, np.nan)
    return RetrievalScores(labels_arr, per_query, RECALL_LEVELS.copy(), precision)


def _query_scores(hits: np.ndarray, n_relevant: int) -> dict[str, float]:
    """The five metrics of one query from its (n_shapes - 1,) bool relevance list."""
    C = n_relevant
    depth = min(E_MEASURE_DEPTH, hits.size)
    hits_e = int(hits[:depth].sum())
    if hits_e:
        p, r = hits_e / depth, hits_e / C
        e_measure = 2.0 * p * r / (p + r)
    else:
        e_measure = 0.0
    ranks = np.arange(1, hits.size + 1, dtype=np.float64)
    discount = np.ones_like(ranks)
    discount[1:] = 1.0 / np.log2(ranks[1:])
    dcg = float(discount[hits].sum())
    ideal = float(discount[:C].sum())
    return {
        "NN": float(hits[0]),
        "FT": hits[:C].sum() / C,
        "ST": hits[: 2 * C].sum() / C,
        "E": e_measure,
        "DCG": dcg / ideal,
    }


def _interpolated_precision(hits: np.ndarray, n_relevant: int) -> np.ndarray:
    """(n_levels,) precision at :data:`RECALL_LEVELS`, interpolated (max precision at recall >= r)."""
    ranks_of_hits = np.flatnonzero(hits) + 1
    recall = np.arange(1, n_relevant + 1) / n_relevant
    precision = np.arange(1, n_relevant + 1) / ranks_of_hits
    best_after = np.maximum.accumulate(precision[::-1])[::-1]
    # first hit whose recall reaches each level (recall is increasing)
    index = np.searchsorted(recall, RECALL_LEVELS - 1e-12, side="left")
    return best_after[np.minimum(index, n_relevant - 1)]


def _check_distances(distances: np.ndarray) -> np.ndarray:
    D = np.asarray(distances, dtype=np.float64)
    if D.ndim != 2 or D.shape[0] != D.shape[1]:
        raise RetrievalError(f"the distance matrix must be square, got shape {D.shape}")
    if D.shape[0] < 2:
        raise RetrievalError("retrieval needs at least 2 shapes")
    if not np.isfinite(D).all():
        raise RetrievalError("the distance matrix has NaN or infinite entries")
    return D
