"""Shape diameter function (Shapira, Shamir & Cohen-Or 2008), per vertex, by ray casting.

For each vertex, ``n_rays`` rays are cast inside a cone of full aperture
``cone_degrees`` (the paper: 30 rays, 30 degrees; like CGAL we read the angle as
the full opening, i.e. rays at most 15 degrees from the axis) around the inward
vertex normal (area-weighted face normals). A ray is kept only if it hits the
surface from inside, i.e. through a face whose outward normal points along the
ray (``dot(n_hit, direction) > 0``); misses and back-face hits (holes, wrongly
oriented or self-intersecting parts) are dropped. Rays farther than one
standard deviation from the median length are rejected as outliers, and the
SDF is the mean of the remaining lengths weighted by the inverse of the angle
between the ray and the cone axis (Shapira et al.).

Ray pattern: a Vogel (golden-angle) spiral, uniform in the disk of directions,
``r_i = sqrt((i + 0.5) / n)`` (so no ray lies on the axis and every weight is
finite), rotated about the axis by a per-vertex angle drawn from ``seed``. The
tangent frame of each vertex is built from the mesh itself (the direction to its
first neighbour), so the pattern moves with the mesh: translating, rotating or
scaling the mesh does not change the relative result beyond float32 ray-casting
round-off (coordinates are centred and scaled to unit size before casting).
"""

from __future__ import annotations

from typing import Literal, Optional

import numpy as np
import scipy.sparse as sp

from sirf_viewer.engine.geometry.mesh import Mesh
from sirf_viewer.engine.geometry.ops import face_normals, signed_volume, total_area, vertex_areas, vertex_normals
from sirf_viewer.engine.progress import ProgressCallback, report

Normalization = Literal["area", "mean"]


class SDFError(ValueError):
    """The shape diameter function cannot be computed for this mesh."""


def cone_directions(n_rays: int, cone_degrees: float) -> tuple[np.ndarray, np.ndarray]:
    """Ray pattern in a local frame whose z axis is the cone axis.

    Returns
    -------
    directions : (n_rays, 3) float64 unit vectors, angle to +z at most cone_degrees / 2
    angles : (n_rays,) float64 angle of each ray to the axis, radians (> 0)
    """
    half = np.radians(cone_degrees) / 2.0
    i = np.arange(n_rays, dtype=np.float64)
    radius = np.sqrt((i + 0.5) / n_rays) * np.tan(half)  # disk at unit distance along the axis
    azimuth = i * np.pi * (3.0 - np.sqrt(5.0))
    d = np.column_stack([radius * np.cos(azimuth), radius * np.sin(azimuth), np.ones(n_rays)])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d, np.arccos(np.clip(d[:, 2], -1.0, 1.0))


def _tangent_frames(vertices: np.ndarray, faces: np.ndarray, axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex tangent basis (u, v) orthogonal to ``axis``, tied to the mesh (rotation-equivariant)."""
    n = vertices.shape[0]
    first_face = np.full(n, faces.shape[0], dtype=np.int64)
    for corner in range(3):
        np.minimum.at(first_face, faces[:, corner], np.arange(faces.shape[0]))
    f = faces[first_face]  # each vertex's lowest-numbered face; the next corner is its reference neighbour
    corner = np.argmax(f == np.arange(n)[:, None], axis=1)
    neighbour = f[np.arange(n), (corner + 1) % 3]
    edge = vertices[neighbour] - vertices
    u = edge - np.einsum("ij,ij->i", edge, axis)[:, None] * axis
    length = np.linalg.norm(u, axis=1, keepdims=True)
    fallback = np.cross(axis, np.eye(3)[np.argmin(np.abs(axis), axis=1)])
    u = np.where(length > 1e-12, u / np.where(length > 0, length, 1.0), fallback)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, np.cross(axis, u)


class _RayCaster:
    """An embree scene of one mesh (float32), built once and queried in batches."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self._vertices = np.ascontiguousarray(vertices, dtype=np.float32)  # kept alive with the scene
        self._faces = np.ascontiguousarray(faces, dtype=np.int32)
        self._scene = rtcore_scene.EmbreeScene()
        TriangleMesh(self._scene, self._vertices, self._faces)

    def first_hits(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(tfar (m,) float64, primID (m,) int64, -1 for a miss) of the first hit along each ray."""
        hit = self._scene.run(
            np.ascontiguousarray(origins, dtype=np.float32),
            np.ascontiguousarray(directions, dtype=np.float32),
            output=1,
        )
        return np.asarray(hit["tfar"], dtype=np.float64), np.asarray(hit["primID"], dtype=np.int64)


def _robust_weighted_mean(lengths: np.ndarray, valid: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Per row: drop rays farther than one std from the median, then the weighted mean (NaN if none)."""
    data = np.where(valid, lengths, np.nan)
    median = np.full(data.shape[0], np.nan)
    std = np.full(data.shape[0], np.nan)
    some = valid.any(axis=1)  # rows with no valid ray stay NaN (filled later); no warning filter
    median[some] = np.nanmedian(data[some], axis=1)  # (not thread-safe) is needed this way
    std[some] = np.nanstd(data[some], axis=1)
    keep = valid & (np.abs(lengths - median[:, None]) <= std[:, None] * (1 + 1e-9) + 1e-12)
    w = np.where(keep, weights[None, :], 0.0)
    total = w.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, (w * np.where(keep, lengths, 0.0)).sum(axis=1) / total, np.nan)


def _fill_missing(values: np.ndarray, faces: np.ndarray, source: str) -> np.ndarray:
    """Replace NaNs by the mean of valid neighbours, repeatedly (diffusion over the edge graph)."""
    missing = np.isnan(values)
    if not missing.any():
        return values
    if missing.all():
        raise SDFError(
            f"{source}: no ray hit the inside of the surface at any vertex "
            "(is the mesh closed and consistently oriented?)"
        )
    n = values.size
    rows = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2], faces[:, 1], faces[:, 2], faces[:, 0]])
    cols = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0], faces[:, 0], faces[:, 1], faces[:, 2]])
    adjacency = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n))
    adjacency.data[:] = 1.0
    values = values.copy()
    while missing.any():
        known = (~missing).astype(np.float64)
        total = adjacency @ np.where(missing, 0.0, values)
        count = adjacency @ known
        fill = missing & (count > 0)
        if not fill.any():  # a component with no valid vertex: use the global median
            values[missing] = np.nanmedian(values)
            break
        values[fill] = total[fill] / count[fill]
        missing = np.isnan(values)
    return values


def shape_diameter(
    mesh: Mesh,
    n_rays: int = 30,
    cone_degrees: float = 30.0,
    seed: int = 0,
    progress: Optional[ProgressCallback] = None,
    chunk_vertices: int = 4000,
) -> np.ndarray:
    """Shape diameter function at every vertex, in mesh units.

    Parameters
    ----------
    mesh : Mesh
        A closed, consistently oriented mesh works best; if the faces are oriented
        inwards (negative enclosed volume) the normals are flipped.
    n_rays : int
        Rays per vertex (paper: 30).
    cone_degrees : float
        Full opening angle of the cone, in (0, 180) degrees (paper: 30).
    seed : int
        Seeds the per-vertex rotation of the ray pattern about the normal.
    progress : callable, optional
        Stage ``"SDF"``.
    chunk_vertices : int
        Vertices cast per batch (memory: ~100 bytes * n_rays per vertex).

    Returns
    -------
    (n_vertices,) float64
        Robust weighted mean ray length (mesh units); vertices without any valid
        ray get the mean of their neighbours (repeatedly), so the result has no NaN.
        On a sphere of radius r the value is ~ 2 r cos(angle), ~1.98 r here.

    Raises
    ------
    SDFError
        Bad parameters, or no valid ray anywhere (open or inconsistently oriented mesh).
    """
    if int(n_rays) < 1:
        raise SDFError(f"shape_diameter: n_rays must be >= 1, got {n_rays}")
    if not 0.0 < float(cone_degrees) < 180.0:
        raise SDFError(f"shape_diameter: cone_degrees must be in (0, 180), got {cone_degrees}")
    report(progress, "SDF", 0.0)
    centre = mesh.vertices.mean(axis=0)
    scale = float(np.ptp(mesh.vertices, axis=0).max()) or 1.0
    V = (mesh.vertices - centre) / scale  # unit-size copy: float32 casting is equally precise at any scale
    F = mesh.faces
    if signed_volume(V, F) < 0:
        F = F[:, ::-1]
    inward = -vertex_normals(V, F)
    u, v = _tangent_frames(V, F, inward)
    local, angles = cone_directions(int(n_rays), float(cone_degrees))
    twist = np.random.default_rng(seed).uniform(0.0, 2.0 * np.pi, mesh.n_vertices)
    hit_normals = face_normals(V, F)
    edge = np.linalg.norm(V[F[:, 1]] - V[F[:, 0]], axis=1)
    offset = 1e-4 * float(np.median(edge))
    caster = _RayCaster(V, F)
    result = np.empty(mesh.n_vertices)
    for start in range(0, mesh.n_vertices, chunk_vertices):
        idx = np.arange(start, min(mesh.n_vertices, start + chunk_vertices))
        c, s = np.cos(twist[idx])[:, None], np.sin(twist[idx])[:, None]
        eu, ev = c * u[idx] - s * v[idx], s * u[idx] + c * v[idx]  # twisted frame
        dirs = (
            local[None, :, 0, None] * eu[:, None]
            + local[None, :, 1, None] * ev[:, None]
            + local[None, :, 2, None] * inward[idx][:, None]
        )  # (m, n_rays, 3)
        origins = V[idx][:, None, :] + offset * dirs
        tfar, prim = caster.first_hits(origins.reshape(-1, 3), dirs.reshape(-1, 3))
        hit = prim >= 0
        facing = np.zeros_like(hit)
        facing[hit] = np.einsum("ij,ij->i", hit_normals[prim[hit]], dirs.reshape(-1, 3)[hit]) > 0
        lengths = (tfar + offset).reshape(len(idx), -1)
        result[idx] = _robust_weighted_mean(lengths, facing.reshape(len(idx), -1), 1.0 / angles)
        report(progress, "SDF", idx[-1] / max(1, mesh.n_vertices - 1))
    result = _fill_missing(result, F, mesh.source)
    return result * scale


def sdf_normalized(
    mesh: Mesh, sdf: Optional[np.ndarray] = None, normalization: Normalization = "area", **kwargs
) -> np.ndarray:
    """Scale-invariant SDF for the descriptor f(x).

    ``"area"`` (default): ``SDF / sqrt(total surface area)``. The surface area is
    intrinsic (unchanged by isometric deformation, i.e. by a change of pose) and
    exact, so the normalisation adds no noise and does not depend on the SDF
    itself: a pose in which rays leak (touching limbs) changes only the SDF
    values where it happens, not the normaliser of every vertex. It also keeps
    the thickness of a shape relative to its size (a fat and a thin shape of the
    same area differ), which is informative for retrieval.

    ``"mean"``: ``SDF / (area-weighted mean SDF)``, so the area-weighted mean is 1
    (the convention the paper uses for AGD); depends on every SDF value.

    Parameters
    ----------
    mesh : Mesh
    sdf : (n_vertices,) float64, optional
        Precomputed :func:`shape_diameter`; computed (with ``**kwargs``) if omitted.

    Returns
    -------
    (n_vertices,) float64, dimensionless
    """
    values = shape_diameter(mesh, **kwargs) if sdf is None else np.asarray(sdf, dtype=np.float64)
    if values.shape != (mesh.n_vertices,):
        raise SDFError(f"sdf_normalized: sdf has shape {values.shape}, expected ({mesh.n_vertices},)")
    if normalization == "area":
        return values / np.sqrt(total_area(mesh.vertices, mesh.faces))
    if normalization == "mean":
        weights = vertex_areas(mesh.vertices, mesh.faces)
        return values / float((weights * values).sum() / weights.sum())
    raise SDFError(f"sdf_normalized: unknown normalization {normalization!r} (use 'area' or 'mean')")
