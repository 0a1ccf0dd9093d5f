"""Left/right side functions from a shape's intrinsic mirror symmetry (beyond the paper).

SI-RF, like every intrinsic descriptor, is nearly the same at a point and at its mirror
image on a left/right symmetric shape, so raw nearest-neighbour matching swaps left and
right limbs (measured: 10-30% of the points on TOSCA). This module gives each shape a few
smooth functions that are *odd* under its own symmetry (positive on one side, negative on
the other, like a left-right coordinate), and a raw matcher that appends them to the
features once their order and signs have been aligned between the two shapes.

* :func:`self_symmetry`: the shape's mirror map on its feature points, by spectral matching of
  the shape to itself with its handedness block and turning sense negated and each point's own
  neighbourhood left out (the identity cannot win, so the mirror image does).
* :func:`odd_functions`: the ``K`` smoothest combinations of low Laplace-Beltrami
  eigenfunctions that the symmetry maps to their negatives (least squares in the spectral basis).
* :func:`match_raw_with_sides`: which side function of the target corresponds to which of the
  source, and with which sign, is not known in advance (their order and sign vary between
  poses), so it alternates: nearest neighbours in feature space, then the assignment of side
  functions and signs that best correlates them over the confident matches, then nearest
  neighbours with the side functions appended (weighted by how well each agrees). Two starts
  (confident matches only / all matches) are run and the one whose side functions agree
  better at the end is kept.

Everything is per shape or from feature distances only: no geodesic consistency between the
two shapes is used, so this stays a raw (nearest-neighbour) matcher.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Optional

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse.linalg import eigsh

from sirf_viewer.engine.matching.correspondence import SpectralParams, match_spectral, nearest_features


@dataclass(frozen=True)
class SideParams:
    """Parameters of the side functions and of :func:`match_raw_with_sides`.

    Attributes
    ----------
    n_functions : int
        Odd functions per shape ``K`` (0 disables them).
    n_basis : int
        Non-constant Laplace-Beltrami eigenfunctions they are combined from.
    smoothness : float
        Weight of the Dirichlet energy against oddness when choosing them.
    weight : float
        RMS norm of the appended block when every function agrees perfectly.
    rounds : int
        Alternations of matching and alignment per start.
    confident_fraction : float
        The first start aligns on this fraction of matches with the best distance ratio.
    min_correlation, full_correlation : float
        A function pair that correlates below the first gets weight 0, above the second 1.

    The defaults were chosen on the 12 TOSCA pairs of ``sirf eval --every 24`` (README).
    """

    n_functions: int = 6
    n_basis: int = 20
    smoothness: float = 0.05
    weight: float = 1.2
    rounds: int = 3
    confident_fraction: float = 0.3
    min_correlation: float = 0.1
    full_correlation: float = 0.4


def self_symmetry(
    features: np.ndarray,
    n_handedness: int,
    point_dist: np.ndarray,
    turning: np.ndarray,
    spectral_params: SpectralParams,
    exclude_radius: float = 0.05,
    seed: int = 0,
) -> np.ndarray:
    """(n_points,) int64: each feature point's mirror image (a row of the same points).

    Parameters
    ----------
    features : (n_points, D) float
        Per-point features; the last ``n_handedness`` columns change sign under a mirror.
    n_handedness : int
    point_dist : (n_points, n_points) float64
        Geodesic distances among the points (mesh units).
    turning : (n_points, n_points) float64
        :func:`~.correspondence.turning_sense` of the points.
    spectral_params : SpectralParams
    exclude_radius : float
        Candidates nearer than this fraction of the diameter to a point are left out.
    seed : int
    """
    mirrored = np.array(features, copy=True)
    if n_handedness:
        mirrored[:, -n_handedness:] *= -1.0
    params = replace(spectral_params, exclude_radius=float(exclude_radius))
    return match_spectral(mirrored, features, point_dist, point_dist, params, -turning, turning, seed=seed).target


def odd_functions(
    evals: np.ndarray,
    evecs: np.ndarray,
    mass: np.ndarray,
    points: np.ndarray,
    mirror: np.ndarray,
    n_functions: int = 6,
    n_basis: int = 20,
    smoothness: float = 0.05,
) -> np.ndarray:
    """(n_vertices, K) float64 smooth functions with ``f(mirror(p)) ~ -f(p)``, unit RMS.

    With ``Phi`` the eigenfunctions 1..``n_basis`` at the points and ``C`` the least-squares
    map with ``Phi[mirror] ~ Phi C``, a combination ``Phi v`` is odd when ``(I + C) v = 0``.
    The functions are the eigenvectors of ``(I + C)^T (I + C) + smoothness * Lambda / lambda_max``
    with the smallest eigenvalues (odd first, then smooth), in that order.

    Parameters
    ----------
    evals : (k,) float64 and evecs : (n_vertices, k) float64
        Laplace-Beltrami eigenpairs, ``k > n_basis`` (the first, constant one is skipped).
    mass : (n_vertices,) float64
        Lumped vertex areas (for the RMS normalisation).
    points : (n_points,) int64
        Vertex ids of the feature points; ``mirror`` indexes them.
    mirror : (n_points,) int64
    """
    n_basis = int(min(n_basis, evecs.shape[1] - 1))
    k = int(min(n_functions, n_basis))
    if k < 1:
        raise ValueError(f"n_functions must be at least 1, got {n_functions}")
    phi = np.asarray(evecs[:, 1 : n_basis + 1], dtype=np.float64)
    lam = np.asarray(evals[1 : n_basis + 1], dtype=np.float64)
    at_points = phi[np.asarray(points)]
    C = np.linalg.lstsq(at_points, at_points[np.asarray(mirror)], rcond=None)[0]
    odd = np.eye(n_basis) + C
    cost = odd.T @ odd + float(smoothness) * np.diag(lam / max(lam[-1], 1e-300))
    _, vectors = np.linalg.eigh(0.5 * (cost + cost.T))
    functions = phi @ vectors[:, :k]
    rms = np.sqrt((mass[:, None] * functions**2).sum(axis=0) / mass.sum())
    return functions / np.maximum(rms, 1e-300)


@dataclass(frozen=True)
class SideAlignment:
    """How the target's side functions correspond to the source's.

    Attributes
    ----------
    order : (K,) int64
        Target function matched to each source function.
    sign : (K,) float64
        +1 or -1.
    correlation : (K,) float64
        Their correlation over the matches used.
    weight : (K,) float64
        In [0, 1], from the correlation.
    """

    order: np.ndarray
    sign: np.ndarray
    correlation: np.ndarray
    weight: np.ndarray


def align_sides(
    source_side: np.ndarray, target_side_at_matches: np.ndarray, keep: np.ndarray, params: SideParams = SideParams()
) -> SideAlignment:
    """Order and signs of target side functions that best correlate with the source's.

    Parameters
    ----------
    source_side : (n, K) float64
        Source side functions at the source points.
    target_side_at_matches : (n, K) float64
        Target side functions at each source point's current match.
    keep : (n,) bool
        Matches to correlate over.
    """
    a, b = source_side[keep], target_side_at_matches[keep]
    a = (a - a.mean(0)) / np.maximum(a.std(0), 1e-300)
    b = (b - b.mean(0)) / np.maximum(b.std(0), 1e-300)
    R = a.T @ b / max(a.shape[0], 1)  # (K, K) correlations
    rows, cols = linear_sum_assignment(-np.abs(R))
    r = R[rows, cols]
    span = max(params.full_correlation - params.min_correlation, 1e-12)
    weight = np.clip((np.abs(r) - params.min_correlation) / span, 0.0, 1.0)
    return SideAlignment(cols.astype(np.int64), np.where(r < 0, -1.0, 1.0), r, weight)


def match_raw_with_sides(
    source_features: np.ndarray,
    target_features: np.ndarray,
    source_side: np.ndarray,
    target_side: np.ndarray,
    params: SideParams = SideParams(),
) -> tuple[np.ndarray, Optional[SideAlignment]]:
    """Raw nearest-neighbour matching with aligned side functions appended.

    Parameters
    ----------
    source_features : (n_source, D) float32 and target_features : (n_target, D) float32
    source_side : (n_source, K) float64 and target_side : (n_target, K) float64
        Side functions (:func:`odd_functions`) at the points.

    Returns
    -------
    matched : (n_source,) int64 rows of the target points
    alignment : SideAlignment of the result (None when ``K = 0``)
    """
    plain, ratio = _nearest_with_ratio(source_features, target_features)
    K = source_side.shape[1]
    if K == 0 or params.weight <= 0:
        return plain, None
    best = None
    for fraction in (params.confident_fraction, 1.0):
        matched, quality = plain, ratio
        for _ in range(int(params.rounds)):
            keep = quality <= np.quantile(quality, fraction)
            align = align_sides(source_side, target_side[matched], keep, params)
            scale = params.weight * align.weight / np.sqrt(K)
            src = np.hstack([source_features, (source_side * scale).astype(np.float32)])
            tgt = np.hstack([target_features, (target_side[:, align.order] * (align.sign * scale)).astype(np.float32)])
            matched, quality = _nearest_with_ratio(src, tgt)
        final = align_sides(source_side, target_side[matched], np.ones(matched.size, bool), params)
        agreement = float(np.abs(final.correlation).mean())
        if best is None or agreement > best[0]:
            best = (agreement, matched, final)
    return best[1], best[2]


def _nearest_with_ratio(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest target row of each source row and the ratio nearest / second-nearest distance."""
    index, dist = nearest_features(np.asarray(source, np.float32), np.asarray(target, np.float32), k=2)
    return index[:, 0], dist[:, 0] / np.maximum(dist[:, -1], 1e-300)


SYNC_CAP = 0.1  # synchronise_sides: a pair's distance disagreement counts up to this fraction of the diameter


def synchronise_sides(
    matched: np.ndarray,
    mirrored: np.ndarray,
    source_dist: np.ndarray,
    target_dist: np.ndarray,
    cap: float = SYNC_CAP,
    sweeps: int = 20,
    block: int = 256,
) -> np.ndarray:
    """(n_points,) bool: per source point, keep ``matched`` (True) or take ``mirrored`` (False),
    so that all points agree on the side.

    A matcher can send one part of a shape to the right side and another part (an arm, the
    legs) to the mirror image; every candidate is then right up to the mirror, but the map
    as a whole is neither the truth nor its mirror. With ``mirrored`` the target's mirror
    symmetry applied to ``matched``, two points that take the same choice keep their geodesic
    distance as well as the truth does, two that take different choices do not (unless they
    lie near the symmetry plane, where both choices coincide). So the choice is a ±1 label
    per point with a pairwise preference for agreeing::

        J_ij = e(i, j | different) - e(i, j | same),
        e = mean of min(|d_src(i, j) - d_tgt(.)|, cap) over the two label pairs,

    distances as fractions of each shape's largest point distance. The labels are the signs
    of the leading eigenvector of J (Z2 synchronisation), polished by ``sweeps`` rounds of
    ``x <- sign(J x)``; the result is flipped if needed so that most points keep ``matched``.
    Which of the consistent map and its mirror is right is not decided here (both keep
    distances alike): that is the caller's (see :func:`~.pipeline.mirror_test`).

    Parameters
    ----------
    matched, mirrored : (n,) int64 rows of the target points
    source_dist : (n, n) float64
        Geodesic distances among the source points (any unit).
    target_dist : (m, m) float64
        Same among the target points.
    cap : float
    sweeps : int
    block : int
        Rows of J computed at once (memory: a few ``block x n`` arrays).

    Returns
    -------
    (n,) bool
    """
    a, b = np.asarray(matched, dtype=np.int64), np.asarray(mirrored, dtype=np.int64)
    n = a.size
    if n < 3:
        return np.ones(n, dtype=bool)
    d_src = np.asarray(source_dist, dtype=np.float64)
    d_src = d_src / max(float(d_src.max()), 1e-300)
    d_tgt = np.asarray(target_dist, dtype=np.float64)
    d_tgt = d_tgt / max(float(d_tgt.max()), 1e-300)
    J = np.empty((n, n), dtype=np.float64)
    for start in range(0, n, block):
        rows = slice(start, min(n, start + block))
        ds = d_src[rows]

        def cost(x: np.ndarray, y: np.ndarray) -> np.ndarray:
            return np.minimum(np.abs(ds - d_tgt[np.ix_(x[rows], y)]), cap)

        J[rows] = 0.5 * (cost(a, b) + cost(b, a)) - 0.5 * (cost(a, a) + cost(b, b))
    J = 0.5 * (J + J.T)
    np.fill_diagonal(J, 0.0)
    _, vector = eigsh(J, k=1, which="LA", v0=np.ones(n))
    labels = np.where(vector[:, 0] >= 0, 1.0, -1.0)
    for _ in range(int(sweeps)):
        update = np.where(J @ labels >= 0, 1.0, -1.0)
        if np.array_equal(update, labels):
            break
        labels = update
    keep = labels > 0
    return keep if keep.mean() >= 0.5 else ~keep
