"""Local geodesic patches: fast-marching distances near one vertex, never on the whole mesh.

Iso-geodesic rings (:mod:`sirf_viewer.engine.rings.iso_rings`) need geodesic distances only within the
outer ring radius ``r`` of their centre. :func:`local_patch` therefore

1. runs Dijkstra on the mesh's edge graph from the centre with ``limit = ball_factor * r``
   (the edge graph over-estimates geodesic distance, so this ball contains the geodesic ball),
2. keeps the faces with a corner in that ball or one edge beyond it (so long edges leaving the
   ball are whole), removing faces at "bow-tie" vertices, which geometry-central refuses,
3. runs fast marching (potpourri3d, the paper's method) from the centre on that sub-mesh, and
4. checks that the sub-mesh is big enough: every vertex of a face that meets the level ``r`` must
   be closer to the centre than every vertex on the cut (the sub-mesh boundary that is not a mesh
   boundary). Fast marching is causal, so distances below that bound (``trusted``) are the ones a
   whole-mesh run would give. If the check fails, the ball grows by 1.25x and the steps repeat.

:func:`center_frame` gives a tangent frame at a vertex (for tests and plots); the geodesic ray
along which the rings of one point start (see :mod:`sirf_viewer.engine.rings.iso_rings`) is
traced by :mod:`sirf_viewer.engine.geometry.geodesic_ray` over this module's edge/face tables.

The per-mesh structures (edge graph, edge/face and vertex/face tables) live in a
:class:`PatchIndex`; :func:`patch_index` builds it once and caches it per :class:`Mesh` object
(a weak-key cache: it goes away with the mesh).
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, replace
from typing import Optional

import numpy as np
import potpourri3d as pp3d
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from sirf_viewer.engine.geometry.geodesic import checked_graph
from sirf_viewer.engine.geometry.mesh import Mesh, face_edges

DEFAULT_BALL_FACTOR = 1.6
GROWTH = 1.25
MAX_GROW_STEPS = 6


class PatchError(ValueError):
    """A local patch cannot be built (bad centre or radius, or a degenerate neighbourhood)."""


@dataclass(frozen=True, eq=False)
class PatchIndex:
    """Per-mesh structures reused by every local patch.

    Attributes
    ----------
    graph : (n_vertices, n_vertices) scipy.sparse.csr_matrix of float64
        Symmetric edge lengths (``GeodesicSolver.edge_graph``), mesh units.
    face_count : (n_vertices,) int64
        Number of mesh faces at each vertex.
    face_edges : (n_faces, 3) int64
        Edge id of the sides (0, 1), (1, 2), (2, 0) of each face.
    edge_faces : (n_edges, 2) int64
        The two faces of each edge (-1 for the missing one on a boundary edge).
    edge_vertices : (n_edges, 2) int64
        End vertices of each edge (smaller id first).
    boundary_vertex : (n_vertices,) bool
        Vertices on a mesh boundary edge.
    edge_keys : (n_edges,) int64
        ``lo * n_vertices + hi`` of each edge, increasing (for look-ups by end vertices).
    vertex_face_ptr : (n_vertices + 1,) int64 and vertex_faces : (3 n_faces,) int64
        The faces at vertex ``v`` are ``vertex_faces[vertex_face_ptr[v]:vertex_face_ptr[v + 1]]``
        (increasing), so a patch gathers its faces without a pass over the whole mesh.
    """

    graph: sp.csr_matrix
    face_count: np.ndarray
    face_edges: np.ndarray
    edge_faces: np.ndarray
    edge_vertices: np.ndarray
    boundary_vertex: np.ndarray
    edge_keys: np.ndarray
    vertex_face_ptr: np.ndarray
    vertex_faces: np.ndarray


_INDEX_CACHE: "weakref.WeakKeyDictionary[Mesh, PatchIndex]" = weakref.WeakKeyDictionary()


def patch_index(mesh: Mesh, graph: Optional[sp.csr_matrix] = None) -> PatchIndex:
    """The :class:`PatchIndex` of ``mesh``, built on first use and cached per mesh object.

    Parameters
    ----------
    mesh : Mesh
    graph : (n_vertices, n_vertices) csr_matrix, optional
        Edge-length graph to use (for example ``GeodesicSolver.edge_graph``); built when omitted.
    """
    cached = _INDEX_CACHE.get(mesh)
    if cached is not None and (graph is None or cached.graph is graph):
        return cached
    n, m = mesh.n_vertices, mesh.n_faces
    try:
        graph = checked_graph(mesh, graph)
    except ValueError as exc:
        raise PatchError(str(exc)) from exc
    if cached is not None:  # another graph object for the same mesh: keep the tables
        index = replace(cached, graph=graph)
        _INDEX_CACHE[mesh] = index
        return index
    face_count = np.bincount(mesh.faces.reshape(-1), minlength=n).astype(np.int64)
    sides = face_edges(mesh.faces)  # (3m, 2), rows k, m+k, 2m+k
    keys = sides[:, 0] * n + sides[:, 1]
    unique, inverse = np.unique(keys, return_inverse=True)
    inverse = inverse.reshape(-1)
    owner = np.arange(3 * m) % m
    edge_faces = np.full((unique.size, 2), -1, dtype=np.int64)
    order = np.argsort(inverse, kind="stable")
    first = np.r_[True, inverse[order][1:] != inverse[order][:-1]]
    edge_faces[inverse[order][first], 0] = owner[order][first]
    edge_faces[inverse[order][~first], 1] = owner[order][~first]
    edge_vertices = np.stack([unique // n, unique % n], axis=1).astype(np.int64)
    face_edge_ids = np.ascontiguousarray(inverse.reshape(3, m).T, dtype=np.int64)  # C order: fast row gathers
    boundary_vertex = np.zeros(n, dtype=bool)
    boundary_vertex[edge_vertices[edge_faces[:, 1] < 0].reshape(-1)] = True
    corner_order = np.argsort(mesh.faces.reshape(-1), kind="stable")
    vertex_face_ptr = np.r_[0, np.cumsum(face_count)].astype(np.int64)
    index = PatchIndex(
        graph,
        face_count,
        face_edge_ids,
        edge_faces,
        edge_vertices,
        boundary_vertex,
        unique.astype(np.int64),
        vertex_face_ptr,
        (corner_order // 3).astype(np.int64),
    )
    _INDEX_CACHE[mesh] = index
    return index


@dataclass(eq=False)
class LocalPatch:
    """A sub-mesh around one vertex with fast-marching distances from it.

    Attributes
    ----------
    center_id : int
        Cleaned vertex id of the centre in the whole mesh.
    center : int
        Index of the centre in the patch.
    vertex_ids : (n_patch_vertices,) int64
        Cleaned mesh vertex id of each patch vertex (increasing).
    face_ids : (n_patch_faces,) int64
        Mesh face id of each patch face (increasing).
    vertices : (n_patch_vertices, 3) float64
    faces : (n_patch_faces, 3) int64
        Patch-local corner indices, in the corner order of the mesh faces.
    distance : (n_patch_vertices,) float64
        Fast-marching geodesic distance from the centre (mesh units); ``inf`` where unreachable.
    trusted : float
        Distances below this value equal a whole-mesh fast-marching run (``inf`` when the patch
        has no cut, i.e. it holds the whole connected surface).
    ball_radius : float
        Dijkstra radius finally used (mesh units).
    outside : (n_patch_vertices,) bool
        Vertices on the cut or on a mesh boundary: where the patch meets the rest of the surface.
    """

    center_id: int
    center: int
    vertex_ids: np.ndarray
    face_ids: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray
    distance: np.ndarray
    trusted: float
    ball_radius: float
    outside: np.ndarray


def local_patch(
    mesh: Mesh, center: int, radius: float, index: Optional[PatchIndex] = None, ball_factor: float = DEFAULT_BALL_FACTOR
) -> LocalPatch:
    """Build the :class:`LocalPatch` whose distances are exact (as fast marching) up to ``radius``.

    Parameters
    ----------
    mesh : Mesh
    center : int
        Cleaned vertex id of the centre.
    radius : float
        Largest distance that must be trusted (mesh units), > 0.
    index : PatchIndex, optional
        From :func:`patch_index` (built and cached when omitted).
    ball_factor : float
        First Dijkstra radius as a multiple of ``radius`` (>= 1); grown by 1.25x while too small.

    Raises
    ------
    PatchError
        Bad centre or radius. A patch whose check still fails after growing is returned with
        ``trusted < radius``; callers must test it.
    """
    center = int(center)
    if not 0 <= center < mesh.n_vertices:
        raise PatchError(f"{mesh.source}: centre vertex {center} is out of range 0..{mesh.n_vertices - 1}")
    if not np.isfinite(radius) or radius <= 0:
        raise PatchError(f"radius must be a positive number of mesh units, got {radius!r}")
    if ball_factor < 1:
        raise PatchError(f"ball_factor must be >= 1, got {ball_factor!r}")
    index = index if index is not None else patch_index(mesh)
    ball = ball_factor * radius
    patch = None
    for _ in range(MAX_GROW_STEPS):
        patch = _patch_in_ball(mesh, index, center, ball)
        if _big_enough(patch, radius):
            break
        ball *= GROWTH
    return patch


def _patch_in_ball(mesh: Mesh, index: PatchIndex, center: int, ball: float) -> LocalPatch:
    """Faces with a corner within one edge of the Dijkstra ball, then fast marching on them."""
    reach = dijkstra(index.graph, directed=True, indices=center, limit=ball)
    in_ball = np.flatnonzero(np.isfinite(reach))
    near = _as_set(np.concatenate((in_ball, _neighbours(index.graph, in_ball))), mesh.n_vertices)
    face_ids = _as_set(_gather(index.vertex_face_ptr, index.vertex_faces, near), mesh.n_faces)
    face_ids = _drop_bow_ties(index, mesh.faces, face_ids)
    if face_ids.size == 0:
        raise PatchError(f"{mesh.source}: vertex {center} has no faces around it")
    vertex_ids, local_faces = _compact(mesh.faces.take(face_ids, axis=0), mesh.n_vertices)
    local_center = int(np.searchsorted(vertex_ids, center))
    if local_center >= vertex_ids.size or vertex_ids[local_center] != center:
        raise PatchError(f"{mesh.source}: vertex {center} lies only on non-manifold (bow-tie) faces")
    vertices = mesh.vertices.take(vertex_ids, axis=0)
    fmm = pp3d.MeshFastMarchingDistanceSolver(vertices, local_faces)
    distance = np.asarray(fmm.compute_distance([[(local_center, [])]]), dtype=np.float64)
    if not np.isfinite(distance).all():  # keep the centre's component only
        keep = np.isfinite(distance)[local_faces].all(axis=1)
        face_ids = face_ids[keep]
        used, local_faces = _compact(local_faces[keep], vertex_ids.size)
        distance = distance[used]
        vertex_ids = vertex_ids[used]
        vertices = mesh.vertices[vertex_ids]
        local_center = int(np.searchsorted(vertex_ids, center))
    count_in_patch = np.bincount(local_faces.reshape(-1), minlength=vertex_ids.size)
    on_cut = count_in_patch < index.face_count[vertex_ids]
    trusted = float(distance[on_cut].min()) if on_cut.any() else np.inf
    outside = on_cut | index.boundary_vertex[vertex_ids]
    return LocalPatch(
        center, local_center, vertex_ids, face_ids, vertices, local_faces, distance, trusted, float(ball), outside
    )


def _big_enough(patch: LocalPatch, radius: float) -> bool:
    """True when every vertex of a face meeting the level ``radius`` is below ``patch.trusted``."""
    if not np.isfinite(patch.trusted):
        return True
    face_distance = patch.distance[patch.faces]
    d0, d1, d2 = face_distance[:, 0], face_distance[:, 1], face_distance[:, 2]
    # min/max over the three corners column by column (exact, and ~15x faster than ``axis=1``)
    meets = (np.minimum(np.minimum(d0, d1), d2) < radius) & (np.maximum(np.maximum(d0, d1), d2) >= radius)
    if not meets.any():
        return patch.trusted > radius
    return float(face_distance[meets].max()) < patch.trusted


def _gather(ptr: np.ndarray, values: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Concatenation of ``values[ptr[r]:ptr[r + 1]]`` over ``rows`` (a CSR row gather)."""
    return values[_gather_positions(ptr, rows)]


def _gather_positions(ptr: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """(k,) int64 positions ``ptr[r] .. ptr[r + 1] - 1`` of every row in ``rows``, concatenated."""
    starts, stops = ptr[rows], ptr[rows + 1]
    lengths = stops - starts
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    offsets = np.repeat(starts - np.concatenate(([0], np.cumsum(lengths)[:-1])), lengths)
    return np.arange(total) + offsets


def _neighbours(graph: sp.csr_matrix, vertices: np.ndarray) -> np.ndarray:
    """Vertices joined to any of ``vertices`` by an edge of positive length (with repeats)."""
    pos = _gather_positions(graph.indptr, vertices)
    return graph.indices[pos][graph.data[pos] > 0]


def _as_set(ids: np.ndarray, size: int) -> np.ndarray:
    """(k,) int64 the distinct values of ``ids`` (in 0..size-1), increasing (a mask, no sort)."""
    mask = np.zeros(size, dtype=bool)
    mask[ids] = True
    return np.flatnonzero(mask)


def _bow_tie_vertices(index: PatchIndex, face_ids: np.ndarray) -> np.ndarray:
    """(k,) int64 vertices where the faces ``face_ids`` meet in more than one fan."""
    chosen = np.zeros(index.face_edges.shape[0] + 1, dtype=bool)  # last slot: "no face" (-1)
    chosen[face_ids] = True
    edges = index.face_edges.take(face_ids, axis=0).reshape(-1)  # take: a row gather ~5x faster than [ ]
    pair = index.edge_faces.take(edges, axis=0)
    border = edges[~(chosen[pair[:, 0]] & chosen[pair[:, 1]])]  # the patch's rim (few edges)
    ends, count = np.unique(index.edge_vertices.take(border, axis=0).reshape(-1), return_counts=True)
    return ends[count > 2]


def _drop_bow_ties(index: PatchIndex, faces: np.ndarray, face_ids: np.ndarray) -> np.ndarray:
    """Remove the faces at vertices where the chosen faces touch only at the vertex."""
    for _ in range(8):
        bad = _bow_tie_vertices(index, face_ids)
        if bad.size == 0:
            break
        face_ids = face_ids[~np.isin(faces[face_ids], bad).any(axis=1)]
    return face_ids


def _compact(faces: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """(used vertex ids (k,) int64 increasing, faces renumbered to 0..k-1)."""
    vertex_ids = _as_set(faces.reshape(-1), n_vertices)
    remap = np.empty(n_vertices, dtype=np.int64)
    remap[vertex_ids] = np.arange(vertex_ids.size)
    return vertex_ids, remap[faces]


def center_frame(mesh: Mesh, index: PatchIndex, center: int) -> np.ndarray:
    """(3, 3) float64 rows e1, e2, n: the tangent frame used for start directions at ``center``.

    ``n`` is the area-weighted normal of the faces at the centre (outward when the faces are
    oriented outward), ``e1`` the direction towards the centre's neighbour with the smallest
    vertex id projected onto the tangent plane, and ``e2 = n x e1`` (so angles measured from
    ``e1`` towards ``e2`` increase counter-clockwise about ``n``).

    Raises
    ------
    PatchError
        The vertex has no faces or a degenerate normal.
    """
    graph = index.graph
    neighbours = graph.indices[graph.indptr[center] : graph.indptr[center + 1]]
    if neighbours.size == 0:
        raise PatchError(f"{mesh.source}: vertex {center} has no neighbours")
    n = index.face_count.size
    lo, hi = np.minimum(neighbours, center), np.maximum(neighbours, center)
    edges = np.searchsorted(index.edge_keys, lo * n + hi)
    around = index.edge_faces[edges].reshape(-1)
    around = np.unique(around[around >= 0])
    V = mesh.vertices
    tri = V[mesh.faces[around]]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).sum(axis=0)
    size = float(np.linalg.norm(normal))
    if size == 0:
        raise PatchError(f"{mesh.source}: vertex {center} has no normal (its faces cancel out)")
    normal /= size
    edge = V[int(neighbours.min())] - V[center]
    e1 = edge - (edge @ normal) * normal
    length = float(np.linalg.norm(e1))
    if length == 0:
        raise PatchError(f"{mesh.source}: the edge at vertex {center} is parallel to its normal")
    e1 /= length
    return np.array([e1, np.cross(normal, e1), normal])
