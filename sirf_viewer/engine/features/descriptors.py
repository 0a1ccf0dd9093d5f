"""The per-vertex low-level descriptor f(x) of the SI-RF paper (eq. 1, section 2.3).

``f(x) = (SDF(x), SI-HKS(x)[w1..w6], AGD(x))``, 8 values per vertex, every one
invariant to rigid motions and to scaling of the mesh:

=========  ====================================================================
column     meaning
=========  ====================================================================
SDF        shape diameter / sqrt(surface area) (:func:`.sdf.sdf_normalized`)
SI-HKS k   k-th |FFT| component of d/dtau log HKS, DC first (:func:`.hks.si_hks`)
AGD        average geodesic distance / mean over all pairs, mean 1 (:mod:`.agd`)
=========  ====================================================================
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from sirf_viewer.engine.features import jobs as agd_jobs
from sirf_viewer.engine.features.agd import Weighting, average_geodesic_distance
from sirf_viewer.engine.geometry.geodesic import GeodesicSolver, Method
from sirf_viewer.engine.features.hks import eigenpairs, si_hks
from sirf_viewer.engine.geometry.mesh import Mesh
from sirf_viewer.engine.progress import ProgressCallback, report, substage
from sirf_viewer.engine.features.sdf import Normalization, sdf_normalized, shape_diameter

DESCRIPTOR_NAMES: tuple[str, ...] = ("SDF",) + tuple(f"SI-HKS {k}" for k in range(1, 7)) + ("AGD",)
#: columns of :func:`vertex_descriptors` (the one place they are defined)
SDF_COLUMN = 0
SIHKS_COLUMNS = slice(1, 7)
AGD_COLUMN = 7


@dataclass(frozen=True)
class DescriptorParams:
    """Parameters of f(x); the defaults are the paper's (and this project's choices where it is silent)."""

    n_rays: int = 30  # SDF rays per vertex
    cone_degrees: float = 30.0  # SDF cone, full opening angle
    sdf_normalization: Normalization = "area"
    n_eigenpairs: int = 100  # SI-HKS eigenpairs
    include_dc: bool = True  # SI-HKS: the DC term is the first of the six frequencies
    agd_sources: int = 64  # AGD: FPS sources (mean error ~0.3% on TOSCA 5k)
    agd_method: Method = "fmm"
    agd_weighting: Weighting = "vertex"


def vertex_descriptors(
    mesh: Mesh,
    solver: Optional[GeodesicSolver] = None,
    eig: Optional[tuple[np.ndarray, np.ndarray]] = None,
    seed: int = 0,
    progress: Optional[ProgressCallback] = None,
    params: DescriptorParams = DescriptorParams(),
) -> np.ndarray:
    """The 8 low-level descriptors at every vertex (columns named by ``DESCRIPTOR_NAMES``).

    Parameters
    ----------
    mesh : Mesh
    solver : GeodesicSolver, optional
        Geodesic solver of ``mesh`` (its cached factorisations are reused).
    eig : (evals (k,), evecs (n_vertices, k)), optional
        Precomputed Laplace-Beltrami eigenpairs (all k are used); computed with
        ``params.n_eigenpairs`` if omitted.
    seed : int
        Seeds the SDF ray pattern, the AGD's first FPS source and the Lanczos start
        vector; the result is deterministic given the seed.
    progress : callable, optional
        Stages ``"eigenpairs"``, ``"SI-HKS"``, ``"SDF"``, ``"AGD"`` (fractions of the
        whole computation).

    Returns
    -------
    (n_vertices, 8) float64
        ``SDF normalised, SI-HKS 1..6, AGD``, all dimensionless.

    Notes
    -----
    When worker processes are in use (:func:`~sirf_viewer.engine.parallel.pool.processes_for`), the AGD runs in one
    (:func:`.jobs.start_agd_in_worker`) while SI-HKS and the SDF are computed here: its
    fast marching holds the GIL. The values are bit-identical either way.
    """
    n = mesh.n_vertices
    if eig is None:
        eig = eigenpairs(mesh, k=min(params.n_eigenpairs, n), progress=substage(progress, 0.0, 0.35), seed=seed)
    evals, evecs = (np.asarray(a, dtype=np.float64) for a in eig)
    if evecs.shape != (n, evals.size):
        raise ValueError(
            f"vertex_descriptors: eigenvectors have shape {evecs.shape}, expected ({n}, {evals.size}) for {mesh.source}"
        )
    out = np.empty((n, len(DESCRIPTOR_NAMES)), dtype=np.float64)
    solver = solver if solver is not None else GeodesicSolver(mesh)
    pending = agd_jobs.start_agd_in_worker(
        mesh, solver.edge_graph, params.agd_sources, seed, params.agd_method, params.agd_weighting
    )
    out[:, SIHKS_COLUMNS] = si_hks(
        evals, evecs, n_frequencies=6, include_dc=params.include_dc, progress=substage(progress, 0.35, 0.4)
    )
    raw_sdf = shape_diameter(
        mesh, n_rays=params.n_rays, cone_degrees=params.cone_degrees, seed=seed, progress=substage(progress, 0.4, 0.55)
    )
    out[:, SDF_COLUMN] = sdf_normalized(mesh, raw_sdf, params.sdf_normalization)
    agd = None if pending is None else agd_jobs.agd_result(pending, mesh, substage(progress, 0.55, 1.0))
    if agd is None:
        agd = average_geodesic_distance(
            mesh,
            solver=solver,
            n_sources=params.agd_sources,
            seed=seed,
            method=params.agd_method,
            weighting=params.agd_weighting,
            progress=substage(progress, 0.55, 1.0),
        )
    out[:, AGD_COLUMN] = agd
    report(progress, "AGD", 1.0)
    return out
