"""Farthest point sampling of feature points (paper section 3.1).

Distances are shortest paths on the mesh's edge graph (Dijkstra). Each new point only lowers
the distance-to-the-sample of vertices closer to it than the current farthest distance, so
every Dijkstra run after the first is cut off at that distance (``limit=``) and stays local.
The edge graph over-estimates geodesic distance by a few percent, which does not matter for
spreading points evenly.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from sirf_viewer.engine.geometry.geodesic import checked_graph
from sirf_viewer.engine.geometry.mesh import Mesh
from sirf_viewer.engine.progress import ProgressCallback, report


def farthest_point_sampling(
    mesh: Mesh,
    n_points: int,
    seed: int = 0,
    graph: Optional[sp.csr_matrix] = None,
    progress: Optional[ProgressCallback] = None,
) -> np.ndarray:
    """Pick ``n_points`` vertices, each the farthest (on the edge graph) from those before it.

    Parameters
    ----------
    mesh : Mesh
    n_points : int
        Number of points, 1 <= n_points <= mesh.n_vertices.
    seed : int
        Chooses the first point: ``numpy.random.default_rng(seed).integers(n_vertices)``.
    graph : (n_vertices, n_vertices) csr_matrix, optional
        Edge-length graph (``GeodesicSolver.edge_graph``); built when omitted.
    progress : ProgressCallback, optional
        Called as ``progress("farthest point sampling", fraction)``.

    Returns
    -------
    (n_points,) int64
        Distinct cleaned vertex ids in the order chosen. Deterministic for a given mesh and seed
        (ties go to the smallest vertex id).

    Raises
    ------
    ValueError
        ``n_points`` is not a positive integer or exceeds the number of vertices, or ``graph``
        does not match the mesh.
    """
    n = mesh.n_vertices
    if isinstance(n_points, bool) or int(n_points) != n_points or n_points < 1:
        raise ValueError(f"n_points must be a positive integer, got {n_points!r}")
    n_points = int(n_points)
    if n_points > n:
        raise ValueError(f"{mesh.source}: cannot sample {n_points} points from a mesh with {n} vertices")
    graph = checked_graph(mesh, graph)
    chosen = np.empty(n_points, dtype=np.int64)
    chosen[0] = int(np.random.default_rng(seed).integers(n))
    nearest = dijkstra(graph, directed=True, indices=int(chosen[0]))
    nearest[chosen[0]] = -np.inf
    step = max(1, n_points // 100)
    for k in range(1, n_points):
        if k % step == 0:
            report(progress, "farthest point sampling", k / n_points)
        far = int(np.argmax(nearest))
        chosen[k] = far
        reach = dijkstra(graph, directed=True, indices=far, limit=float(nearest[far]))
        np.minimum(nearest, reach, out=nearest)
        nearest[far] = -np.inf
    report(progress, "farthest point sampling", 1.0)
    return chosen
