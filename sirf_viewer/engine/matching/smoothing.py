"""Dirichlet-smoothed ZoomOut: the last step of the refined method (Magnet et al. 2022).

A ZoomOut map is chosen vertex by vertex in a spectral embedding, so nothing keeps
neighbouring source vertices on neighbouring target vertices: between shapes of different
proportions (a gorilla and a human) patches of a limb land on the wrong side of the limb or on
the wrong finger. Magnet, Ren, Sorkine-Hornung and Ovsjanikov, "Smooth Non-Rigid Shape Matching
via Effective Dirichlet Energy Optimization" (3DV 2022), add a *primal* term to ZoomOut's
nearest-neighbour step: the target's coordinates pulled back to the source by the current map
are smoothed there (least Dirichlet energy close to the pulled-back values), and each source
vertex goes to the target vertex nearest to its smoothed position *and* to its spectral
embedding. Each iteration here:

1. ``C``: the functional map of the current map (M-weighted least squares, ``k`` eigenvectors);
2. ``Y = argmin_Y  tr(Y^T L_s Y) + stiffness * ||Y - X_t[map]||^2_{M_s}``, i.e.
   ``(L_s + stiffness M_s) Y = stiffness M_s X_t[map]`` on the unit-area source;
3. the new map: for every row of ``[Phi_s / sqrt(k), w Y]`` the nearest row of
   ``[Phi_t C^T / sqrt(k), w S_t X_t]``.

``S_t X_t`` is the target's own coordinates smoothed by the same filter on the target
(``(L_t + stiffness M_t) S_t X_t = stiffness M_t X_t``), where the paper compares with ``X_t``
itself. Smoothing shrinks a surface, so a smoothed position lies inside the target and its
nearest target vertex is biased; comparing two smoothed functions removes the bias for maps
between isometric shapes (the filter commutes with isometries). Measured: with ``X_t`` the
smoothing moved right TOSCA maps (cat0 -> cat1 mean error 0.0175 -> 0.0201, cat2 -> cat6 0.0105
-> 0.0148); with ``S_t X_t`` they stay (0.0179, 0.0103) and the gorilla -> human maps improve more
(docs/nonisometric.md, section 17). The two factorisations are made once for all iterations.

Both terms are normalised as in the authors' code (``SmoothFunctionalMaps``): eigenvectors of
the unit-area shapes divided by ``sqrt(k)``, coordinates centred and divided by their L2 norm on
the unit-area target, so one weight means the same for every mesh size and scale.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import factorized

from sirf_viewer.engine.matching.correspondence import CorrespondenceError, _fit_map, _nearest_embedding
from sirf_viewer.engine.progress import ProgressCallback, report


@dataclass(frozen=True)
class SmoothParams:
    """Parameters of :func:`smoothed_map`.

    Attributes
    ----------
    stiffness : float
        Weight of staying close to the pulled-back coordinates against their Dirichlet energy,
        on the unit-area source (dimensionless; larger smooths less). The smoothing damps a
        Laplace-Beltrami eigenfunction of eigenvalue ``lambda`` (unit area) by
        ``stiffness / (stiffness + lambda)`` (Weyl: ``lambda_k ~ 4 pi k``). With the paper's
        comparison, 10 moved the maps of the development pairs too far and 30 and 50 gave the
        same (docs/nonisometric.md, section 17).
    weights : tuple of float
        Weight of the coordinate term against the spectral term, one per iteration (both
        normalised; 2 let the coordinates override the spectral term on some dev pairs).
    k : int
        Eigenvectors of the functional map (the refinement's final basis size).
    max_target_samples : int
        Every iteration but the last searches at most this many target vertices (a seeded
        random subset, as ZoomOut's iterations do, :class:`~.correspondence.RefineParams`);
        the last one searches all of them. Meshes up to this size are not subsampled.
    seed : int
        For that subset.
    """

    stiffness: float = 30.0
    weights: tuple[float, ...] = (1.0,) * 5
    k: int = 60
    max_target_samples: int = 6000
    seed: int = 0


def smoothed_map(
    source_basis: np.ndarray,
    target_basis: np.ndarray,
    source_laplacian: sp.spmatrix,
    target_laplacian: sp.spmatrix,
    source_mass: np.ndarray,
    target_mass: np.ndarray,
    target_positions: np.ndarray,
    mapping: np.ndarray,
    params: SmoothParams = SmoothParams(),
    progress: Optional[ProgressCallback] = None,
) -> np.ndarray:
    """A dense map after Dirichlet-smoothed ZoomOut iterations (module docstring).

    Parameters
    ----------
    source_basis : (n_source_vertices, K) float64
        M-orthonormal Laplace-Beltrami eigenvectors of the source (``K >= params.k``).
    target_basis : (n_target_vertices, K) float64
        The same for the target.
    source_laplacian, target_laplacian : (n_vertices, n_vertices) sparse float64
        Each shape's cotan Laplacian (positive semi-definite, dimensionless).
    source_mass, target_mass : (n_vertices,) float64
        Lumped vertex areas, squared mesh units.
    target_positions : (n_target_vertices, 3) float64
        Target vertex coordinates, mesh units.
    mapping : (n_source_vertices,) int64
        Target vertex of every source vertex: the map to smooth.
    params : SmoothParams
    progress : callable, optional
        Stage ``"smoothing"``.

    Returns
    -------
    (n_source_vertices,) int64
        Target vertex of every source vertex.
    """
    mapping = np.asarray(mapping, dtype=np.int64)
    k = min(params.k, source_basis.shape[1], target_basis.shape[1])
    n_target = target_basis.shape[0]
    if mapping.shape != (source_basis.shape[0],) or k < 1:
        raise CorrespondenceError("smoothing needs one target vertex per source vertex and a basis")
    if not params.weights or not params.stiffness > 0:
        raise CorrespondenceError("smoothing needs at least one iteration and a positive stiffness")
    if mapping.size and (mapping.min() < 0 or mapping.max() >= n_target):
        raise CorrespondenceError(f"smoothing: map values must be target vertices 0..{n_target - 1}")
    area_s, area_t = float(np.sum(source_mass)), float(np.sum(target_mass))
    phi_s = source_basis[:, :k] * np.sqrt(area_s / k)
    phi_t = target_basis[:, :k] * np.sqrt(area_t / k)
    coords = _normalised_coordinates(target_positions, target_mass)
    smooth_source = smoothing_filter(source_laplacian, source_mass, params.stiffness)
    reference_coords = smoothing_filter(target_laplacian, target_mass, params.stiffness)(coords)
    subset = np.arange(n_target)
    if n_target > params.max_target_samples:
        rng = np.random.default_rng(params.seed)
        subset = np.sort(rng.choice(n_target, params.max_target_samples, replace=False))
    for it, weight in enumerate(params.weights):
        report(progress, "smoothing", it / len(params.weights))
        C = _fit_map(phi_s, phi_t[mapping], np.asarray(source_mass))
        query = np.hstack([phi_s, weight * smooth_source(coords[mapping])])
        rows = subset if it < len(params.weights) - 1 else np.arange(n_target)
        reference = np.hstack([phi_t[rows] @ C.T, weight * reference_coords[rows]])
        mapping = rows[_nearest_embedding(query, reference)]
    report(progress, "smoothing", 1.0)
    return mapping


def smoothing_filter(laplacian: sp.spmatrix, mass: np.ndarray, stiffness: float):
    """``values (n, d) -> Y (n, d)`` with ``(L + stiffness M) Y = stiffness M values`` on the
    unit-area shape (one sparse LU factorisation, reused for every call)."""
    unit_mass = sp.diags(np.asarray(mass, dtype=np.float64) / float(np.sum(mass)))
    solve = factorized(sp.csc_matrix(laplacian + stiffness * unit_mass))

    def smooth(values: np.ndarray) -> np.ndarray:
        rhs = stiffness * (unit_mass @ values)
        return np.column_stack([solve(np.ascontiguousarray(rhs[:, j])) for j in range(rhs.shape[1])])

    return smooth


def _normalised_coordinates(positions: np.ndarray, mass: np.ndarray) -> np.ndarray:
    """(n, 3) float64 positions centred on the area-weighted centroid and divided by their L2
    norm over the surface (``sqrt(sum_i m_i |x_i|^2) = 1`` for masses ``m`` summing to 1)."""
    weights = np.asarray(mass, dtype=np.float64) / float(np.sum(mass))
    centred = np.asarray(positions, dtype=np.float64) - weights @ positions
    return centred / np.sqrt(float(weights @ np.einsum("ij,ij->i", centred, centred)))
