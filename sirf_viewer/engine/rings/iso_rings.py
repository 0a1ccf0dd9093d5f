"""Iso-geodesic rings around feature points (paper section 2.1).

For a centre vertex and an outer radius ``r`` the rings are the level sets of the geodesic
distance from the centre at ``d_i = i r / Nr`` (``i = 1..Nr``), each resampled to ``Ns`` points
equally spaced along its arc length.

How a ring is made (all distances are local, see :mod:`sirf_viewer.engine.geometry.patch`):

* Distances: fast marching (potpourri3d, the paper's method) on a sub-mesh inside a Dijkstra
  ball around the centre, checked to equal a whole-mesh run wherever a ring is drawn; never a
  whole-mesh pass per point.
* Level sets: marching triangles on that sub-mesh (distance linear on each face; a vertex
  exactly at a level counts as above it). Each face crossing a level gives one segment,
  directed so that the side nearer the centre is on its left seen from outside (the mesh's
  face orientation is taken as outward). Segments are chained through shared edges into
  closed loops, or open chains that end on a mesh boundary.
* Which piece (several pieces are common on TOSCA): the sub-level set ``{d < d_i}`` is connected
  and holds the centre; the ring is the closed loop separating it from the rest of the surface,
  i.e. whose far side ``{d >= d_i}`` reaches the sub-mesh's cut or a mesh boundary. Other
  closed pieces only enclose islands of larger distance (bumps, regions behind a crease). This
  is the loop that winds once around the centre; it is decided topologically because polar
  angles (log map) are unreliable exactly where level sets split (near the cut locus).
* Status per point (:class:`RingStatus`, the worst over its rings): ``OK`` every level set is
  one closed loop; ``MULTI_PIECE_OK`` some level set had other pieces, the loop around the
  centre was kept; ``BOUNDARY`` a level set has no such loop and meets a mesh boundary;
  ``FAILED`` otherwise: the level set wraps around a thin part (two or more loops lead to the
  rest of the surface, none goes around the centre), the level set is empty, or the
  neighbourhood is degenerate. Failed rings hold NaN positions and weights and face -1; the
  other rings of the point are kept. Nothing raises for a bad neighbourhood.
* Orientation: every ring runs counter-clockwise about the normal at its centre seen from
  outside (the centre side on the left), the same for every ring of every point.
* Start point and alignment: a geodesic ray is traced from the centre
  (:func:`~sirf_viewer.engine.geometry.geodesic_ray.trace_ray`, straightest geodesic by unfolding
  triangles, pure Python) at polar angle ``start_angle`` (radians, counter-clockwise about the
  outward normal) from the edge towards the centre's neighbour with the smallest vertex id as
  potpourri3d's tracer read it (that edge carried into the intrinsic polar map by the vertex's
  least-squares tangent frame, so the ray passes beside the neighbour unless the fan is flat),
  in the centre's tangent plane scaled to a full turn of ``2 pi`` (an intrinsic angle: the same
  after an isometric bending). Ring ``i`` starts at its point nearest to the point at distance
  ``d_i`` along that ray, so all rings of a point start on one geodesic ray (aligned in angle).
  Where the ray stops being a shortest path before ``d_i`` (its point is farther than
  ``d_1 / 4`` from ring ``i``; this happens on thin or strongly curved parts), ring ``i``
  starts at its point nearest to the start of ring ``i - 1`` instead. A point whose ray cannot
  be started (non-manifold or degenerate faces at the centre) is FAILED. Sample ``k`` lies at
  arc-length fraction ``k / Ns`` from the start. (potpourri3d's ``GeodesicTracer`` is not used:
  it kills the process at many vertices of some valid irregular meshes.)
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import Optional, Sequence

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from sirf_viewer.engine.geometry.geodesic_ray import points_along, trace_ray
from sirf_viewer.engine.geometry.jobs import mesh_key, mesh_payload, on_worker_mesh
from sirf_viewer.engine.geometry.mesh import Mesh
from sirf_viewer.engine.geometry.patch import LocalPatch, PatchError, PatchIndex, local_patch, patch_index
from sirf_viewer.engine.parallel import pool
from sirf_viewer.engine.progress import ProgressCallback, report

RAY_TOLERANCE = 0.25  # the ray point must be this close to its ring, in units of d_1

pool.preload(__name__)  # the workers run rings_of_points


class RingStatus(IntEnum):
    """Outcome of ring extraction at one point (larger is worse)."""

    OK = 0
    MULTI_PIECE_OK = 1
    BOUNDARY = 2
    FAILED = 3


@dataclass(frozen=True)
class RingParams:
    """Ring sampling parameters (paper: Nr = 4, Ns = 80, r = 0.08 of the geodesic diameter).

    Attributes
    ----------
    n_rings : int
        Number of rings ``Nr`` (>= 1).
    n_samples : int
        Samples per ring ``Ns`` (>= 3).
    radius_fraction : float
        Outer ring radius divided by the shape's geodesic diameter (> 0).
    """

    n_rings: int = 4
    n_samples: int = 80
    radius_fraction: float = 0.08

    def __post_init__(self) -> None:
        if int(self.n_rings) != self.n_rings or self.n_rings < 1:
            raise ValueError(f"RingParams.n_rings must be an integer >= 1, got {self.n_rings!r}")
        if int(self.n_samples) != self.n_samples or self.n_samples < 3:
            raise ValueError(f"RingParams.n_samples must be an integer >= 3, got {self.n_samples!r}")
        if not (np.isfinite(self.radius_fraction) and self.radius_fraction > 0):
            raise ValueError(f"RingParams.radius_fraction must be > 0, got {self.radius_fraction!r}")


@dataclass(frozen=True, eq=False)
class RingSet:
    """Iso-geodesic rings of several points.

    Attributes
    ----------
    centers : (n_points,) int64
        Cleaned vertex ids of the centres.
    radii : (n_rings,) float64
        Target distances ``d_i = i r / Nr`` (mesh units).
    positions : (n_points, n_rings, n_samples, 3) float64
        Sample positions; NaN on rings that failed.
    faces : (n_points, n_rings, n_samples) int64
        Mesh face holding each sample; -1 on rings that failed.
    barycentric : (n_points, n_rings, n_samples, 3) float64
        Weights of the sample on that face's three corners (sum 1); NaN on failed rings.
    status : (n_points,) int8
        :class:`RingStatus` of each point (the worst over its rings).
    """

    centers: np.ndarray
    radii: np.ndarray
    positions: np.ndarray
    faces: np.ndarray
    barycentric: np.ndarray
    status: np.ndarray

    @property
    def ok(self) -> np.ndarray:
        """(n_points,) bool: every ring of the point is valid (status OK or MULTI_PIECE_OK)."""
        return self.status <= RingStatus.MULTI_PIECE_OK

    def interpolate(self, mesh_faces: np.ndarray, values: np.ndarray) -> np.ndarray:
        """Linear interpolation of per-vertex values at the ring samples.

        Parameters
        ----------
        mesh_faces : (n_faces, 3) int64
            ``Mesh.faces`` of the mesh the rings were computed on.
        values : (n_vertices, k) or (n_vertices,) float
            Per-vertex values.

        Returns
        -------
        (n_points, n_rings, n_samples, k) float64, or (n_points, n_rings, n_samples) for 1-D
        ``values``; NaN on failed rings.
        """
        values = np.asarray(values, dtype=np.float64)
        squeeze = values.ndim == 1
        if squeeze:
            values = values[:, None]
        if values.ndim != 2:
            raise ValueError(f"values must be (n_vertices,) or (n_vertices, k), got shape {values.shape}")
        mesh_faces = np.asarray(mesh_faces)
        if mesh_faces.ndim != 2 or mesh_faces.shape[1] != 3:
            raise ValueError(f"mesh_faces must be (n_faces, 3), got shape {mesh_faces.shape}")
        if mesh_faces.size and int(mesh_faces.max()) >= values.shape[0]:
            raise ValueError(f"values has {values.shape[0]} rows but the faces refer to vertex {int(mesh_faces.max())}")
        if self.faces.size and int(self.faces.max()) >= mesh_faces.shape[0]:
            raise ValueError("mesh_faces does not belong to these rings (face id out of range)")
        corners = mesh_faces[np.maximum(self.faces, 0)]  # (n, Nr, Ns, 3)
        out = np.einsum("...c,...ck->...k", self.barycentric, values[corners])
        return out[..., 0] if squeeze else out


def ring_radius(mesh: Mesh, params: RingParams = RingParams(), solver=None) -> float:
    """Outer ring radius ``params.radius_fraction * geodesic diameter`` in mesh units."""
    from sirf_viewer.engine.geometry.geodesic import GeodesicSolver, geodesic_diameter

    solver = solver if solver is not None else GeodesicSolver(mesh)
    return float(params.radius_fraction * geodesic_diameter(solver))


def compute_rings(
    mesh: Mesh,
    centers: Sequence[int] | np.ndarray | int,
    radius: float,
    params: RingParams = RingParams(),
    graph: Optional[sp.csr_matrix] = None,
    start_angle: float = 0.0,
    progress: Optional[ProgressCallback] = None,
    processes: Optional[int] = None,
) -> RingSet:
    """Iso-geodesic rings around each centre.

    Parameters
    ----------
    mesh : Mesh
    centers : int or (n_points,) array_like of int
        Cleaned vertex ids.
    radius : float
        Outer ring radius ``r`` in mesh units (see :func:`ring_radius`).
    params : RingParams
        ``n_rings`` and ``n_samples`` are used here (``radius_fraction`` only by :func:`ring_radius`).
    graph : (n_vertices, n_vertices) csr_matrix, optional
        Edge-length graph (``GeodesicSolver.edge_graph``); per-mesh structures are cached per mesh.
    start_angle : float
        Polar angle (radians, counter-clockwise about the normal) where every ring starts.
    progress : ProgressCallback, optional
        Called as ``progress("rings", fraction)``.
    processes : int, optional
        Worker processes for the centres (:mod:`~sirf_viewer.engine.parallel.pool`): 1 computes
        here, serially; None takes ``SIRF_RING_PROCESSES`` or all cores. Processes are used
        only for enough centres to pay off (``pool.MIN_CENTERS_TO_START`` to start the
        pool, ``pool.MIN_PARALLEL_CENTERS`` once it runs) and never inside a daemonic
        process or a Dask worker; the result is bit-identical either way.

    Returns
    -------
    RingSet

    Raises
    ------
    ValueError
        Bad centre ids, radius or angle.
    sirf_viewer.engine.parallel.pool.PoolError
        A worker process failed or died (the message names the mesh and the centres).
    """
    centers, radii = checked_ring_inputs(mesh, centers, radius, params, start_angle)
    index = patch_index(mesh, graph)
    workers = pool.processes_for(centers.size, processes)
    if workers > 1:
        return rings_in_workers(mesh, index, centers, radii, int(params.n_samples), start_angle, progress, workers)
    arrays = rings_of_points(mesh, index, centers, radii, int(params.n_samples), start_angle, progress)
    report(progress, "rings", 1.0)
    return RingSet(centers, radii, *arrays)


def compute_rings_parallel(
    mesh: Mesh,
    centers: Sequence[int] | np.ndarray | int,
    radius: float,
    params=None,
    graph: Optional[sp.csr_matrix] = None,
    start_angle: float = 0.0,
    progress: Optional[ProgressCallback] = None,
    processes: Optional[int] = None,
):
    """:func:`compute_rings` in worker processes, whatever the number of centres.

    Parameters are those of :func:`compute_rings`; ``processes`` (>= 1, default
    :func:`~.pool.default_processes`) is the number of workers used (even 1: one worker process).
    Use ``compute_rings`` itself to choose between serial and parallel automatically.

    Returns
    -------
    RingSet
        Bit-identical to the serial result.

    Raises
    ------
    ValueError
        Bad centre ids, radius, angle or ``processes``.
    PoolError
        A worker failed or died.
    """
    params = params if params is not None else RingParams()
    if processes is not None and (int(processes) != processes or processes < 1):
        raise ValueError(f"processes must be an integer >= 1, got {processes!r}")
    centers, radii = checked_ring_inputs(mesh, centers, radius, params, start_angle)
    index = patch_index(mesh, graph)
    workers = min(pool.default_processes() if processes is None else int(processes), pool.MAX_PROCESSES)
    return rings_in_workers(mesh, index, centers, radii, int(params.n_samples), start_angle, progress, max(1, workers))


def rings_in_workers(
    mesh: Mesh,
    index: PatchIndex,
    centers: np.ndarray,
    radii: np.ndarray,
    n_samples: int,
    start_angle: float,
    progress: Optional[ProgressCallback],
    processes: int,
):
    """The rings of validated centres, computed in ``processes`` worker processes.

    potpourri3d's fast marching holds the GIL, so threads do not overlap it: the centres are
    split into chunks for the pool (:func:`~sirf_viewer.engine.parallel.pool.run_chunks`), each
    worker rebuilds the mesh and its patch index once
    (:func:`~sirf_viewer.engine.geometry.jobs.worker_mesh`) and runs :func:`rings_of_points`; the
    chunks are put together in order, so the result is bit-identical to the serial one.

    Parameters
    ----------
    mesh : Mesh
    index : PatchIndex
        ``patch_index(mesh, graph)``; its graph is sent to the workers.
    centers : (n_points,) int64
        Valid cleaned vertex ids.
    radii : (n_rings,) float64
        Ring distances, mesh units.
    n_samples : int
    start_angle : float
        Radians.
    progress : ProgressCallback, optional
        ``progress("rings", fraction)``; may raise ``Cancelled``.
    processes : int
        Chunks in flight at once (the pool has at least this many processes).

    Returns
    -------
    RingSet
    """
    n = int(centers.size)
    positions, faces, bary, status = empty_ring_arrays(n, radii.size, n_samples)
    report(progress, "rings", 0.0)
    if n:
        lead = (rings_of_points, mesh_key(mesh, index.graph), mesh_payload(mesh, index.graph))
        try:
            pool.run_chunks(
                on_worker_mesh,
                lead,
                centers,
                (radii, n_samples, start_angle),
                (positions, faces, bary, status),
                in_flight=processes,
                what=mesh.source,
                noun="rings",
                progress=progress,
                stage="rings",
            )
        except pool.PoolStartFailed as exc:
            pool.disable(str(exc))
            positions, faces, bary, status = rings_of_points(
                mesh, index, centers, radii, n_samples, start_angle, progress
            )
    report(progress, "rings", 1.0)
    return RingSet(centers, radii, positions, faces, bary, status)


def checked_ring_inputs(
    mesh: Mesh, centers: Sequence[int] | np.ndarray | int, radius: float, params: RingParams, start_angle: float
) -> tuple[np.ndarray, np.ndarray]:
    """Validate the arguments of :func:`compute_rings`.

    Returns
    -------
    centers : (n_points,) int64
    radii : (n_rings,) float64
        ``d_i = i r / Nr``, mesh units.

    Raises
    ------
    ValueError
        Bad centre ids, radius or angle.
    """
    centers = np.atleast_1d(np.asarray(centers)).reshape(-1)
    if centers.size and not np.issubdtype(centers.dtype, np.integer):
        raise ValueError(f"centers must be integer vertex ids, got dtype {centers.dtype}")
    centers = centers.astype(np.int64)
    bad = centers[(centers < 0) | (centers >= mesh.n_vertices)]
    if bad.size:
        raise ValueError(f"{mesh.source}: centre vertex {int(bad[0])} is out of range 0..{mesh.n_vertices - 1}")
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be a positive number of mesh units, got {radius!r}")
    if not np.isfinite(start_angle):
        raise ValueError(f"start_angle must be a finite number of radians, got {start_angle!r}")
    n_rings = int(params.n_rings)
    return centers, float(radius) * np.arange(1, n_rings + 1) / n_rings


def empty_ring_arrays(
    n_points: int, n_rings: int, n_samples: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(positions, faces, barycentric, status)`` of ``n_points`` points, all rings failed (see :class:`RingSet`)."""
    return (
        np.full((n_points, n_rings, n_samples, 3), np.nan),
        np.full((n_points, n_rings, n_samples), -1, dtype=np.int64),
        np.full((n_points, n_rings, n_samples, 3), np.nan),
        np.zeros(n_points, dtype=np.int8),
    )


def rings_of_points(
    mesh: Mesh,
    index: PatchIndex,
    centers: np.ndarray,
    radii: np.ndarray,
    n_samples: int,
    start_angle: float,
    progress: Optional[ProgressCallback] = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The serial loop of :func:`compute_rings` over validated centres (also run by the ring workers).

    Parameters
    ----------
    mesh : Mesh
    index : PatchIndex
        ``patch_index(mesh, graph)``.
    centers : (n_points,) int64
        Valid cleaned vertex ids.
    radii : (n_rings,) float64
        Ring distances ``d_i``, mesh units.
    n_samples : int
    start_angle : float
        Radians.
    progress : ProgressCallback, optional
        Called as ``progress("rings", fraction)`` about 100 times, never with 1.0.

    Returns
    -------
    positions, faces, barycentric, status
        The arrays of a :class:`RingSet` (shapes and dtypes as there).
    """
    n = int(centers.size)
    positions, faces, bary, status = empty_ring_arrays(n, radii.size, n_samples)
    step = max(1, n // 100)
    for k, center in enumerate(centers.tolist()):
        if k % step == 0:
            report(progress, "rings", k / max(n, 1))
        status[k] = _rings_of_point(mesh, index, center, radii, n_samples, start_angle, positions[k], faces[k], bary[k])
    return positions, faces, bary, status


# --------------------------------------------------------------------------- one point


def _rings_of_point(
    mesh: Mesh,
    index: PatchIndex,
    center: int,
    radii: np.ndarray,
    n_samples: int,
    start_angle: float,
    out_pos: np.ndarray,
    out_face: np.ndarray,
    out_bary: np.ndarray,
) -> int:
    """Fill the (Nr, Ns, ...) outputs of one point in place; return its RingStatus."""
    try:
        patch = local_patch(mesh, center, float(radii[-1]), index)
        if patch.trusted <= radii[-1]:
            return RingStatus.FAILED
        starts = _start_targets(mesh, index, center, radii, start_angle)
    except (PatchError, RuntimeError, ValueError):
        return RingStatus.FAILED
    seg = _level_segments(patch, radii)
    chains = _chain(seg)
    worst = RingStatus.OK
    previous = None  # start point of the last ring made
    on_ray = RAY_TOLERANCE * float(radii[0])
    for level in range(radii.size):
        mine = [c for c in chains if seg.level[c.idx[0]] == level]
        loop, ring_status = _choose_loop(mine, seg, patch, float(radii[level]))
        worst = max(worst, ring_status)
        if loop is None:
            continue
        arcs = _loop_arcs(loop, seg)
        f, b, gap = _resample(arcs, loop, seg, starts[level], n_samples)
        if gap > on_ray and previous is not None:  # the ray stopped being shortest before d_i
            f, b, _ = _resample(arcs, loop, seg, previous, n_samples)
        out_face[level] = patch.face_ids[f]
        out_bary[level] = b
        out_pos[level] = np.einsum("sc,scx->sx", b, patch.vertices.take(patch.faces.take(f, axis=0), axis=0))
        previous = out_pos[level, 0]
    return int(worst)


def _start_targets(mesh: Mesh, index: PatchIndex, center: int, radii: np.ndarray, start_angle: float) -> np.ndarray:
    """(Nr, 3) points at distance d_i along the geodesic ray from the centre at ``start_angle``.

    Raises
    ------
    PatchError
        The ray cannot be started (non-manifold or degenerate faces at the centre).
    """
    path = trace_ray(mesh, index, center, start_angle, float(radii[-1]))
    return points_along(path, radii)


@dataclass
class _Segments:
    """Directed level-set segments, one per crossed face and level (S segments)."""

    level: np.ndarray  # (S,) int64
    face: np.ndarray  # (S,) int64 patch face
    start_key: np.ndarray  # (S,) int64 edge key (with level) of the start point
    end_key: np.ndarray  # (S,) int64
    start_bary: np.ndarray  # (S, 3) float64 weights on the face's corners
    end_bary: np.ndarray  # (S, 3)
    start: np.ndarray  # (S, 3) positions
    end: np.ndarray  # (S, 3)


def _level_segments(patch: LocalPatch, levels: np.ndarray) -> _Segments:
    """Marching triangles for all levels at once (a vertex exactly at a level counts as above)."""
    F, d = patch.faces, patch.distance
    nv = patch.vertices.shape[0]
    dF = d[F]  # (m, 3)
    above = dF[None, :, :] >= levels[:, None, None]  # (L, m, 3)
    # crossed: some corners above and some not (column by column: reductions over axis 2 are slow)
    lev, face = np.nonzero((above[:, :, 0] != above[:, :, 1]) | (above[:, :, 1] != above[:, :, 2]))
    L = levels[lev]
    ab = dF.take(face, axis=0) >= L[:, None]  # (S, 3) = above[lev, face]
    b0, b1, b2 = ab[:, 0], ab[:, 1], ab[:, 2]
    # the corner that differs from the other two, and whether it is the one above
    first, second = b1 == b2, b0 == b2
    odd = np.where(first, 0, np.where(second, 1, 2))
    odd_above = np.where(first, b0, np.where(second, b1, b2))
    rows = np.arange(lev.size)
    k0, k1, k2 = odd, (odd + 1) % 3, (odd + 2) % 3
    corners = F.take(face, axis=0)  # take: a row gather several times faster than [ ]
    o, p, q = corners[rows, k0], corners[rows, k1], corners[rows, k2]
    do, dp, dq = d[o], d[p], d[q]
    t_op = (L - do) / (dp - do)  # point on edge o->p
    t_qo = (L - dq) / (do - dq)  # point on edge q->o
    b_op = np.zeros((lev.size, 3))
    b_qo = np.zeros((lev.size, 3))
    b_op[rows, k0], b_op[rows, k1] = 1.0 - t_op, t_op
    b_qo[rows, k2], b_qo[rows, k0] = 1.0 - t_qo, t_qo
    key_op = lev * nv * nv + np.minimum(o, p) * nv + np.maximum(o, p)
    key_qo = lev * nv * nv + np.minimum(q, o) * nv + np.maximum(q, o)
    # odd corner below: from edge op to edge qo keeps the centre side on the left
    forward = ~odd_above
    start_b = np.where(forward[:, None], b_op, b_qo)
    end_b = np.where(forward[:, None], b_qo, b_op)
    V = patch.vertices
    tri = V.take(corners, axis=0)
    return _Segments(
        lev,
        face,
        np.where(forward, key_op, key_qo),
        np.where(forward, key_qo, key_op),
        start_b,
        end_b,
        np.einsum("sc,scx->sx", start_b, tri),
        np.einsum("sc,scx->sx", end_b, tri),
    )


@dataclass
class _Chain:
    idx: np.ndarray  # (k,) int64 segment indices in order
    closed: bool


def _chain(seg: _Segments) -> list[_Chain]:
    """Link segments whose end edge is the next one's start edge."""
    S = seg.level.size
    if S == 0:
        return []
    order = np.argsort(seg.start_key, kind="stable")
    sorted_keys = seg.start_key[order]
    pos = np.minimum(np.searchsorted(sorted_keys, seg.end_key), S - 1)
    found = sorted_keys[pos] == seg.end_key
    nxt = np.where(found, order[pos], -1)
    has_prev = np.zeros(S, dtype=bool)
    has_prev[nxt[found]] = True
    nxt_list = nxt.tolist()
    visited = bytearray(S)
    chains: list[_Chain] = []
    starts = np.flatnonzero(~has_prev).tolist() + list(range(S))
    for s in starts:
        if visited[s]:
            continue
        path = []
        cur = s
        while cur >= 0 and not visited[cur]:
            visited[cur] = 1
            path.append(cur)
            cur = nxt_list[cur]
        chains.append(_Chain(np.asarray(path, dtype=np.int64), cur == s))
    return chains


def _choose_loop(chains: list[_Chain], seg: _Segments, patch: LocalPatch, level: float) -> tuple[Optional[_Chain], int]:
    """The piece of one level set that goes around the centre, and the ring's status.

    The sub-level set {d < level} is connected and holds the centre; the level set is its
    boundary. The piece wanted is the one between it and the rest of the surface: the closed
    loop whose far side ({d >= level}) reaches the patch's cut or a mesh boundary (when
    nothing does, the biggest far-side region counts). Other closed pieces enclose islands
    of larger distance. Two or more such loops mean the level set wraps around a thin part
    (no single piece goes around the centre): FAILED.
    """
    if not chains:  # everything reachable is closer than the level: a boundary, or a tiny surface
        # (the patch is trusted beyond the level, so "outside" vertices closer than it are on a boundary)
        touches = bool((patch.distance < level)[patch.outside].any())
        return None, (RingStatus.BOUNDARY if touches else RingStatus.FAILED)
    closed = [c for c in chains if c.closed and c.idx.size >= 3]
    if len(chains) == 1:
        return (closed[0], RingStatus.OK) if closed else (None, RingStatus.BOUNDARY)
    if not closed:
        return None, RingStatus.BOUNDARY
    reaches = _far_side_reaches_outside(closed, seg, patch, level)
    outer = [c for c, r in zip(closed, reaches) if r]
    if len(outer) == 1:
        return outer[0], RingStatus.MULTI_PIECE_OK
    if not outer and any(not c.closed for c in chains):
        return None, RingStatus.BOUNDARY
    return None, RingStatus.FAILED


def _far_side_reaches_outside(chains: list[_Chain], seg: _Segments, patch: LocalPatch, level: float) -> list[bool]:
    """For each closed chain: does its {d >= level} side connect to the patch's outside?"""
    F, d = patch.faces, patch.distance
    nv = d.size
    far = d >= level
    head = np.concatenate((F[:, 0], F[:, 1], F[:, 2]))  # the sides (0, 1), (1, 2), (2, 0) of every face
    tail = np.concatenate((F[:, 1], F[:, 2], F[:, 0]))
    keep = far[head] & far[tail]
    head, tail = head[keep], tail[keep]
    # the far-far sides as a csr graph built directly (a coo one costs two more conversions); the
    # labels number the components by their smallest vertex, so they do not depend on edge order
    indptr = np.zeros(nv + 1, dtype=np.int32)  # int32: what csgraph works in (no cast)
    np.cumsum(np.bincount(head, minlength=nv), out=indptr[1:])
    indices = tail[np.argsort(head, kind="stable")].astype(np.int32)
    graph = sp.csr_matrix((np.ones(indices.size), indices, indptr), shape=(nv, nv))
    n_comp, label = connected_components(graph, directed=False)
    outside = np.zeros(n_comp, dtype=bool)
    outside[label[far & patch.outside]] = True
    if not outside.any():
        sizes = np.bincount(label[far], minlength=n_comp)
        outside[int(np.argmax(sizes))] = True
    result = []
    for chain in chains:
        corners = F[seg.face[chain.idx[0]]]
        result.append(bool(outside[label[corners[far[corners]][0]]]))
    return result


@dataclass
class _LoopArcs:
    """Arc-length table of one loop (shared by the two start-point searches of a ring)."""

    a: np.ndarray  # (k, 3) segment start points
    ab: np.ndarray  # (k, 3) segment vectors
    length: np.ndarray  # (k,) segment lengths
    length_sq: np.ndarray  # (k,) max(length**2, 1e-300)
    cum: np.ndarray  # (k + 1,) arc length at each segment start, then the total


def _loop_arcs(loop: _Chain, seg: _Segments) -> _LoopArcs:
    idx = loop.idx
    a = seg.start.take(idx, axis=0)
    ab = seg.end.take(idx, axis=0) - a
    length = np.sqrt(np.add.reduce(ab * ab, axis=1))  # = np.linalg.norm(ab, axis=1), without its overhead
    cum = np.empty(idx.size + 1)
    cum[0] = 0.0
    np.cumsum(length, out=cum[1:])
    return _LoopArcs(a, ab, length, np.maximum(length**2, 1e-300), cum)


def _resample(
    arcs: _LoopArcs, loop: _Chain, seg: _Segments, target: np.ndarray, n_samples: int
) -> tuple[np.ndarray, np.ndarray, float]:
    """Ns samples equally spaced in arc length from the loop point nearest ``target``.

    Returns faces (Ns,) int64 (patch faces), barycentric weights (Ns, 3) float64 and the
    distance from ``target`` to the start point (mesh units).
    """
    idx = loop.idx
    a, ab, seg_len, cum = arcs.a, arcs.ab, arcs.length, arcs.cum
    total = cum[-1]
    # np.minimum(np.maximum()) instead of np.clip (its Python wrapper costs more than the work)
    t = np.minimum(np.maximum(np.einsum("ij,ij->i", target - a, ab) / arcs.length_sq, 0.0), 1.0)
    off = a + t[:, None] * ab - target
    gap = np.sqrt(np.add.reduce(off * off, axis=1))
    j0 = int(np.argmin(gap))
    s0 = cum[j0] + t[j0] * seg_len[j0]
    s = np.mod(s0 + total * np.arange(n_samples) / n_samples, total)
    j = np.minimum(np.maximum(np.searchsorted(cum, s, side="right") - 1, 0), idx.size - 1)
    lj = seg_len[j]
    w = np.where(lj > 0, (s - cum[j]) / np.where(lj > 0, lj, 1.0), 0.0)
    w = np.minimum(np.maximum(w, 0.0), 1.0)[:, None]
    ij = idx[j]
    weights = (1.0 - w) * seg.start_bary.take(ij, axis=0) + w * seg.end_bary.take(ij, axis=0)
    return seg.face[ij], weights, float(gap[j0])


def explain_rings(
    mesh: Mesh, center: int, radius: float, params: RingParams = RingParams(), graph: Optional[sp.csr_matrix] = None
) -> list[str]:
    """One line per ring of ``center`` saying how its level set looked and why it got its status.

    Meant for messages (CLI, GUI tool tips, test reports); :func:`compute_rings` applies the
    same rules.
    """
    index = patch_index(mesh, graph)
    radii = float(radius) * np.arange(1, params.n_rings + 1) / params.n_rings
    try:
        patch = local_patch(mesh, int(center), float(radii[-1]), index)
    except (PatchError, RuntimeError, ValueError) as exc:
        return [f"vertex {center}: no local patch ({exc})"]
    if patch.trusted <= radii[-1]:
        return [
            f"vertex {center}: the local patch stayed too small (distances trusted up to "
            f"{patch.trusted:.4g} < r = {radii[-1]:.4g})"
        ]
    seg = _level_segments(patch, radii)
    chains = _chain(seg)
    lines = []
    for level, d in enumerate(radii):
        mine = [c for c in chains if seg.level[c.idx[0]] == level]
        _, status = _choose_loop(mine, seg, patch, float(d))
        closed = [c for c in mine if c.closed and c.idx.size >= 3]
        n_outer = (
            sum(_far_side_reaches_outside(closed, seg, patch, float(d))) if len(mine) > 1 and closed else len(closed)
        )
        lines.append(
            f"vertex {center} ring {level + 1} (d = {d:.4g}): {len(mine)} piece(s), "
            f"{len(closed)} closed, {n_outer} leading to the rest of the surface -> "
            f"{RingStatus(status).name}"
        )
    return lines


def fill_failed_rings(ring_descriptors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Give every point a usable ring descriptor by repeating its last valid inner ring.

    A FAILED ring is nearly always an outer ring that wraps around a limb (see the module
    docstring): the same happens at the corresponding point of another pose, so repeating
    the point's largest valid ring in its place keeps the descriptor comparable instead of
    dropping a quarter of the points of a human shape. Points whose first ring failed
    keep NaN.

    Parameters
    ----------
    ring_descriptors : (n_points, n_rings, n_samples, k) float64
        From :meth:`RingSet.interpolate`; NaN on failed rings.

    Returns
    -------
    filled : (n_points, n_rings, n_samples, k) float64
        A copy with each failed ring replaced by the nearest valid ring inside it.
    n_filled : (n_points,) int64
        How many rings of each point were filled.
    """
    filled = np.array(ring_descriptors, dtype=np.float64, copy=True)
    valid = np.isfinite(filled).all(axis=(2, 3))  # (n_points, n_rings)
    n_filled = np.zeros(filled.shape[0], dtype=np.int64)
    for ring in range(1, filled.shape[1]):
        take = ~valid[:, ring] & valid[:, ring - 1]
        filled[take, ring] = filled[take, ring - 1]
        valid[take, ring] = True
        n_filled += take
    return filled, n_filled
