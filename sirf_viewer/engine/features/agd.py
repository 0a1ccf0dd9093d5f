"""Average geodesic distance (Hilaga et al. 2001) with the SI-RF paper's normalisation.

Definition (paper section 2.2): ``AGD(x) = mean_y g(x, y) / mean_{x,y} g(x, y)``,
the mean geodesic distance from x to all vertices divided by the mean over all
pairs of vertices, so that **the mean of AGD over vertices is exactly 1**
(``weighting="vertex"``, the paper's literal definition). With
``weighting="area"`` every mean is an integral over the surface instead
(vertex areas as weights; the area-weighted mean of AGD is then exactly 1),
which does not depend on how uniformly the mesh is sampled.

Estimation: the exact value needs one geodesic field per vertex. Here it is
estimated from ``n_sources`` farthest-point samples (geodesic FPS with the same
solver, so the sampling costs no extra field): ``mean_y g(x, y)`` is replaced by
``sum_s w_s g(x, s) / sum_s w_s`` where ``w_s`` is the weight (vertex count or
area) of the geodesic Voronoi cell of source ``s``, and the result is normalised
exactly as above, so the mean-1 property holds exactly for the estimate too.

The accuracy of the estimate against the exact value is in docs/method.md, "AGD".
"""

from __future__ import annotations

from typing import Literal, Optional

import numpy as np

from sirf_viewer.engine.geometry.geodesic import GeodesicSolver, Method
from sirf_viewer.engine.geometry.mesh import Mesh
from sirf_viewer.engine.geometry.ops import vertex_areas
from sirf_viewer.engine.progress import ProgressCallback, report

Weighting = Literal["vertex", "area"]


class AGDError(ValueError):
    """Bad parameters for the average geodesic distance."""


def _vertex_weights(mesh: Mesh, weighting: Weighting) -> np.ndarray:
    if weighting == "vertex":
        return np.ones(mesh.n_vertices)
    if weighting == "area":
        return vertex_areas(mesh.vertices, mesh.faces)
    raise AGDError(f"average_geodesic_distance: unknown weighting {weighting!r} (use 'vertex' or 'area')")


def geodesic_fps_fields(
    solver: GeodesicSolver,
    n_sources: int,
    seed: int = 0,
    method: Method = "fmm",
    sources: Optional[np.ndarray] = None,
    progress: Optional[ProgressCallback] = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Distance fields of farthest-point-sampled sources.

    The first source is drawn from ``seed``; each next one is the vertex farthest
    (geodesically) from those chosen so far. If ``sources`` is given, those are
    used instead.

    Returns
    -------
    sources : (n_sources,) int64 vertex ids
    fields : (n_sources, n_vertices) float64 geodesic distances, mesh units
    """
    n = solver.mesh.n_vertices
    if sources is not None:
        chosen = np.asarray(sources, dtype=np.int64).reshape(-1)
        if chosen.size == 0 or chosen.min() < 0 or chosen.max() >= n:
            raise AGDError(f"average_geodesic_distance: sources must be vertex ids in 0..{n - 1}")
        fields = np.empty((chosen.size, n))
        for k, s in enumerate(chosen):
            report(progress, "AGD", k / chosen.size)
            fields[k] = solver.distance(int(s), method)
        return chosen, fields
    count = min(int(n_sources), n)
    chosen = np.empty(count, dtype=np.int64)
    fields = np.empty((count, n))
    chosen[0] = int(np.random.default_rng(seed).integers(n))
    nearest = np.full(n, np.inf)
    for k in range(count):
        report(progress, "AGD", k / count)
        if k:
            chosen[k] = int(np.argmax(nearest))
        fields[k] = solver.distance(int(chosen[k]), method)
        nearest = np.minimum(nearest, fields[k])
    return chosen, fields


def average_geodesic_distance(
    mesh: Mesh,
    solver: Optional[GeodesicSolver] = None,
    n_sources: int = 64,
    seed: int = 0,
    progress: Optional[ProgressCallback] = None,
    method: Method = "fmm",
    weighting: Weighting = "vertex",
    sources: Optional[np.ndarray] = None,
) -> np.ndarray:
    """Normalised average geodesic distance at every vertex.

    Parameters
    ----------
    mesh : Mesh
    solver : GeodesicSolver, optional
        Reused if given (its cached solvers), else built for ``mesh``.
    n_sources : int
        Number of FPS source vertices (>= 1; capped at ``n_vertices``; with
        ``n_sources >= n_vertices`` the value is exact).
    seed : int
        Picks the first FPS source.
    progress : callable, optional
        Stage ``"AGD"``.
    method : "fmm" or "heat"
        Geodesic solver (fast marching: the paper's method).
    weighting : "vertex" or "area"
        How means over the surface are taken (see module doc).
    sources : (m,) int, optional
        Use these source vertices instead of FPS.

    Returns
    -------
    (n_vertices,) float64
        Dimensionless; its ``weighting``-mean is exactly 1.
    """
    if int(n_sources) < 1:
        raise AGDError(f"average_geodesic_distance: n_sources must be >= 1, got {n_sources}")
    if solver is None:
        solver = GeodesicSolver(mesh)
    elif solver.mesh is not mesh and solver.mesh.n_vertices != mesh.n_vertices:
        raise AGDError("average_geodesic_distance: the solver was built for another mesh")
    weights = _vertex_weights(mesh, weighting)
    if int(n_sources) >= mesh.n_vertices and sources is None:
        sources = np.arange(mesh.n_vertices)
    chosen, fields = geodesic_fps_fields(solver, n_sources, seed, method, sources, progress)
    cell = np.argmin(fields, axis=0)  # geodesic Voronoi cell of each vertex
    source_weight = np.bincount(cell, weights=weights, minlength=chosen.size)
    raw = source_weight @ fields / source_weight.sum()  # ~ weighted mean distance to all vertices
    report(progress, "AGD", 1.0)
    return raw / float((weights * raw).sum() / weights.sum())
