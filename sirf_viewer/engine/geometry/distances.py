"""Geodesic distances among a set of points (paper section 4: spectral matching and SS-BoF use them).

One function, one unit (mesh units): callers that want fractions of the diameter divide.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Optional

import numpy as np
from scipy.sparse.csgraph import dijkstra

from sirf_viewer.engine.geometry.geodesic import GeodesicSolver
from sirf_viewer.engine.geometry.jobs import graph_distances_in_workers
from sirf_viewer.engine.progress import ProgressCallback, report

#: how :func:`point_distances` measures
POINT_DISTANCE_METHODS = ("dijkstra", "heat", "fmm")
#: sources per Dijkstra call (progress granularity)
DIJKSTRA_BLOCK = 64
#: float64 entries a :class:`DistanceRowCache` holds at most (80 MB): 2000 rows of a 5k mesh,
#: 500 of a 20k one
ROW_CACHE_ENTRIES = 10_000_000


def point_distances(
    solver: GeodesicSolver,
    points: np.ndarray,
    method: str = "dijkstra",
    *,
    progress: Optional[ProgressCallback] = None,
    stage: str = "point distances",
    processes: Optional[int] = None,
) -> np.ndarray:
    """(n, n) float64 symmetric geodesic distances among ``points`` (cleaned vertex ids), mesh units.

    Parameters
    ----------
    solver : GeodesicSolver
        Of the mesh the points belong to (its ``edge_graph`` for Dijkstra).
    points : (n,) int
    method : "dijkstra", "heat" or "fmm"
        ``"dijkstra"`` (default): shortest paths along the mesh edges (scipy, ~1 ms per point at
        5k vertices; a few percent longer than geodesics, alike on both shapes of a pair), in the
        worker processes when those are in use (:mod:`~sirf_viewer.engine.parallel.pool`; the
        same values). ``"heat"``, ``"fmm"``: one field per point (more accurate, 3-5x slower).
    progress : ProgressCallback, optional
        ``progress(stage, fraction)``.
    processes : int, optional
        Worker processes for Dijkstra (None: the pool's default).

    Returns
    -------
    (n, n) float64
        ``0.5 * (D + D.T)`` of the rows ``D[i] = distance from points[i]``.

    Raises
    ------
    ValueError
        Unknown ``method``.
    """
    if method not in POINT_DISTANCE_METHODS:
        raise ValueError(f"unknown distance method {method!r} (use {', '.join(POINT_DISTANCE_METHODS)})")
    points = np.asarray(points, dtype=np.int64).reshape(-1)
    if method == "dijkstra":
        pooled = graph_distances_in_workers(
            solver.mesh, solver.edge_graph, points, progress, processes=processes, stage=stage
        )
        if pooled is not None:
            report(progress, stage, 1.0)
            return 0.5 * (pooled + pooled.T)
    out = np.empty((points.size, points.size))
    for start in range(0, points.size, DIJKSTRA_BLOCK):
        report(progress, stage, start / points.size)
        chunk = points[start : start + DIJKSTRA_BLOCK]
        if method == "dijkstra":
            out[start : start + DIJKSTRA_BLOCK] = dijkstra(solver.edge_graph, indices=chunk)[:, points]
        else:
            out[start : start + DIJKSTRA_BLOCK] = [solver.distance(int(p), method)[points] for p in chunk]
    report(progress, stage, 1.0)
    return 0.5 * (out + out.T)


def distance_rows(solver: GeodesicSolver, points: np.ndarray, *, processes: Optional[int] = None) -> np.ndarray:
    """(n, n_vertices) float64 edge-graph (Dijkstra) distances from each of ``points``, mesh units.

    Row ``i`` is exactly ``dijkstra(solver.edge_graph, indices=points[i])`` (in the worker
    processes when those are in use: the same values), so ``rows[:, points]`` holds the values
    :func:`point_distances` symmetrises.
    """
    points = np.asarray(points, dtype=np.int64).reshape(-1)
    pooled = graph_distances_in_workers(solver.mesh, solver.edge_graph, points, processes=processes, whole_rows=True)
    if pooled is not None:
        return pooled
    out = np.empty((points.size, solver.edge_graph.shape[0]))
    for start in range(0, points.size, DIJKSTRA_BLOCK):
        out[start : start + DIJKSTRA_BLOCK] = dijkstra(
            solver.edge_graph, indices=points[start : start + DIJKSTRA_BLOCK]
        )
    return out


class DistanceRowCache:
    """:func:`point_distances` (Dijkstra) of one mesh for many point sets that overlap.

    Keeps the whole Dijkstra row of every point asked for (the least recently used out first, at
    most :data:`ROW_CACHE_ENTRIES` entries in all), so a point already seen costs no search. The
    values are exactly those of :func:`point_distances` (the same rows, symmetrised the same
    way). A set with more points than the cache holds rows for is passed to
    :func:`point_distances` as it is.

    Parameters
    ----------
    solver : GeodesicSolver
        Of the mesh (its ``edge_graph``).
    max_entries : int
        Bound of the held rows, in float64 entries (rows x vertices).
    """

    def __init__(self, solver: GeodesicSolver, max_entries: int = ROW_CACHE_ENTRIES) -> None:
        self.solver = solver
        self.max_rows = max(0, int(max_entries) // max(1, solver.edge_graph.shape[0]))
        self._rows: "OrderedDict[int, np.ndarray]" = OrderedDict()

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """(n, n) float64 symmetric distances among ``points`` (cleaned vertex ids), mesh units."""
        points = np.asarray(points, dtype=np.int64).reshape(-1)
        if np.unique(points).size > self.max_rows:
            return point_distances(self.solver, points)
        missing = np.unique([int(p) for p in points if int(p) not in self._rows]).astype(np.int64)
        for vertex in points:
            if int(vertex) in self._rows:
                self._rows.move_to_end(int(vertex))
        while self._rows and len(self._rows) + missing.size > self.max_rows:
            self._rows.popitem(last=False)  # the least recently used, never one of ``points``
        if missing.size:
            for vertex, row in zip(missing, distance_rows(self.solver, missing)):
                self._rows[int(vertex)] = row.copy()
        out = np.stack([self._rows[int(p)][points] for p in points])
        return 0.5 * (out + out.T)
