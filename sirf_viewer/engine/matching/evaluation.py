"""Geodesic-error evaluation of correspondences (paper section 4.1, Fig. 6).

The error of a match is the geodesic distance, on the target, between the matched
vertex and the true one, divided by the target's geodesic diameter. Distance
fields are computed from the distinct true target vertices only and cached
(:class:`DistanceFields`), so scoring several methods on one pair costs one field
per distinct ground-truth vertex in total.
"""

from __future__ import annotations

from typing import Callable, Optional, Union

import numpy as np

from sirf_viewer.engine.geometry.geodesic import GeodesicSolver, Method
from sirf_viewer.engine.progress import ProgressCallback, report

DEFAULT_THRESHOLDS = np.linspace(0.0, 0.25, 26)


class DistanceFields:
    """Cached single-source geodesic distance fields on one mesh (float32 rows).

    Parameters
    ----------
    solver : GeodesicSolver
    method : "heat" or "fmm"
        Heat is ~3x faster (error ~0.2% of the diameter, measured on TOSCA); fmm is the paper's.
    """

    def __init__(self, solver: GeodesicSolver, method: Method = "heat") -> None:
        self.solver = solver
        self.method = method
        self._rows: dict[int, np.ndarray] = {}

    @property
    def n_vertices(self) -> int:
        return self.solver.mesh.n_vertices

    def rows(
        self, sources: np.ndarray, progress: Optional[ProgressCallback] = None, stage: str = "geodesics"
    ) -> np.ndarray:
        """(len(sources), n_vertices) float32 distances from each source vertex, mesh units."""
        sources = np.asarray(sources, dtype=np.int64).reshape(-1)
        todo = [int(s) for s in np.unique(sources) if int(s) not in self._rows]
        for k, s in enumerate(todo):
            if k % 16 == 0:
                report(progress, stage, k / len(todo))
            self._rows[s] = self.solver.distance(s, self.method).astype(np.float32)
        report(progress, stage, 1.0)
        if sources.size == 0:
            return np.zeros((0, self.n_vertices), dtype=np.float32)
        return np.stack([self._rows[int(s)] for s in sources])


DistanceSource = Union[GeodesicSolver, DistanceFields, np.ndarray, Callable[[int], np.ndarray]]


def _as_fields(target: DistanceSource) -> DistanceFields | np.ndarray | Callable[[int], np.ndarray]:
    if isinstance(target, GeodesicSolver):
        return DistanceFields(target)
    return target


def geodesic_errors(
    target: DistanceSource,
    predicted_tgt: np.ndarray,
    true_tgt: np.ndarray,
    diameter: float,
    progress: Optional[ProgressCallback] = None,
) -> np.ndarray:
    """Geodesic error of each match, as a fraction of the target's geodesic diameter.

    Parameters
    ----------
    target : GeodesicSolver, DistanceFields, (n_vertices, n_vertices) array or callable
        Where target distances come from: a solver (one field per distinct true vertex),
        a :class:`DistanceFields` cache (reuse it across methods), a full distance matrix,
        or ``f(vertex) -> (n_vertices,)`` distances.
    predicted_tgt, true_tgt : (n,) int
        Matched and true target vertex ids (cleaned).
    diameter : float
        Geodesic diameter of the target, mesh units (> 0).

    Returns
    -------
    (n,) float64
        Errors in units of the diameter.
    """
    predicted = np.asarray(predicted_tgt, dtype=np.int64).reshape(-1)
    true = np.asarray(true_tgt, dtype=np.int64).reshape(-1)
    if predicted.shape != true.shape:
        raise ValueError(f"predicted ({predicted.size}) and true ({true.size}) targets differ in length")
    if not diameter > 0:
        raise ValueError(f"diameter must be positive, got {diameter}")
    if predicted.size == 0:
        return np.zeros(0)
    fields = _as_fields(target)
    distinct, inverse = np.unique(true, return_inverse=True)
    if isinstance(fields, DistanceFields):
        rows = fields.rows(distinct, progress=progress)
        dist = rows[inverse.reshape(-1), predicted]
    elif isinstance(fields, np.ndarray):
        dist = fields[true, predicted]
    else:
        dist = np.empty(predicted.size)
        for k, vertex in enumerate(distinct):
            report(progress, "geodesics", k / distinct.size)
            members = np.flatnonzero(inverse.reshape(-1) == k)
            dist[members] = np.asarray(fields(int(vertex)))[predicted[members]]
        report(progress, "geodesics", 1.0)
    return np.asarray(dist, dtype=np.float64) / float(diameter)


def mirror_forgiven_errors(
    target: DistanceSource,
    predicted_tgt: np.ndarray,
    true_tgt: np.ndarray,
    true_sym_tgt: np.ndarray,
    diameter: float,
    progress: Optional[ProgressCallback] = None,
) -> np.ndarray:
    """(n,) float64: per match, the smaller error against the direct and the mirrored ground truth."""
    fields = _as_fields(target)
    direct = geodesic_errors(fields, predicted_tgt, true_tgt, diameter, progress)
    mirrored = geodesic_errors(fields, predicted_tgt, true_sym_tgt, diameter, progress)
    return np.minimum(direct, mirrored)


def accuracy_curve(errors: np.ndarray, thresholds: np.ndarray = DEFAULT_THRESHOLDS) -> np.ndarray:
    """Fraction of matches with error <= t, for each threshold t.

    Parameters
    ----------
    errors : (n,) float
        Geodesic errors (fractions of the diameter); NaN counts as a miss.
    thresholds : (m,) float

    Returns
    -------
    (m,) float64 in [0, 1]
    """
    errors = np.asarray(errors, dtype=np.float64).reshape(-1)
    thresholds = np.asarray(thresholds, dtype=np.float64).reshape(-1)
    if errors.size == 0:
        return np.zeros(thresholds.size)
    finite = np.where(np.isfinite(errors), errors, np.inf)
    return (finite[None, :] <= thresholds[:, None] + 1e-12).mean(axis=1)


def summarize(errors: np.ndarray, threshold: float = 0.15) -> dict[str, float]:
    """``{"within": fraction <= threshold, "mean_error": mean}`` of one set of errors."""
    errors = np.asarray(errors, dtype=np.float64)
    return {
        "within": float(accuracy_curve(errors, [threshold])[0]),
        "mean_error": float(np.nanmean(errors)) if errors.size else float("nan"),
    }


#: Ground truth covering fewer source vertices than this fraction is "sparse" (the TOSCA
#: non-isometric set: 900 template points of ~5000 vertices): matches are scored at the
#: ground-truth points only (:func:`score_matches`).
SPARSE_GROUND_TRUTH = 0.5


def ground_truth_coverage(ground_truth: tuple[np.ndarray, np.ndarray], n_source_vertices: int) -> float:
    """Fraction of the ``n_source_vertices`` that occur on a ground-truth line."""
    return float(np.unique(np.asarray(ground_truth[0])).size) / float(max(1, n_source_vertices))


def matches_at(source_graph, source_vertices: np.ndarray, target_vertices: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Target of each ``query`` source vertex under a (possibly sparse) map.

    A query vertex that is matched keeps its match; any other takes the match of the
    matched source vertex nearest to it along the edges of ``source_graph`` (scipy's
    multi-source Dijkstra; 1000 matched points on a 5k mesh are ~0.02 of the diameter apart).

    Parameters
    ----------
    source_graph : (n_source_vertices, n_source_vertices) scipy sparse
        Edge lengths of the source mesh (``GeodesicSolver.edge_graph``).
    source_vertices, target_vertices : (n,) int64
        The map: matched source vertices and their targets (cleaned ids).
    query : (q,) int64
        Source vertices to look up.

    Returns
    -------
    (q,) int64 target vertex ids
    """
    from scipy.sparse.csgraph import dijkstra

    src = np.asarray(source_vertices, dtype=np.int64).reshape(-1)
    tgt = np.asarray(target_vertices, dtype=np.int64).reshape(-1)
    query = np.asarray(query, dtype=np.int64).reshape(-1)
    n = source_graph.shape[0]
    lookup = np.full(n, -1, dtype=np.int64)
    lookup[src] = tgt
    out = lookup[query]
    missing = out < 0
    if missing.any():
        _, _, nearest = dijkstra(
            source_graph, directed=False, indices=np.unique(src), min_only=True, return_predecessors=True
        )
        out[missing] = lookup[nearest[query[missing]]]
    return out


def score_matches(
    fields: DistanceSource,
    diameter: float,
    source_vertices: np.ndarray,
    target_vertices: np.ndarray,
    ground_truth: tuple[np.ndarray, np.ndarray],
    ground_truth_sym: Optional[tuple[np.ndarray, np.ndarray]] = None,
    source_positions: Optional[np.ndarray] = None,
    thresholds: np.ndarray = DEFAULT_THRESHOLDS,
    source_graph=None,
) -> dict:
    """Errors, accuracy curves and summaries of one set of matches.

    Parameters
    ----------
    fields : target distances (see :func:`geodesic_errors`; pass one :class:`DistanceFields`
        per target to reuse fields across methods)
    diameter : float
        Target geodesic diameter, mesh units.
    source_vertices, target_vertices : (n,) int64
        The matches (cleaned ids).
    ground_truth, ground_truth_sym : ((k,), (k,)) int64
        Direct and mirrored ground-truth pairs (cleaned ids), e.g. from
        :meth:`~.datasets.TOSCADataset.ground_truth`.
    source_positions : (n_source_vertices, 3) float64, optional
        For source vertices without ground truth (see :func:`~.datasets.ground_truth_map`).
    source_graph : (n_source_vertices, n_source_vertices) scipy sparse, optional
        The source's edge graph. With it and a *sparse* ground truth (on fewer than
        :data:`SPARSE_GROUND_TRUTH` of the source vertices, as in the TOSCA non-isometric
        set), only the ground-truth points are scored: each takes its match, or the match
        of the nearest matched source vertex (:func:`matches_at`).

    Returns
    -------
    dict
        ``errors`` (n,), ``curve`` (m,), ``within``, ``mean_error``, ``scored_at``
        (``"matches"`` or ``"ground truth"``) and, with the mirrored truth,
        ``errors_mirror``, ``curve_mirror``, ``within_mirror``, ``mean_error_mirror``.
    """
    from sirf_viewer.engine.data.datasets import ground_truth_map

    fields = _as_fields(fields)
    n_source = None if source_graph is None else source_graph.shape[0]
    if n_source is not None and ground_truth_coverage(ground_truth, n_source) < SPARSE_GROUND_TRUTH:
        points = np.unique(np.asarray(ground_truth[0], dtype=np.int64))
        mapped = matches_at(source_graph, source_vertices, target_vertices, points)
        out = score_matches(fields, diameter, points, mapped, ground_truth, ground_truth_sym, None, thresholds)
        out["scored_at"] = "ground truth"
        return out
    true = ground_truth_map(ground_truth[0], ground_truth[1], source_vertices, source_positions)
    known = true >= 0
    errors = np.full(true.size, np.nan)
    errors[known] = geodesic_errors(fields, np.asarray(target_vertices)[known], true[known], diameter)
    out = {"errors": errors, "curve": accuracy_curve(errors[known], thresholds), "scored_at": "matches"}
    out.update(summarize(errors[known]))
    if ground_truth_sym is not None:
        sym = ground_truth_map(ground_truth_sym[0], ground_truth_sym[1], source_vertices, source_positions)
        both = known & (sym >= 0)
        mirror = np.full(true.size, np.nan)
        mirror[both] = np.minimum(
            errors[both], geodesic_errors(fields, np.asarray(target_vertices)[both], sym[both], diameter)
        )
        out["errors_mirror"] = mirror
        out["curve_mirror"] = accuracy_curve(mirror[both], thresholds)
        summary = summarize(mirror[both])
        out["within_mirror"], out["mean_error_mirror"] = summary["within"], summary["mean_error"]
    return out
