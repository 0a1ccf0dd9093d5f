"""Procedural articulated figures: the bundled demo pair and in-memory training shapes.

A figure is a skeleton of *bones* (a pivot joint and a parent) dressed with tapered
capsules ("round cones"). Its rest surface is the zero level set of a smooth union
(log-sum-exp) of the capsules' signed distances, triangulated by marching tetrahedra,
remeshed isotropically (pymeshlab) and projected back onto the implicit surface.
Poses are made by linear-blend skinning of that one rest mesh, so every pose of a
figure has the same connectivity and the vertex correspondence is the identity.

The demo pair (``sirf_viewer/assets/demo_a.off``, ``demo_b.off``, ``demo_map.txt``)
is a quadruped in two poses; shape B's vertices are stored in a seeded shuffled
order and the map file gives, for each vertex of A, its vertex in B.
Regenerate it with ``python tools/make_demo_pair.py``.

Units: the figures are about 2 units long (a quadruped from nose to tail tip).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg  # noqa: F401  (sp.linalg)
from scipy.sparse.csgraph import connected_components

from sirf_viewer.engine.geometry.ops import signed_volume, total_area
from sirf_viewer.engine.progress import ProgressCallback, report

DEMO_SEED = 20261214
DEMO_FILES = ("demo_a.off", "demo_b.off", "demo_map.txt")
DEMO_TARGET_VERTICES = 5000
_BLEND = 0.02  # log-sum-exp blending length of the smooth union, mesh units
_COORD_DECIMALS = 5  # OFF coordinates are written with this many decimals


class DemoError(ValueError):
    """The demo assets cannot be found, or a figure cannot be made; the message says why."""


# ------------------------------------------------------------------ skeletons


@dataclass(frozen=True)
class Figure:
    """A skeleton dressed with tapered capsules.

    Attributes
    ----------
    bone_names : tuple of str
        One name per bone.
    parents : (n_bones,) int64
        Parent bone of each bone, -1 for the root; parents come before children.
    joints : (n_bones, 3) float64
        Pivot of each bone (where it turns relative to its parent), rest pose.
    starts, ends : (n_capsules, 3) float64
        Axis end points of each capsule, rest pose.
    radii : (n_capsules, 2) float64
        Radius at the start and at the end of each capsule.
    capsule_bone : (n_capsules,) int64
        Bone that carries each capsule.
    """

    bone_names: tuple[str, ...]
    parents: np.ndarray
    joints: np.ndarray
    starts: np.ndarray
    ends: np.ndarray
    radii: np.ndarray
    capsule_bone: np.ndarray

    def bone(self, name: str) -> int:
        """Index of the bone called ``name``; a :class:`DemoError` if there is none."""
        try:
            return self.bone_names.index(name)
        except ValueError:
            raise DemoError(f"figure has no bone '{name}' (bones: {', '.join(self.bone_names)})") from None


class _Builder:
    """Collects bones and capsules; ``chain`` adds one bone per segment of a polyline."""

    def __init__(self) -> None:
        self.names: list[str] = []
        self.parents: list[int] = []
        self.joints: list[np.ndarray] = []
        self.capsules: list[tuple[np.ndarray, np.ndarray, float, float, int]] = []

    def add_bone(self, name: str, parent: str | None, joint: Sequence[float]) -> int:
        self.names.append(name)
        self.parents.append(-1 if parent is None else self.names.index(parent))
        self.joints.append(np.asarray(joint, dtype=np.float64))
        return len(self.names) - 1

    def capsule(self, bone: str, a: Sequence[float], b: Sequence[float], ra: float, rb: float) -> None:
        self.capsules.append((np.asarray(a, float), np.asarray(b, float), float(ra), float(rb), self.names.index(bone)))

    def chain(self, name: str, parent: str | None, points: Sequence[Sequence[float]], radii: Sequence[float]) -> None:
        """Bones ``name0, name1, ...``: segment k pivots at ``points[k]`` on the previous one."""
        for k in range(len(points) - 1):
            bone = f"{name}{k}"
            self.add_bone(bone, parent if k == 0 else f"{name}{k - 1}", points[k])
            self.capsule(bone, points[k], points[k + 1], radii[k], radii[k + 1])

    def mirrored_chain(self, name: str, parent: str, points: Sequence[Sequence[float]], radii: Sequence[float]) -> None:
        """Left (``+z``) and right (``-z``) copies of a chain given for the left side."""
        pts = np.asarray(points, dtype=np.float64)
        self.chain(f"{name}_l", parent, pts, radii)
        self.chain(f"{name}_r", parent, pts * [1.0, 1.0, -1.0], radii)

    def build(self) -> Figure:
        caps = self.capsules
        return Figure(
            tuple(self.names),
            np.array(self.parents, dtype=np.int64),
            np.array(self.joints),
            np.array([c[0] for c in caps]),
            np.array([c[1] for c in caps]),
            np.array([[c[2], c[3]] for c in caps]),
            np.array([c[4] for c in caps], dtype=np.int64),
        )


def quadruped(
    body_length: float = 1.0,
    leg_length: float = 0.55,
    neck_length: float = 0.32,
    tail_length: float = 0.6,
    girth: float = 0.17,
    limb_radius: float = 0.07,
    head_size: float = 0.11,
) -> Figure:
    """A four-legged animal (x forward, y up, z to its left), standing on y = 0.

    Parameters are lengths in mesh units; the defaults give a dog/cat-like figure.
    """
    b = _Builder()
    half = body_length / 2.0
    top = leg_length + girth * 0.6
    b.chain(
        "spine", None, [(-half, top, 0), (0, top + 0.01, 0), (half, top + 0.03, 0)], [girth, girth * 0.92, girth * 1.05]
    )
    hip = (-half * 0.9, top - girth * 0.35, 0.0)
    shoulder = (half * 0.85, top - girth * 0.3, 0.0)
    neck_end = (half + neck_length * 0.7, top + neck_length * 0.75, 0.0)
    b.chain("neck", "spine1", [(half * 0.95, top + 0.05, 0), neck_end], [girth * 0.62, head_size * 0.72])
    head = np.array(neck_end) + (0.02, 0.03, 0.0)
    snout = head + (head_size * 1.9, -head_size * 0.55, 0.0)
    b.add_bone("head", "neck0", neck_end)
    b.capsule("head", head, head, head_size, head_size)
    b.capsule("head", head, snout, head_size * 0.9, head_size * 0.45)
    for side in (1.0, -1.0):
        ear_a = head + (-head_size * 0.2, head_size * 0.7, side * head_size * 0.45)
        ear_b = ear_a + (-head_size * 0.25, head_size * 0.85, side * head_size * 0.3)
        b.capsule("head", ear_a, ear_b, head_size * 0.36, head_size * 0.22)
    z = girth * 0.68
    knee_y, ankle_y = leg_length * 0.55, leg_length * 0.2
    b.mirrored_chain(
        "front",
        "spine1",
        [
            (shoulder[0], shoulder[1], z),
            (shoulder[0] + 0.03, knee_y, z),
            (shoulder[0] + 0.01, ankle_y, z),
            (shoulder[0] + 0.08, limb_radius * 0.7, z),
        ],
        [limb_radius * 1.25, limb_radius * 0.85, limb_radius * 0.7, limb_radius * 0.7],
    )
    b.mirrored_chain(
        "hind",
        "spine0",
        [
            (hip[0], hip[1], z),
            (hip[0] + 0.08, knee_y, z),
            (hip[0] - 0.06, ankle_y, z),
            (hip[0] + 0.02, limb_radius * 0.7, z),
        ],
        [limb_radius * 1.45, limb_radius * 0.9, limb_radius * 0.7, limb_radius * 0.7],
    )
    t0 = np.array((-half - girth * 0.55, top + 0.03, 0.0))
    seg = tail_length / 3.0
    tail_pts = [t0, t0 + (-seg, -0.05, 0), t0 + (-2 * seg, -0.12, 0), t0 + (-3 * seg, -0.16, 0)]
    b.chain("tail", "spine0", tail_pts, [limb_radius * 0.75, limb_radius * 0.6, limb_radius * 0.5, limb_radius * 0.45])
    return b.build()


def humanoid(
    height: float = 1.8,
    shoulder_width: float = 0.2,
    limb_radius: float = 0.055,
    girth: float = 0.13,
    arm_spread: float = 0.45,
) -> Figure:
    """A two-legged figure (y up, facing +x), arms spread by ``arm_spread`` radians from the body."""
    s = height / 1.8
    b = _Builder()
    pelvis, chest, neck_top = (0, 0.95 * s, 0), (0, 1.3 * s, 0), (0, 1.5 * s, 0)
    b.chain("spine", None, [pelvis, (0, 1.12 * s, 0), chest], [girth * 1.05, girth * 0.95, girth * 1.1])
    b.chain("neck", "spine1", [chest, neck_top], [girth * 0.55, girth * 0.42])
    b.add_bone("head", "neck0", neck_top)
    b.capsule("head", (0.01 * s, 1.62 * s, 0), (0.03 * s, 1.68 * s, 0), 0.1 * s, 0.095 * s)
    b.capsule("head", (0.04 * s, 1.6 * s, 0), (0.09 * s, 1.58 * s, 0), 0.035 * s, 0.03 * s)  # nose
    sx, sy = shoulder_width * s, 1.38 * s
    arm = 0.3 * s
    down = np.array([0.0, -np.cos(arm_spread), np.sin(arm_spread)])
    base = np.array([0.0, sy, sx])
    b.mirrored_chain(
        "arm",
        "spine1",
        [base - (0, 0, 0.06 * s), base + arm * down, base + 2 * arm * down, base + 2.3 * arm * down],
        [limb_radius * 1.2, limb_radius * 0.95, limb_radius * 0.75, limb_radius * 0.8],
    )
    hip = np.array([0.0, 0.9 * s, 0.1 * s])
    splay = 0.035 * s  # legs part downwards, so the thighs cannot close a loop below the crotch
    b.mirrored_chain(
        "leg",
        "spine0",
        [
            hip,
            hip + (0, -0.42 * s, splay),
            hip + (-0.02 * s, -0.82 * s, 1.3 * splay),
            hip + (0.15 * s, -0.85 * s, 1.4 * splay),
        ],
        [limb_radius * 1.75, limb_radius * 1.2, limb_radius * 0.9, limb_radius * 0.8],
    )
    return b.build()


# ----------------------------------------------------------- implicit surface


def _capsule_distances(points: np.ndarray, fig: Figure) -> np.ndarray:
    """(n_points, n_capsules) float64 approximate signed distance to each tapered capsule."""
    out = np.empty((points.shape[0], fig.starts.shape[0]))
    for c, (a, b, (ra, rb)) in enumerate(zip(fig.starts, fig.ends, fig.radii)):
        axis = b - a
        length2 = float(axis @ axis)
        if length2 == 0.0:
            t = np.zeros(points.shape[0])
        else:
            t = np.clip((points - a) @ axis / length2, 0.0, 1.0)
        closest = a + t[:, None] * axis
        out[:, c] = np.linalg.norm(points - closest, axis=1) - (ra + t * (rb - ra))
    return out


def _field(points: np.ndarray, fig: Figure, blend: float = _BLEND) -> np.ndarray:
    """(n_points,) float64 smooth union (log-sum-exp) of the capsule distances; < 0 inside.

    A capsule is skipped for points outside its bounding box grown by ``cutoff = 20 * blend``:
    there its distance is at least ``cutoff`` and is replaced by ``cutoff``, which changes the
    field by less than ``exp(-20)`` near the surface and keeps it positive far from it.
    """
    cutoff = 20.0 * blend
    total = np.zeros(points.shape[0])
    low = np.full(points.shape[0], cutoff)
    parts = []
    for c in range(fig.starts.shape[0]):
        lo = np.minimum(fig.starts[c], fig.ends[c]) - fig.radii[c].max() - cutoff
        hi = np.maximum(fig.starts[c], fig.ends[c]) + fig.radii[c].max() + cutoff
        near = np.flatnonzero(((points >= lo) & (points <= hi)).all(axis=1))
        d = _capsule_distances(points[near], _one_capsule(fig, c))[:, 0]
        low[near] = np.minimum(low[near], d)
        parts.append((near, d))
    n_far = np.full(points.shape[0], float(len(parts)))
    for near, d in parts:
        total[near] += np.exp(-(d - low[near]) / blend)
        n_far[near] -= 1.0
    total += n_far * np.exp(-(cutoff - low) / blend)
    return low - blend * np.log(total)


def _one_capsule(fig: Figure, c: int) -> Figure:
    return Figure(
        fig.bone_names,
        fig.parents,
        fig.joints,
        fig.starts[c : c + 1],
        fig.ends[c : c + 1],
        fig.radii[c : c + 1],
        fig.capsule_bone[c : c + 1],
    )


# Freudenthal (Kuhn) split of a cube into 6 tetrahedra along its main diagonal; corners as (dx, dy, dz).
_TETS = [
    (
        (0, 0, 0),
        tuple(np.eye(3, dtype=int)[p[0]]),
        tuple(np.eye(3, dtype=int)[p[0]] + np.eye(3, dtype=int)[p[1]]),
        (1, 1, 1),
    )
    for p in [(0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)]
]


def marching_tetrahedra(values: np.ndarray, origin: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate the zero level set of a sampled field (negative inside).

    Parameters
    ----------
    values : (nx, ny, nz) float64
        Field samples at ``origin + spacing * (i, j, k)``; must be positive on the grid's border.
    origin : (3,) float64
    spacing : float
        Grid step, mesh units.

    Returns
    -------
    vertices : (n, 3) float64
    faces : (m, 3) int64
        Closed, manifold triangles with normals pointing towards positive values.
    """
    f = np.where(values == 0.0, 1e-12, values)  # no sample exactly on the surface
    nx, ny, nz = f.shape
    border = np.concatenate([f[[0, -1]].ravel(), f[:, [0, -1]].ravel(), f[:, :, [0, -1]].ravel()])
    if (border < 0).any():
        raise DemoError("marching_tetrahedra: the field is negative on the grid border (surface not enclosed)")
    flat = f.reshape(-1)
    idx = np.arange(nx * ny * nz).reshape(nx, ny, nz)[:-1, :-1, :-1]
    cube_min = np.full(idx.shape, np.inf)
    cube_max = np.full(idx.shape, -np.inf)
    for d in np.ndindex(2, 2, 2):
        block = f[d[0] : nx - 1 + d[0], d[1] : ny - 1 + d[1], d[2] : nz - 1 + d[2]]
        cube_min, cube_max = np.minimum(cube_min, block), np.maximum(cube_max, block)
    base = idx[(cube_min < 0) & (cube_max > 0)]
    corners = np.concatenate([np.stack([base + (c[0] * ny + c[1]) * nz + c[2] for c in tet], axis=1) for tet in _TETS])
    tris = _tet_triangles(corners, flat[corners] < 0)
    lo, hi = np.minimum(tris[..., 0], tris[..., 1]), np.maximum(tris[..., 0], tris[..., 1])
    keys, inverse = np.unique(lo * flat.size + hi, return_inverse=True)
    p, q = keys // flat.size, keys % flat.size
    t = np.clip(flat[p] / (flat[p] - flat[q]), 0.01, 0.99)

    def grid(ids: np.ndarray) -> np.ndarray:
        return origin + spacing * np.stack([ids // (ny * nz), (ids // nz) % ny, ids % nz], axis=1)

    P, Q = grid(p), grid(q)
    V = P + t[:, None] * (Q - P)
    F = inverse.reshape(-1, 3).astype(np.int64)
    # orient: the normal must point from the inside corner of each edge to its outside corner
    normal = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    inside_first = flat[tris[:, 0, 0]] < 0
    outward = np.where(inside_first[:, None], 1.0, -1.0) * (grid(tris[:, 0, 1]) - grid(tris[:, 0, 0]))
    flip = (normal * outward).sum(axis=1) < 0
    F[flip] = F[flip][:, ::-1]
    return V, F


def _tet_triangles(corners: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """(m, 3, 2) int64 grid-edge end points of each triangle cut from the tetrahedra (unoriented)."""
    count = inside.sum(axis=1)
    rows = np.arange(corners.shape[0])
    out = []
    single = (count == 1) | (count == 3)
    if single.any():
        sel = np.flatnonzero(single)
        lone_is_inside = (count[sel] == 1)[:, None]
        order = np.argsort(np.where(lone_is_inside, ~inside[sel], inside[sel]), axis=1, kind="stable")
        c = corners[sel[:, None], order]
        out.append(np.stack([np.stack([c[:, 0], c[:, k]], axis=1) for k in (1, 2, 3)], axis=1))
    pair = count == 2
    if pair.any():
        sel = rows[pair]
        order = np.argsort(~inside[sel], axis=1, kind="stable")
        c = corners[sel[:, None], order]  # two inside corners, then two outside
        a, b_, cc, d = c[:, 0], c[:, 1], c[:, 2], c[:, 3]
        ac, ad, bd, bc = (np.stack(e, axis=1) for e in ((a, cc), (a, d), (b_, d), (b_, cc)))
        out.append(np.stack([ac, ad, bd], axis=1))
        out.append(np.stack([ac, bd, bc], axis=1))
    return np.concatenate(out)


def _project_to_surface(points: np.ndarray, fig: Figure, steps: int = 4) -> np.ndarray:
    """Move points onto the zero level set by Newton steps along the field gradient."""
    eps = 1e-5
    P = points.copy()
    for _ in range(steps):
        value = _field(P, fig)
        grad = np.stack([(_field(P + eps * e, fig) - value) / eps for e in np.eye(3)], axis=1)
        P -= (value / np.maximum((grad * grad).sum(axis=1), 1e-12))[:, None] * grad
    return P


def rest_mesh(
    fig: Figure,
    target_vertices: int = DEMO_TARGET_VERTICES,
    grid_step: float | None = None,
    progress: Optional[ProgressCallback] = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Closed, manifold, outward-oriented rest-pose mesh of a figure.

    Parameters
    ----------
    fig : Figure
    target_vertices : int
        Wanted vertex count; the result is usually within 8% of it (up to three remeshings).
    grid_step : float, optional
        Marching-tetrahedra grid step, mesh units (default: the thinnest radius / 1.5, so
        every capsule holds grid samples; the result is projected onto the exact surface).
    progress : callable, optional

    Returns
    -------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    """
    import pymeshlab

    absolute = getattr(pymeshlab, "PureValue", None) or pymeshlab.AbsoluteValue
    step = grid_step or float(fig.radii.min()) / 1.5
    low = np.minimum(fig.starts - fig.radii[:, :1], fig.ends - fig.radii[:, 1:]).min(axis=0) - 3 * step
    high = np.maximum(fig.starts + fig.radii[:, :1], fig.ends + fig.radii[:, 1:]).max(axis=0) + 3 * step
    axes = [np.arange(lo, hi + step, step) for lo, hi in zip(low, high)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    report(progress, "figure surface", 0.1)
    values = _field(grid.reshape(-1, 3), fig).reshape(grid.shape[:3])
    V, F = marching_tetrahedra(values, low, step)
    report(progress, "figure surface", 0.4)
    area = total_area(V, F)
    length = np.sqrt(2.0 * area / (np.sqrt(3.0) * target_vertices))
    if F.shape[0] > 4 * 2 * target_vertices:  # coarsen first: remeshing a fine mesh is slow
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(V, F))
        ms.meshing_decimation_quadric_edge_collapse(
            targetfacenum=4 * 2 * target_vertices, preservetopology=True, preservenormal=True
        )
        V, F = ms.current_mesh().vertex_matrix(), ms.current_mesh().face_matrix()
    best: tuple[np.ndarray, np.ndarray] | None = None
    problem = ""
    for attempt in range(4):
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(V, F))
        ms.meshing_isotropic_explicit_remeshing(iterations=12, targetlen=absolute(length), featuredeg=180.0)
        mesh = ms.current_mesh()
        RV, RF = mesh.vertex_matrix().astype(np.float64), mesh.face_matrix().astype(np.int64)
        report(progress, "figure surface", 0.5 + 0.12 * attempt)
        try:
            check_closed_manifold(RV, RF, "remeshed figure")
        except DemoError as exc:  # rare: retry with a slightly different edge length
            problem = str(exc)
            length *= 1.03
            continue
        best = (RV, RF)
        if abs(RV.shape[0] - target_vertices) <= 0.08 * target_vertices:
            break
        length *= np.sqrt(RV.shape[0] / target_vertices)
    if best is None:
        raise DemoError(f"could not remesh the figure into a closed manifold ({problem})")
    RV, RF = _project_to_surface(best[0], fig), best[1]
    check_closed_manifold(RV, RF, "generated figure")
    report(progress, "figure surface", 1.0)
    return RV, RF


def check_closed_manifold(V: np.ndarray, F: np.ndarray, name: str) -> None:
    """Raise :class:`DemoError` unless (V, F) is one closed, manifold, genus-0, outward surface."""
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    _, counts = np.unique(E, axis=0, return_counts=True)
    if (counts != 2).any():
        raise DemoError(f"{name}: {(counts != 2).sum()} edge(s) not shared by exactly two faces")
    directed = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    if np.unique(directed, axis=0).shape[0] != directed.shape[0]:
        raise DemoError(f"{name}: faces are not consistently oriented")
    rows = np.repeat(np.arange(F.shape[0]), 3)
    adjacency = sp.csr_matrix((np.ones(rows.size), (F.reshape(-1), rows)), shape=(V.shape[0], F.shape[0]))
    n_comp, _ = connected_components(adjacency @ adjacency.T, directed=False)
    euler = V.shape[0] - counts.size + F.shape[0]
    if n_comp != 1 or euler != 2:
        raise DemoError(f"{name}: {n_comp} component(s), Euler characteristic {euler} (want 1 and 2)")
    if signed_volume(V, F) <= 0:
        raise DemoError(f"{name}: faces point inwards (negative signed volume)")


def count_self_intersections(V: np.ndarray, F: np.ndarray) -> int:
    """Number of faces that cross another face of the same mesh (pymeshlab)."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(np.ascontiguousarray(V, dtype=np.float64), np.ascontiguousarray(F, dtype=np.int32)))
    ms.compute_selection_by_self_intersections_per_face()
    return int(ms.current_mesh().selected_face_number())


# -------------------------------------------------------------------- skinning


def skinning_weights(V: np.ndarray, F: np.ndarray, fig: Figure, width: float = 0.1) -> np.ndarray:
    """(n_vertices, n_bones) float64 smooth skinning weights, rows summing to 1.

    Each vertex starts fully on the bone of its nearest capsule; the weights are then
    diffused over the surface (one implicit heat step, cotangent Laplacian) so that each
    joint blends over about ``width`` mesh units. Diffusing on the surface, not in space,
    keeps a limb from pulling at the skin of a neighbouring limb.
    """
    import robust_laplacian

    nearest = fig.capsule_bone[_capsule_distances(V, fig).argmin(axis=1)]
    W0 = np.zeros((V.shape[0], len(fig.bone_names)))
    W0[np.arange(V.shape[0]), nearest] = 1.0
    L, M = robust_laplacian.mesh_laplacian(np.ascontiguousarray(V), np.ascontiguousarray(F))
    W = sp.linalg.splu((M + width * width * L).tocsc()).solve(M @ W0)
    W = np.clip(W, 0.0, None)
    return W / W.sum(axis=1, keepdims=True)


def skin_pivots(V: np.ndarray, weights: np.ndarray, fig: Figure) -> np.ndarray:
    """(n_bones, 3) float64 pivot of each bone: the centre of its blend band with its parent.

    A child bone turns about the middle of the skin region where its weight hands over
    to its parent's, not about a joint buried inside the parent: turning about a far
    pivot would stretch the blend band. Bones with no such band keep ``fig.joints``.
    """
    pivots = fig.joints.copy()
    for b, p in enumerate(fig.parents):
        if p < 0:
            continue
        pair = weights[:, b] + weights[:, p]
        share = weights[:, b] / np.maximum(pair, 1e-12)
        band = (pair > 0.5) & (share > 0.25) & (share < 0.75)
        if band.sum() >= 3:
            pivots[b] = V[band].mean(axis=0)
    return pivots


def _rotation(rotvec: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(rotvec))
    if angle == 0.0:
        return np.eye(3)
    k = rotvec / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def bone_transforms(fig: Figure, pose: dict[str, Sequence[float]], pivots: np.ndarray | None = None) -> np.ndarray:
    """(n_bones, 4, 4) float64 rest-to-posed transforms (forward kinematics).

    ``pose`` maps bone names to rotation vectors (axis times angle in radians, in the
    rest frame) applied about the bone's pivot (``pivots`` (n_bones, 3), default
    ``fig.joints``); bones not named keep their parent's motion.
    """
    n = len(fig.bone_names)
    centre = fig.joints if pivots is None else np.asarray(pivots, dtype=np.float64)
    local = np.repeat(np.eye(4)[None], n, axis=0)
    for name, rotvec in pose.items():
        b = fig.bone(name)
        R = _rotation(np.asarray(rotvec, dtype=np.float64))
        local[b, :3, :3] = R
        local[b, :3, 3] = centre[b] - R @ centre[b]
    world = np.empty_like(local)
    for b in range(n):
        world[b] = local[b] if fig.parents[b] < 0 else world[fig.parents[b]] @ local[b]
    return world


def pose_vertices(V: np.ndarray, weights: np.ndarray, transforms: np.ndarray) -> np.ndarray:
    """(n_vertices, 3) float64 linear-blend skinning of rest vertices ``V``."""
    blended = np.einsum("vb,bij->vij", weights, transforms)
    return np.einsum("vij,vj->vi", blended[:, :3, :3], V) + blended[:, :3, 3]


# ------------------------------------------------------------------ demo pair

DEMO_POSE_A = {
    "neck0": (0, 0, -0.2),
    "head": (0, 0, -0.15),
    "tail0": (0, 0, -0.35),
    "tail1": (0, 0, -0.2),
    "front_l0": (0, 0, 0.15),
    "front_r0": (0, 0, -0.1),
    "hind_l0": (0, 0, 0.1),
    "hind_r0": (0, 0, -0.15),
}
DEMO_POSE_B = {
    "neck0": (0, 0.35, 0.15),
    "head": (0.1, 0.6, -0.3),
    "front_l0": (0, 0, 0.8),
    "front_l1": (0, 0, -1.4),
    "front_l2": (0, 0, 0.6),
    "hind_r0": (0, 0, -0.5),
    "hind_r1": (0, 0, 0.4),
    "hind_l0": (0, 0, 0.2),
    "tail0": (0, 0.35, -0.6),
    "tail1": (0, 0.3, -0.5),
    "tail2": (0, 0.2, -0.45),
}


@dataclass(frozen=True, eq=False)
class DemoPair:
    """Two poses of one figure; ``map_a_to_b[i]`` is the vertex of B matching vertex i of A.

    Attributes
    ----------
    vertices_a, vertices_b : (n, 3) float64
    faces_a, faces_b : (m, 3) int64
    map_a_to_b : (n,) int64
    """

    vertices_a: np.ndarray
    faces_a: np.ndarray
    vertices_b: np.ndarray
    faces_b: np.ndarray
    map_a_to_b: np.ndarray


def make_demo_pair(seed: int = DEMO_SEED, progress: Optional[ProgressCallback] = None) -> DemoPair:
    """The bundled demo pair: a quadruped in poses A and B, B's vertices shuffled by ``seed``."""
    fig = quadruped()
    V, F = rest_mesh(fig, DEMO_TARGET_VERTICES, progress=progress)
    w = skinning_weights(V, F, fig)
    pivots = skin_pivots(V, w, fig)
    A = pose_vertices(V, w, bone_transforms(fig, DEMO_POSE_A, pivots))
    B = pose_vertices(V, w, bone_transforms(fig, DEMO_POSE_B, pivots))
    A, B = np.round(A, _COORD_DECIMALS), np.round(B, _COORD_DECIMALS)
    for name, P in (("pose A", A), ("pose B", B)):
        check_closed_manifold(P, F, f"demo {name}")
        if count_self_intersections(P, F):
            raise DemoError(f"demo {name}: the posed surface intersects itself; soften DEMO_POSE_*")
    order = np.random.default_rng(seed).permutation(V.shape[0])  # B's vertex j is rest vertex order[j]
    a_to_b = np.argsort(order).astype(np.int64)
    return DemoPair(A, F.copy(), B[order], a_to_b[F], a_to_b)


def write_off(path: str | os.PathLike, V: np.ndarray, F: np.ndarray) -> None:
    """Write an ASCII OFF file with ``_COORD_DECIMALS`` decimals (atomically)."""
    fmt = f"%.{_COORD_DECIMALS}f"
    lines = ["OFF", f"{V.shape[0]} {F.shape[0]} 0"]
    V = np.round(V, _COORD_DECIMALS) + 0.0  # + 0.0 turns -0.0 into 0.0
    lines += [" ".join(fmt % c for c in row) for row in V]
    lines += [f"3 {a} {b} {c}" for a, b, c in F]
    _write_text(path, "\n".join(lines) + "\n")


def _write_text(path: str | os.PathLike, text: str) -> None:
    tmp = f"{os.fspath(path)}.tmp"
    with open(tmp, "w", encoding="ascii", newline="\n") as handle:
        handle.write(text)
    os.replace(tmp, path)


def write_demo_pair(
    folder: str | os.PathLike, seed: int = DEMO_SEED, progress: Optional[ProgressCallback] = None
) -> tuple[Path, Path, Path]:
    """Make the demo pair and write ``demo_a.off``, ``demo_b.off``, ``demo_map.txt`` into ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    pair = make_demo_pair(seed, progress)
    paths = tuple(folder / name for name in DEMO_FILES)
    write_off(paths[0], pair.vertices_a, pair.faces_a)
    write_off(paths[1], pair.vertices_b, pair.faces_b)
    _write_text(paths[2], "".join(f"{a} {b}\n" for a, b in enumerate(pair.map_a_to_b)))
    return paths  # type: ignore[return-value]


def read_map(path: str | os.PathLike) -> np.ndarray:
    """(n,) int64 from a map file of ``a b`` lines (0-based): entry a is b, -1 where a is absent."""
    pairs = np.loadtxt(path, dtype=np.int64, comments="#", ndmin=2)
    if pairs.shape[1] != 2 or (pairs < 0).any():
        raise DemoError(f"{path}: expected lines of two non-negative vertex ids 'a b'")
    out = np.full(int(pairs[:, 0].max()) + 1, -1, dtype=np.int64)
    out[pairs[:, 0]] = pairs[:, 1]
    return out


def _candidate_folders() -> list[Path]:
    from sirf_viewer.engine.data.package_files import assets_dir

    folders = []
    if os.environ.get("SIRF_DEMO_DIR"):
        folders.append(Path(os.environ["SIRF_DEMO_DIR"]))
    folders.append(assets_dir())  # shipped inside the package
    return folders


def demo_paths(generate_if_missing: bool = True) -> tuple[Path, Path, Path]:
    """Paths of the demo pair: ``(demo_a.off, demo_b.off, demo_map.txt)``.

    Looks in ``$SIRF_DEMO_DIR``, then ``sirf_viewer/assets/`` (package data). If none holds all three files and
    ``generate_if_missing`` is true, the pair is made (a few seconds) into the user cache
    folder (``$XDG_CACHE_HOME/sirf-viewer/demo``, default ``~/.cache/...``) and those paths returned.

    Raises
    ------
    DemoError
        No folder holds the files and generation was not allowed.
    """
    folders = _candidate_folders()
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "sirf-viewer" / "demo"
    for folder in folders + [cache]:
        paths = tuple(folder / name for name in DEMO_FILES)
        if all(p.is_file() for p in paths):
            return paths  # type: ignore[return-value]
    if not generate_if_missing:
        raise DemoError("demo assets not found in " + ", ".join(str(f) for f in folders + [cache]))
    return write_demo_pair(cache)


# ------------------------------------------------------------- training shapes


def _random_figure(rng: np.random.Generator, kind: str) -> Figure:
    u = lambda lo, hi: float(rng.uniform(lo, hi))
    if kind == "humanoid":
        return humanoid(
            height=u(1.6, 1.9),
            shoulder_width=u(0.18, 0.23),
            limb_radius=u(0.05, 0.06),
            girth=u(0.12, 0.15),
            arm_spread=u(0.35, 0.6),
        )
    return quadruped(
        body_length=u(0.8, 1.3),
        leg_length=u(0.4, 0.8),
        neck_length=u(0.2, 0.45),
        tail_length=u(0.3, 0.8),
        girth=u(0.14, 0.2),
        limb_radius=u(0.06, 0.08),
        head_size=u(0.09, 0.13),
    )


def _random_pose(rng: np.random.Generator, fig: Figure, max_angle: float = 0.5) -> dict[str, np.ndarray]:
    """Random joint rotations, mostly about the lateral (z) axis, up to ``max_angle`` radians."""
    pose = {}
    for name in fig.bone_names:
        if name.startswith("spine0"):
            continue
        limit = max_angle * (0.3 if name.startswith("spine") else 1.0)
        pose[name] = rng.uniform(-limit, limit) * np.array([0.15, 0.3, 1.0]) * rng.uniform(0.5, 1.0, 3)
    return pose


def make_training_shapes(
    n_shapes: int = 6, seed: int = 0, target_vertices: int = 4000, progress: Optional[ProgressCallback] = None
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Random articulated figures (quadrupeds and humanoids) in random poses, made in memory.

    Shapes 1, 4, 7, ... are humanoids, the others quadrupeds; a pose whose limbs pass
    through each other is redrawn gentler (after 4 tries the rest pose is used), and a
    figure whose surface is not a genus-0 manifold is drawn again (up to 3 times). Each is closed, manifold, genus 0 and outward
    oriented, with about ``target_vertices`` vertices; none is the demo figure.

    Returns
    -------
    list of (vertices (n, 3) float64, faces (m, 3) int64)
    """
    if n_shapes < 0:
        raise DemoError(f"n_shapes must be >= 0, got {n_shapes}")
    rng = np.random.default_rng(seed)
    shapes = []
    for k in range(n_shapes):
        report(progress, "training shapes", k / max(n_shapes, 1))
        for redraw in range(3):  # an unlucky draw may close a loop (genus > 0): draw again
            fig = _random_figure(rng, "humanoid" if k % 3 == 1 else "quadruped")
            try:
                V, F = rest_mesh(fig, target_vertices)
                break
            except DemoError:
                if redraw == 2:
                    raise
        w = skinning_weights(V, F, fig)
        pivots = skin_pivots(V, w, fig)
        for attempt in range(4):  # redraw a gentler pose if limbs pass through each other
            pose = _random_pose(rng, fig, max_angle=0.5 * 0.7**attempt)
            posed = pose_vertices(V, w, bone_transforms(fig, pose, pivots))
            if count_self_intersections(posed, F) == 0:
                break
        else:
            posed = V
        shapes.append((posed, F))
    report(progress, "training shapes", 1.0)
    return shapes
