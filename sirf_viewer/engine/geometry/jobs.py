"""Meshes sent to worker processes, and edge-graph distances computed there.

A job ships a cleaned mesh's arrays and edge graph (:func:`mesh_payload`, keyed by
:func:`mesh_key`); a worker rebuilds the :class:`~.mesh.Mesh` as it is (no second cleaning:
same vertices, faces and ids) and its :class:`~.patch.PatchIndex` once per mesh content
(:func:`worker_mesh`; the last :data:`WORKER_CACHE_SIZE` meshes are kept), so results are
bit-identical to the in-process ones. The pool itself is :mod:`sirf_viewer.engine.parallel.pool`.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from typing import Callable, Optional

import numpy as np
import scipy.sparse as sp

from sirf_viewer.engine.geometry.mesh import Mesh
from sirf_viewer.engine.geometry.patch import PatchIndex, patch_index
from sirf_viewer.engine.parallel import pool
from sirf_viewer.engine.progress import ProgressCallback

#: meshes (with their patch index) each worker keeps
WORKER_CACHE_SIZE = 4

pool.preload(__name__)


def mesh_key(mesh: Mesh, graph: sp.csr_matrix) -> str:
    """Content hash of the mesh and of the exact edge graph the jobs use."""
    digest = hashlib.sha256(mesh.content_hash.encode())
    for part in (graph.data, graph.indices, graph.indptr):
        digest.update(np.ascontiguousarray(part).tobytes())
    return digest.hexdigest()[:24]


def mesh_payload(mesh: Mesh, graph: sp.csr_matrix) -> dict:
    """What a worker needs to rebuild ``mesh`` and its patch index exactly."""
    return {
        "vertices": mesh.vertices,
        "faces": mesh.faces,
        "original_ids": mesh.original_ids,
        "n_original": mesh.n_original,
        "source": mesh.source,
        "repairs": mesh.repairs,
        "graph": (graph.data, graph.indices, graph.indptr, graph.shape),
    }


_WORKER_MESHES: "OrderedDict[str, tuple[Mesh, PatchIndex]]" = OrderedDict()


def worker_mesh(key: str, payload: dict) -> tuple[Mesh, PatchIndex]:
    """The mesh and patch index of ``key``, rebuilt from ``payload`` on first use in this worker."""
    cached = _WORKER_MESHES.get(key)
    if cached is not None:
        _WORKER_MESHES.move_to_end(key)
        return cached
    mesh = Mesh(
        payload["vertices"],
        payload["faces"],
        payload["original_ids"],
        int(payload["n_original"]),
        payload["source"],
        tuple(payload["repairs"]),
    )  # already cleaned: rebuilt as it is
    data, indices, indptr, shape = payload["graph"]
    graph = sp.csr_matrix((data, indices, indptr), shape=shape)
    entry = (mesh, patch_index(mesh, graph))
    _WORKER_MESHES[key] = entry
    while len(_WORKER_MESHES) > WORKER_CACHE_SIZE:
        _WORKER_MESHES.popitem(last=False)
    return entry


def on_worker_mesh(function: Callable, key: str, payload: dict, *args):
    """``function(mesh, patch_index, *args)`` on the worker's copy of the mesh (runs in a worker process).

    ``function`` is a module-level function (sent by reference); the mesh and its patch index
    come from :func:`worker_mesh`.
    """
    mesh, index = worker_mesh(key, payload)
    return function(mesh, index, *args)


def graph_distances_in_workers(
    mesh: Mesh,
    graph: sp.csr_matrix,
    points: np.ndarray,
    progress: Optional[ProgressCallback] = None,
    processes: Optional[int] = None,
    stage: str = "matching",
    whole_rows: bool = False,
) -> Optional[np.ndarray]:
    """(n, n) float64 edge-graph (Dijkstra) distances among ``points``, computed in the pool.

    scipy's Dijkstra holds the GIL, so the two shapes of a pair do not overlap in threads; here
    the sources are split over the worker processes (the same pool and mesh cache as the
    rings). Returns None when processes are not to be used (:func:`~.pool.processes_for`), so
    the caller runs it in-process; the rows are exactly ``dijkstra(graph, indices=points)[:, points]``,
    or with ``whole_rows`` the (n, n_vertices) ``dijkstra(graph, indices=points)``.
    """
    points = np.asarray(points, dtype=np.int64)
    wanted = pool.processes_for(int(points.size), processes)
    if wanted <= 1:
        return None
    out = np.empty((points.size, graph.shape[0] if whole_rows else points.size))
    try:
        pool.run_chunks(
            _worker_graph_distances,
            (mesh_key(mesh, graph), mesh_payload(mesh, graph)),
            points,
            (None if whole_rows else points,),
            (out,),
            in_flight=wanted,
            what=mesh.source,
            noun="distance rows" if whole_rows else "point distances",
            progress=progress,
            stage=stage,
        )
    except pool.PoolStartFailed as exc:
        pool.disable(str(exc))
        return None
    return out


def _worker_graph_distances(
    key: str, payload: dict, sources: np.ndarray, targets: Optional[np.ndarray]
) -> tuple[np.ndarray]:
    """Dijkstra rows of one chunk of sources at ``targets`` (None: whole rows; runs in a worker process)."""
    from scipy.sparse.csgraph import dijkstra

    _, index = worker_mesh(key, payload)
    rows = dijkstra(index.graph, indices=sources)
    return (rows if targets is None else rows[:, targets],)
