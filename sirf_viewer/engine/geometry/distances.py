"""Geodesic distances among a set of points (paper section 4: spectral matching and SS-BoF use them).

One function, one unit (mesh units): callers that want fractions of the diameter divide.
"""

from __future__ import annotations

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
