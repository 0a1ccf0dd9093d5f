"""A coarser copy of a big mesh to match on, and the way back to the full mesh's vertices.

Matching a pair costs what the descriptors of ~1000 FPS points cost plus what every per-vertex
step costs (eigenpairs, AGD, point distances, the dense refinement): on 80k-vertex meshes the
latter are most of the time, while the map, measured in fractions of the geodesic diameter,
is not better than from a ~10k-vertex copy of the same surface. :func:`decimated_proxy`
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
#: ("corrupted size vs. prev_size", 80k meshes), so one runs at a time
_PYMESHLAB_LOCK = threading.Lock()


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
        return np.array(out.vertex_matrix(), dtype=np.float64), np.array(out.face_matrix(), dtype=np.int64)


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
