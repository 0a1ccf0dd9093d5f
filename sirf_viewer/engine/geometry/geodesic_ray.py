"""Straightest geodesic rays from a vertex, traced by unfolding triangles (no native tracer).

The rings of one point start on one geodesic ray from their centre
(:mod:`sirf_viewer.engine.rings`). potpourri3d's ``GeodesicTracer.trace_geodesic_from_vertex``
did that, but it kills the whole process (a segfault, no Python exception) at many start
vertices of some valid irregular meshes (valence-3 vertices, edge lengths varying 20x), so the
ray is traced here, in pure Python over the mesh's edge/face tables:

* Directions at a vertex are polar angles of its discrete tangent plane: the corner angles of
  the faces around the vertex, taken counter-clockwise about the outward normal (the faces'
  orientation), scaled by ``2 pi / (angle sum)`` so that a full turn is ``2 pi`` (the polar map
  of Polthier and Schmies; bending the surface isometrically does not change them).
* Polar angle 0 at an interior vertex is the direction of the edge to its neighbour with the
  smallest id *as potpourri3d's tracer read it*: that edge projected onto the tangent plane of
  the area-weighted normal (``patch.center_frame``'s ``e1``), then carried into the polar map
  by the vertex's least-squares tangent frame (geometry-central's vertex tangent basis, see
  :func:`_reference_angle`). On a flat fan this is the edge itself; on a curved one it lies a
  little off the edge (0.03-0.06 deg median on TOSCA), so the ray passes beside the neighbour
  rather than through it. Through it, the ray would leave by the straightest rule below, where
  potpourri3d's tracer (and any ray started a hair to one side) leaves as if it had passed on
  one side: the two rays then part by up to half the neighbour's angle defect, and ring starts
  moved by more than 5% of the ring radius at 5-10% of the points. At a boundary vertex
  polar angle 0 is the edge itself (angles unscaled).
* Inside a face the ray is a straight line; crossing an edge the next face is unfolded into
  the plane of the current one (placed by its edge lengths on the other side of the shared
  edge), so the ray stays a straight line of the developed strip and its length is the
  geodesic length.
* Through a vertex (the ray meets it within ``VERTEX_SNAP`` of an edge's length) it leaves
  along the *straightest* direction: the one with equal angle on both sides (half the vertex's
  angle sum), which is the straight line again where the surface is flat.
* The ray stops at a mesh boundary, a degenerate face or a non-manifold vertex, and returns
  what it traced so far.

Everything is deterministic (the same mesh and arguments give the same polyline) and bounded
(at most ``MAX_STEPS`` faces per ray).
"""

from __future__ import annotations

import math
import weakref
from typing import Optional

import numpy as np

from .mesh import Mesh
from .patch import PatchError, PatchIndex

VERTEX_SNAP = 1e-9  # a crossing this close to an edge's end (fraction of the edge) passes through the vertex
MAX_STEPS = 100_000  # faces crossed by one ray at most


def trace_ray(mesh: Mesh, index: PatchIndex, center: int, angle: float, length: float) -> np.ndarray:
    """Polyline of the straightest geodesic of ``length`` from ``center`` at polar ``angle``.

    Parameters
    ----------
    mesh : Mesh
    index : PatchIndex
        ``patch_index(mesh)`` (the edge/face tables are used, not the graph).
    center : int
        Cleaned vertex id of the start.
    angle : float
        Polar angle (radians, counter-clockwise about the outward normal) in the centre's tangent
        plane scaled to a full turn of ``2 pi``; 0 is the edge towards the centre's neighbour with
        the smallest vertex id as potpourri3d's tracer read it (see the module docstring).
    length : float
        Geodesic length to trace (mesh units, > 0).

    Returns
    -------
    (k, 3) float64
        The centre, each edge or vertex crossing, and the end point (k >= 2); shorter than
        ``length`` when the ray meets a mesh boundary or a degenerate face first.

    Raises
    ------
    PatchError
        The centre's faces do not form one fan (non-manifold vertex), a corner is degenerate, or
        the ray cannot leave the centre.
    """
    if not (np.isfinite(angle) and np.isfinite(length) and length > 0):
        raise PatchError(f"a geodesic ray needs a finite angle and a positive length, got {angle!r}, {length!r}")
    tab = _tables(mesh, index)
    center = int(center)
    fan = _fan(tab, center)
    if fan is None:
        raise PatchError(f"{mesh.source}: the faces at vertex {center} do not form one fan")
    faces, firsts, corners, closed = fan
    total = sum(corners)
    if not total > 0:
        raise PatchError(f"{mesh.source}: the faces at vertex {center} have no angle")
    if closed:  # a full turn is 2 pi; zero is the projected edge to the smallest neighbour id
        turn = (float(angle) + _reference_angle(tab, center, firsts, corners, total)) % (2.0 * math.pi)
        phi = turn * total / (2.0 * math.pi)
    else:  # a boundary vertex: unscaled angles from the edge to the smallest neighbour id
        last = next(c for c in tab.F[faces[-1]] if c not in (center, firsts[-1]))
        edges = firsts + [last]
        reference = edges.index(min(edges))
        phi = sum(corners[:reference]) + float(angle)
    state = _leave_vertex(tab, center, faces, corners, phi, 0.0)
    if state is None:
        raise PatchError(f"{mesh.source}: the ray at vertex {center} points out of its faces")
    points = [tab.V[center]]
    _walk(tab, state, float(length), points)
    if len(points) < 2:
        raise PatchError(f"{mesh.source}: the ray from vertex {center} could not leave it")
    return np.asarray(points, dtype=np.float64)


def points_along(polyline: np.ndarray, distances: np.ndarray) -> np.ndarray:
    """(k, 3) float64 points of ``polyline`` at arc lengths ``distances`` (clamped to its end)."""
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(polyline, axis=0), axis=1))])
    return np.stack([np.interp(distances, along, polyline[:, k]) for k in range(3)], axis=1)


# ------------------------------------------------------------------------------- internals


class _Tables:
    """Rows of the mesh as Python tuples and lists, converted on first use and kept (the walk takes
    a few dozen steps per ray: numpy calls on 3-vectors would cost more than the arithmetic; only
    the rows near traced rays are ever converted, so a big mesh does not double in memory)."""

    def __init__(self, mesh: Mesh, index: PatchIndex) -> None:
        self._vertices, self._faces, self._index = mesh.vertices, mesh.faces, index
        self.n = mesh.n_vertices
        self.V = _Rows(lambda i: tuple(self._vertices[i].tolist()))
        self.F = _Rows(lambda f: self._faces[f].tolist())
        self.faces_at = _Rows(
            lambda v: self._index.vertex_faces[
                self._index.vertex_face_ptr[v] : self._index.vertex_face_ptr[v + 1]
            ].tolist()
        )

        self.across = _Rows(self._across)

    def _across(self, f: int) -> list:
        """The faces across the sides (row[0], row[1]), (row[1], row[2]), (row[2], row[0]) of face
        ``f`` (-1 on a boundary)."""
        pairs = self._index.edge_faces.take(self._index.face_edges[f], axis=0).tolist()  # take: fast row gather
        return [g1 if g0 == f else g0 for g0, g1 in pairs]


class _Rows(dict):
    """A dict that fills itself from ``make(key)`` on a miss."""

    def __init__(self, make) -> None:
        super().__init__()
        self._make = make

    def __missing__(self, key):
        value = self[key] = self._make(key)
        return value


_TABLES: "weakref.WeakKeyDictionary[PatchIndex, _Tables]" = weakref.WeakKeyDictionary()


def _tables(mesh: Mesh, index: PatchIndex) -> _Tables:
    tab = _TABLES.get(index)
    if tab is None:
        tab = _TABLES[index] = _Tables(mesh, index)
    return tab


class _State:
    """The face being crossed, laid out in the plane, and where the ray is in it."""

    __slots__ = ("corners", "direction", "entry", "face", "point", "walked", "xy")

    def __init__(self, face: int, corners: list, xy: list, point: tuple, direction: tuple, entry: int, walked: float):
        self.face = face  # mesh face id
        self.corners = corners  # [i, j, k] its vertex ids (side 0: i-j, 1: j-k, 2: k-i)
        self.xy = xy  # [(x, y)] * 3 plane positions of the corners
        self.point = point  # (x, y) where the ray is (the last point traced)
        self.direction = direction  # (x, y) unit direction of the ray
        self.entry = entry  # side entered through; -1 when leaving corner 0 (a vertex)
        self.walked = walked  # length traced so far (mesh units)


def _sub(a: tuple, b: tuple) -> tuple:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _norm(a: tuple) -> float:
    return math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])


def _dot(a: tuple, b: tuple) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a: tuple, b: tuple) -> tuple:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _add(a: tuple, b: tuple, w: float) -> tuple:
    """``a + w b``."""
    return (a[0] + w * b[0], a[1] + w * b[1], a[2] + w * b[2])


def _unit(a: tuple) -> Optional[tuple]:
    size = _norm(a)
    return (a[0] / size, a[1] / size, a[2] / size) if size > 0 and math.isfinite(size) else None


def _corner_angle(V: list, v: int, a: int, b: int) -> float:
    """Angle (radians) at ``v`` of the triangle (v, a, b)."""
    p, q = _sub(V[a], V[v]), _sub(V[b], V[v])
    return math.atan2(_norm(_cross(p, q)), _dot(p, q))


def _fan(tab: _Tables, v: int):
    """The faces at ``v`` in counter-clockwise order about the outward normal.

    Returns ``(faces, firsts, corner_angles, closed)``: each face is ``(v, a, b)`` in its own
    cyclic order (``firsts`` holds the ``a``; the next face's ``a`` is this one's ``b``), the
    cycle of a closed fan starting at the face whose ``a`` is the smallest neighbour id, an open
    fan (boundary vertex) at its first face. None when the faces do not form one fan.
    """
    around = tab.faces_at[v]
    by_first: dict[int, tuple[int, int]] = {}
    seconds = set()
    for f in around:
        row = tab.F[f]
        k = row.index(v)
        a, b = row[(k + 1) % 3], row[(k + 2) % 3]
        if a in by_first or b in seconds:
            return None
        by_first[a] = (f, b)
        seconds.add(b)
    starts = [a for a in by_first if a not in seconds]
    if not around or len(starts) > 1:
        return None
    closed = not starts
    a = min(by_first) if closed else starts[0]
    faces, firsts, corners = [], [], []
    while a in by_first and len(faces) < len(around):
        f, b = by_first[a]
        faces.append(f)
        firsts.append(a)
        corners.append(_corner_angle(tab.V, v, a, b))
        a = b
    if len(faces) != len(around) or (closed and a != firsts[0]):
        return None
    return faces, firsts, corners, closed


def _reference_angle(tab: _Tables, v: int, firsts: list, corners: list, total: float) -> float:
    """Scaled polar angle (radians, from the fan's first edge) of polar angle 0 at ``v``.

    Polar angle 0 is the edge to the smallest neighbour id projected onto the tangent plane of
    the area-weighted normal (``patch.center_frame``'s ``e1``), carried to the intrinsic polar
    map by the vertex's least-squares tangent frame: with ``N`` the angle-weighted normal,
    ``p_j`` the edges to the neighbours projected onto the plane normal to ``N`` and ``psi_j``
    their scaled polar angles, ``bX = unit(sum_j R_N(-psi_j) p_j)`` has polar angle 0 and
    ``bY = N x bX`` polar angle ``pi / 2`` (geometry-central's vertex tangent basis, which
    potpourri3d's tracer used). The result is the polar angle of ``e1`` in that frame: close to
    the edge's own angle (0) but, unless the fan is flat, off it, so the ray does not run along
    the edge into the neighbour (see the module docstring). 0 when a normal or the frame is
    degenerate.
    """
    o = tab.V[v]
    edges = [_sub(tab.V[a], o) for a in firsts]
    area_normal, angle_normal = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
    for k, corner in enumerate(corners):
        c = _cross(edges[k], edges[(k + 1) % len(edges)])  # the fan face (v, a_k, a_k+1), 2 x area
        size = _norm(c)
        if size == 0:
            return 0.0
        area_normal = _add(area_normal, c, 1.0)
        angle_normal = _add(angle_normal, c, corner / size)
    n_area, n_angle = _unit(area_normal), _unit(angle_normal)
    if n_area is None or n_angle is None:
        return 0.0
    frame, cum = (0.0, 0.0, 0.0), 0.0
    for edge, corner in zip(edges, corners):
        p = _add(edge, n_angle, -_dot(edge, n_angle))
        psi = cum * 2.0 * math.pi / total
        frame = _add(_add(frame, p, math.cos(psi)), _cross(n_angle, p), -math.sin(psi))
        cum += corner
    bx = _unit(frame)
    if bx is None:
        return 0.0
    by = _cross(n_angle, bx)
    e1 = _add(edges[0], n_area, -_dot(edges[0], n_area))  # the fan starts at the smallest neighbour id
    x, y = _dot(e1, bx), _dot(e1, by)
    return math.atan2(y, x) if (x or y) else 0.0


def _leave_vertex(tab: _Tables, v: int, faces: list, corners: list, phi: float, walked: float) -> Optional[_State]:
    """State leaving ``v`` at fan angle ``phi`` (unscaled radians from the fan's first edge)."""
    if phi < -1e-12:
        return None
    for k, (f, corner) in enumerate(zip(faces, corners)):
        if phi <= corner or k == len(faces) - 1:
            if phi > corner + 1e-12:
                return None
            return _vertex_state(tab, v, f, max(0.0, min(phi, corner)), walked)
        phi -= corner
    return None


def _vertex_state(tab: _Tables, v: int, f: int, beta: float, walked: float) -> Optional[_State]:
    """Face ``f = (v, a, b)`` laid out with ``v`` at the origin and ``a`` on the x axis; leave at ``beta``."""
    row = tab.F[f]
    k = row.index(v)
    a, b = row[(k + 1) % 3], row[(k + 2) % 3]
    la = _norm(_sub(tab.V[a], tab.V[v]))
    lb = _norm(_sub(tab.V[b], tab.V[v]))
    corner = _corner_angle(tab.V, v, a, b)
    if la == 0 or lb == 0 or not 0 < corner < math.pi:
        return None
    xy = [(0.0, 0.0), (la, 0.0), (lb * math.cos(corner), lb * math.sin(corner))]
    return _State(f, [v, a, b], xy, (0.0, 0.0), (math.cos(beta), math.sin(beta)), -1, walked)


def _walk(tab: _Tables, state: _State, length: float, points: list) -> None:
    """Advance ``state`` along the ray up to ``length``, appending the 3-D points to ``points``."""
    V = tab.V
    for _ in range(MAX_STEPS):
        hit = _exit(state)
        if hit is None:
            return
        side, t, s = hit
        i, j = state.corners[side], state.corners[(side + 1) % 3]
        vi, vj = V[i], V[j]
        crossing = (vi[0] + s * (vj[0] - vi[0]), vi[1] + s * (vj[1] - vi[1]), vi[2] + s * (vj[2] - vi[2]))
        if state.walked + t >= length:  # the ray ends inside this face (linear in it)
            last = points[-1]
            u = (length - state.walked) / t
            points.append(
                (
                    last[0] + u * (crossing[0] - last[0]),
                    last[1] + u * (crossing[1] - last[1]),
                    last[2] + u * (crossing[2] - last[2]),
                )
            )
            return
        if s <= VERTEX_SNAP or s >= 1.0 - VERTEX_SNAP:
            w = i if s <= VERTEX_SNAP else j
            points.append(V[w])
            state = _through_vertex(tab, state, w, state.walked + t)
        else:
            points.append(crossing)
            state = _across_edge(tab, state, side, t)
        if state is None:
            return


def _exit(state: _State) -> Optional[tuple[int, float, float]]:
    """``(side, t, s)``: the side the ray leaves through, the distance to it, the fraction along it.

    Entering through side 0 (corners 0-1), the ray leaves through side 1 (corners 1-2) when
    corner 2 lies on the same side of its line as corner 0, else through side 2 (an orientation
    test, so exactly one side is chosen); leaving corner 0, through side 1.
    """
    px, py = state.point
    ux, uy = state.direction
    xy = state.xy
    if state.entry == 0:
        (ax, ay), (cx, cy) = xy[0], xy[2]
        left_a = ux * (ay - py) - uy * (ax - px)
        left_c = ux * (cy - py) - uy * (cx - px)
        side = 1 if (left_a > 0) == (left_c > 0) else 2
    else:
        side = 1
    (ax, ay), (bx, by) = xy[side], xy[(side + 1) % 3]
    ex, ey = bx - ax, by - ay
    den = ux * ey - uy * ex
    if den != 0:
        wx, wy = ax - px, ay - py
        t = (wx * ey - wy * ex) / den
        s = (wx * uy - wy * ux) / den
        if t > 0 and -1e-6 <= s <= 1.0 + 1e-6:
            return side, t, min(1.0, max(0.0, s))
    return _exit_any(state)


def _exit_any(state: _State) -> Optional[tuple[int, float, float]]:
    """:func:`_exit` when the orientation test fails (a ray along a side): the side crossed
    ahead whose crossing lies on it, if any."""
    px, py = state.point
    ux, uy = state.direction
    best = None
    for side in (1,) if state.entry == -1 else [k for k in range(3) if k != state.entry]:
        (ax, ay), (bx, by) = state.xy[side], state.xy[(side + 1) % 3]
        ex, ey = bx - ax, by - ay
        den = ux * ey - uy * ex
        if den == 0:
            continue
        wx, wy = ax - px, ay - py
        t = (wx * ey - wy * ex) / den
        s = (wx * uy - wy * ux) / den
        key = (max(0.0, -s, s - 1.0), -t)
        if t > 0 and (best is None or key < best[0]):
            best = (key, side, t, min(1.0, max(0.0, s)))
    if best is None or best[0][0] > 1e-6:
        return None
    return best[1], best[2], best[3]


def _edge_neighbour(tab: _Tables, face: int, i: int, j: int) -> int:
    """The other face on edge (i, j) of ``face``, or -1 (boundary)."""
    row = tab.F[face]
    p = row.index(i)
    side = p if row[(p + 1) % 3] == j else (p + 2) % 3
    return tab.across[face][side]


def _across_edge(tab: _Tables, state: _State, side: int, t: float) -> Optional[_State]:
    """Unfold the face across ``side`` into the plane and continue there."""
    i, j = state.corners[side], state.corners[(side + 1) % 3]
    g = _edge_neighbour(tab, state.face, i, j)
    if g < 0:
        return None
    row = tab.F[g]
    k = row[0] + row[1] + row[2] - i - j
    if k == i or k == j or i not in row or j not in row:
        return None
    xy = state.xy
    (xi, yi), (xj, yj), (xo, yo) = xy[side], xy[(side + 1) % 3], xy[(side + 2) % 3]
    ex, ey = xj - xi, yj - yi
    L = math.hypot(ex, ey)
    V = tab.V
    vk = V[k]
    li = _norm(_sub(vk, V[i]))
    lj = _norm(_sub(vk, V[j]))
    if L == 0:
        return None
    x = (li * li - lj * lj + L * L) / (2.0 * L)
    y = math.sqrt(max(li * li - x * x, 0.0))
    if y <= 1e-12 * L:
        return None
    nx, ny = -ey / L, ex / L
    if (xo - xi) * nx + (yo - yi) * ny > 0:  # the new corner goes on the other side
        nx, ny = -nx, -ny
    xk, yk = xi + x * ex / L + y * nx, yi + x * ey / L + y * ny
    px, py = state.point
    ux, uy = state.direction
    return _State(
        g, [i, j, k], [(xi, yi), (xj, yj), (xk, yk)], (px + t * ux, py + t * uy), state.direction, 0, state.walked + t
    )


def _through_vertex(tab: _Tables, state: _State, w: int, walked: float) -> Optional[_State]:
    """Leave vertex ``w`` (reached in ``state.face``) the straightest way: half its angle sum on each side."""
    fan = _fan(tab, w)
    if fan is None or not fan[3]:  # non-manifold or boundary vertex: stop
        return None
    faces, firsts, corners, _ = fan
    if state.face not in faces:
        return None
    at = faces.index(state.face)
    c = state.corners.index(w)
    a = firsts[at]
    wx, wy = state.xy[c]
    ax, ay = state.xy[state.corners.index(a)]
    rx, ry = -state.direction[0], -state.direction[1]  # back along the ray, into state.face
    px, py = ax - wx, ay - wy
    alpha = math.atan2(abs(px * ry - py * rx), px * rx + py * ry)
    phi = sum(corners[:at]) + min(alpha, corners[at])
    total = sum(corners)
    return _leave_vertex(tab, w, faces, corners, math.fmod(phi + 0.5 * total, total), walked)
