"""A coarser copy of a big mesh to match on, and the way back to the full mesh's vertices.

Matching a pair costs what the descriptors of ~1000 FPS points cost plus what every per-vertex
step costs (eigenpairs, AGD, point distances, the dense refinement): on 80k-vertex meshes the
latter are most of the time, while the map, measured in fractions of the geodesic diameter,
is not better than from an 8k-vertex copy of the same surface. :func:`decimated_proxy`
makes that copy by quadric edge collapse (pymeshlab, Garland-Heckbert) **without moving a
vertex** (``optimalplacement=False``: each kept vertex is a vertex of the full mesh), so a
matched proxy vertex is a full-mesh vertex exactly, and every full-mesh vertex gets the proxy
vertex nearest to it along the mesh edges (one multi-source Dijkstra).

See ``docs/speed.md`` ("Matching big meshes on a proxy") for what this does to time, memory and
the maps.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from sirf_viewer.engine.geometry.mesh import Mesh, MeshError, mesh_from_arrays
from sirf_viewer.engine.parallel import pool


#: pymeshlab is not thread-safe: two decimations at once in two threads corrupted the heap
#: ("corrupted size vs. prev_size", 80k meshes), so one runs at a time. Even one at a time, a
#: decimation in a thread other than the main one left the heap corrupt at interpreter exit in
#: 2 of 5 in-process matches ("malloc_consolidate(): unaligned fastbin chunk", none in 3 with
#: the main thread): see :func:`decimates_in_workers`.
_PYMESHLAB_LOCK = threading.Lock()


def decimates_in_workers() -> bool:
    """True when :func:`decimated_proxy` runs pymeshlab in a worker process (the pool is in use,
    :mod:`~sirf_viewer.engine.parallel.pool`); otherwise it runs in the calling thread, which
    should be the main thread."""
    return pool.processes_for(pool.MIN_CENTERS_TO_START) > 1


class ProxyError(MeshError):
    """The mesh could not be decimated into a usable proxy."""


@dataclass(frozen=True)
class Proxy:
    """A decimated copy of a mesh and its vertex correspondence with the full mesh.

    Attributes
    ----------
    mesh : Mesh
        The decimated, cleaned mesh (its vertices are full-mesh vertex positions).
    full_ids : (n_proxy_vertices,) int64
        The full-mesh vertex at each proxy vertex (the same position).
    nearest : (n_full_vertices,) int64
        The proxy vertex nearest to each full-mesh vertex along the full mesh's edges.
    """

    mesh: Mesh
    full_ids: np.ndarray
    nearest: np.ndarray


def decimated_proxy(mesh: Mesh, n_vertices: int, edge_graph: sp.csr_matrix) -> Proxy:
    """Decimate ``mesh`` to about ``n_vertices`` vertices without moving any (see module doc).

    Parameters
    ----------
    mesh : Mesh
        The cleaned full mesh.
    n_vertices : int
        Vertices wanted (the face count is scaled by the mesh's own faces-per-vertex ratio).
    edge_graph : (n_full_vertices, n_full_vertices) csr_matrix
        The full mesh's edge-length graph (:func:`~.geodesic.edge_graph`).

    Returns
    -------
    Proxy

    Raises
    ------
    ProxyError
        ``n_vertices`` is not below the mesh's vertex count, or the decimation left a mesh that
        is not a usable surface.
    """
    if not 100 <= int(n_vertices) < mesh.n_vertices:
        raise ProxyError(f"{mesh.source}: a proxy needs 100 <= n_vertices < {mesh.n_vertices}, got {n_vertices}")
    vertices, faces = _quadric_decimation(mesh, int(n_vertices))
    try:
        coarse = mesh_from_arrays(vertices, faces, source=f"{mesh.source} (proxy)", repair_non_manifold=True)
    except MeshError as exc:
        raise ProxyError(f"{mesh.source}: the decimated proxy is not a usable mesh ({exc})") from exc
    full_ids = _full_vertex_ids(mesh, coarse)
    return Proxy(coarse, full_ids, _nearest_proxy_vertex(edge_graph, full_ids))


def _quadric_decimation(mesh: Mesh, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """The decimated arrays, computed in a worker process when the pool is in use (the two
    shapes of a pair then decimate at once: ~4 s each at 80k vertices)."""
    faces_wanted = max(4, int(round(mesh.n_faces * n_vertices / mesh.n_vertices)))
    return pool.call_in_worker(
        quadric_decimation_arrays, mesh.vertices, mesh.faces, faces_wanted, what=mesh.source, stage="proxy"
    )


def quadric_decimation_arrays(vertices: np.ndarray, faces: np.ndarray, n_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """pymeshlab's quadric edge collapse to ``n_faces`` faces, vertices kept in place.

    Returns ``(n, 3) float64`` vertices (each one of ``vertices``) and ``(m, 3) int64`` faces.
    """
    import pymeshlab  # a heavy import, only for big meshes

    with _PYMESHLAB_LOCK:
        meshes = pymeshlab.MeshSet()
        meshes.add_mesh(pymeshlab.Mesh(vertices, faces))
        meshes.meshing_decimation_quadric_edge_collapse(
            targetfacenum=int(n_faces), optimalplacement=False, preservetopology=True, preservenormal=True
        )
        out = meshes.current_mesh()
        vertices, faces = np.array(out.vertex_matrix(), dtype=np.float64), np.array(out.face_matrix(), dtype=np.int64)
        del out, meshes  # freed under the lock too: a MeshSet freed beside another thread's filter corrupted the heap
    return vertices, faces


def _full_vertex_ids(mesh: Mesh, coarse: Mesh) -> np.ndarray:
    distance, ids = cKDTree(mesh.vertices).query(coarse.vertices)
    if distance.size and float(distance.max()) > 0.0:
        raise ProxyError(f"{mesh.source}: the decimation moved a vertex (by {float(distance.max()):.3g})")
    return ids.astype(np.int64)


def _nearest_proxy_vertex(edge_graph: sp.csr_matrix, full_ids: np.ndarray) -> np.ndarray:
    _, _, sources = dijkstra(edge_graph, directed=False, indices=full_ids, min_only=True, return_predecessors=True)
    proxy_of_full = np.full(edge_graph.shape[0], -1, dtype=np.int64)
    proxy_of_full[full_ids] = np.arange(full_ids.size)
    nearest = proxy_of_full[sources]
    if (sources < 0).any() or (nearest < 0).any():
        raise ProxyError("a full-mesh vertex is not connected to any proxy vertex")
    return nearest


def lift_dense_map(
    source: Mesh, source_proxy: Proxy, target: Mesh, target_proxy: Proxy, coarse_map: np.ndarray
) -> np.ndarray:
    """A dense map of every full source vertex from a dense map between the two proxies.

    Each full source vertex ``v`` lies near a proxy triangle around its nearest proxy vertex
    ``p``: the closest of the triangles at ``p`` to ``v`` (projection, barycentric weights
    clamped to the triangle). Its image is the same barycentric combination of the images of
    that triangle's corners, snapped to the nearest full target vertex. Where the map tears
    (the corners' images farther apart than :data:`TEAR_FACTOR` proxy edges) or the snap lands
    away from the image, ``v`` takes the image of ``p`` itself. So the full map has the full
    target's resolution, not the proxy's, and never jumps where the proxy map does not.

    Parameters
    ----------
    source, target : Mesh
        The full meshes.
    source_proxy, target_proxy : Proxy
        Their proxies (:func:`decimated_proxy`).
    coarse_map : (n_source_proxy_vertices,) int64
        Target proxy vertex of each source proxy vertex.

    Returns
    -------
    (n_source_vertices,) int64
        Full target vertex of each full source vertex.
    """
    coarse_map = np.asarray(coarse_map, dtype=np.int64)
    coarse_src, coarse_tgt = source_proxy.mesh, target_proxy.mesh
    nearest = source_proxy.nearest
    fallback = target_proxy.full_ids[coarse_map[nearest]]
    faces, weights = _closest_proxy_triangle(source.vertices, coarse_src, nearest)
    images = coarse_map[coarse_src.faces[faces]]  # (n, 3) target proxy corners
    corners = coarse_tgt.vertices[images]  # (n, 3, 3)
    edge = _mean_edge_length(coarse_tgt)
    spread = np.linalg.norm(corners - corners.mean(axis=1, keepdims=True), axis=2).max(axis=1)
    position = np.einsum("nk,nkd->nd", weights, corners)
    distance, snapped = cKDTree(target.vertices).query(position)
    snapped = snapped.astype(np.int64)
    torn = spread > TEAR_FACTOR * edge
    astray = distance > edge
    return np.where(torn | astray, fallback, snapped)


#: the images of a proxy triangle's corners farther apart than this many mean proxy edges: a tear
TEAR_FACTOR = 2.0


def _mean_edge_length(mesh: Mesh) -> float:
    a, b = mesh.vertices[mesh.faces], np.roll(mesh.vertices[mesh.faces], 1, axis=1)
    return float(np.linalg.norm(a - b, axis=2).mean())


def _closest_proxy_triangle(points: np.ndarray, coarse: Mesh, nearest: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each point, the proxy face at its nearest proxy vertex closest to it, and clamped
    barycentric weights ``(n, 3)`` of the point's projection on that face."""
    n_faces = coarse.faces.shape[0]
    incidence = sp.csr_matrix(
        (np.ones(3 * n_faces), (coarse.faces.reshape(-1), np.repeat(np.arange(n_faces), 3))),
        shape=(coarse.n_vertices, n_faces),
    )
    starts, counts = incidence.indptr[nearest], np.diff(incidence.indptr)[nearest]
    best_face = np.zeros(points.shape[0], dtype=np.int64)
    best_weights = np.zeros((points.shape[0], 3))
    best_distance = np.full(points.shape[0], np.inf)
    for k in range(int(counts.max())):
        has = counts > k
        face = incidence.indices[starts[has] + k]
        weights = _clamped_barycentric(points[has], coarse.vertices[coarse.faces[face]])
        foot = np.einsum("nk,nkd->nd", weights, coarse.vertices[coarse.faces[face]])
        distance = np.linalg.norm(points[has] - foot, axis=1)
        closer = distance < best_distance[has]
        rows = np.flatnonzero(has)[closer]
        best_face[rows], best_weights[rows], best_distance[rows] = face[closer], weights[closer], distance[closer]
    return best_face, best_weights


def _clamped_barycentric(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(n, 3) barycentric weights of each point's projection on its triangle ((n, 3, 3)), negative
    ones set to 0 and the rest renormalised (a point beyond an edge goes to that edge's side)."""
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    e0, e1, d = b - a, c - a, points - a
    d00, d01, d11 = (e0 * e0).sum(1), (e0 * e1).sum(1), (e1 * e1).sum(1)
    d20, d21 = (d * e0).sum(1), (d * e1).sum(1)
    denom = d00 * d11 - d01 * d01
    denom = np.where(np.abs(denom) > 0, denom, 1.0)
    v = (d11 * d20 - d01 * d21) / denom
    w = (d00 * d21 - d01 * d20) / denom
    weights = np.maximum(np.stack([1.0 - v - w, v, w], axis=1), 0.0)
    total = weights.sum(axis=1, keepdims=True)
    return np.where(total > 0, weights / np.where(total > 0, total, 1.0), [[1.0, 0.0, 0.0]])
