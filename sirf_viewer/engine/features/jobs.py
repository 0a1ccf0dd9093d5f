"""The average geodesic distance of a whole mesh in a worker process.

potpourri3d's fast marching holds the GIL, so the AGD of one shape (64 whole-mesh fields)
stalls every other Python thread: the other shape of a pair, and this shape's SDF. Run in a
worker of :mod:`sirf_viewer.engine.parallel.pool` it overlaps them. The worker rebuilds the
mesh from the same arrays (:func:`~..geometry.jobs.worker_mesh`, kept for the rings), so the
result is bit-identical to the in-process one.
"""

from __future__ import annotations

from concurrent.futures import Future
from typing import Optional

import numpy as np
import scipy.sparse as sp

from sirf_viewer.engine.features.agd import average_geodesic_distance
from sirf_viewer.engine.geometry.geodesic import GeodesicSolver
from sirf_viewer.engine.geometry.jobs import mesh_key, mesh_payload, worker_mesh
from sirf_viewer.engine.geometry.mesh import Mesh
from sirf_viewer.engine.parallel import pool
from sirf_viewer.engine.progress import ProgressCallback

#: fewest mesh vertices for which the AGD is computed in a worker (:func:`start_agd_in_worker`):
#: below, its ~0.1 s of fast marching is not worth the trip
MIN_AGD_VERTICES = 2000

pool.preload(__name__)


def start_agd_in_worker(
    mesh: Mesh,
    graph: sp.csr_matrix,
    n_sources: int,
    seed: int,
    method: str,
    weighting: str,
    processes: Optional[int] = None,
) -> Optional[Future]:
    """Start :func:`~.agd.average_geodesic_distance` of ``mesh`` in a worker process.

    Returns None for meshes of fewer than :data:`MIN_AGD_VERTICES` vertices or when processes
    are not to be used (:func:`~.pool.start_call`); the caller then computes it in-process.
    Collect the result with :func:`agd_result`.
    """
    if mesh.n_vertices < MIN_AGD_VERTICES:
        return None
    return pool.start_call(
        _worker_agd,
        mesh_key(mesh, graph),
        mesh_payload(mesh, graph),
        int(n_sources),
        int(seed),
        str(method),
        str(weighting),
        processes=processes,
    )


def agd_result(future: Future, mesh: Mesh, progress: Optional[ProgressCallback] = None) -> Optional[np.ndarray]:
    """(n_vertices,) float64 AGD from :func:`start_agd_in_worker`; None if the pool failed to start.

    Waits as :func:`~.pool.call_result` does (stage ``"AGD"``).
    """
    try:
        return pool.call_result(future, f"{mesh.source}: average geodesic distance", progress, "AGD")
    except pool.PoolStartFailed as exc:
        pool.disable(str(exc))
        return None


def _worker_agd(key: str, payload: dict, n_sources: int, seed: int, method: str, weighting: str) -> np.ndarray:
    """Average geodesic distance of the whole mesh (runs in a worker process)."""
    mesh, _ = worker_mesh(key, payload)
    return average_geodesic_distance(mesh, GeodesicSolver(mesh), n_sources, seed, method=method, weighting=weighting)
