"""Parts of a dense map that went to their mirror image, put back (the refined method's last step).

Between shapes of different classes (a gorilla and a woman) a refined map can be right on most
of the body and mirrored on one part: the source's left arm on the target's right arm, while the
target's left arm also takes the source's right arm. ZoomOut and the Dirichlet smoothing
(:mod:`.smoothing`) keep such a part where it is, since it is smooth and locally consistent. It
shows in the map's local orientation (:func:`~.correspondence.map_orientation`, smoothed on the
source): about 0.4 on the right parts of the development pairs' maps and near 0 on the mirrored
ones (docs/nonisometric.md, section 18).

Each connected part of the source whose smoothed orientation is below
:attr:`PartFlipParams.threshold` is a candidate. Its images are replaced by their mirror images
under the target's self-symmetry (:func:`symmetry_map`) and the map is smoothed again, which
heals the seams. The candidate with the lowest ground-truth-free score (the refinement check's
gross-distortion share) replaces the map when it is lower by more than
:attr:`PartFlipParams.margin`; rounds repeat with the new map until no candidate is, up to
:attr:`PartFlipParams.max_rounds`. A low-orientation part that is folded rather than mirrored
may be flipped too, when that lowers the score: the score decides, not the cue.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from sirf_viewer.engine.matching.correspondence import CorrespondenceError, nearest_points
from sirf_viewer.engine.progress import ProgressCallback, report, substage

#: ``dense (n_source,) int64 -> (n_source,) float64``: a map's local orientation
OrientationOf = Callable[[np.ndarray], np.ndarray]
#: ``values (n_source, d) float64 -> (n_source, d) float64``: a smoothing filter on the source
Filter = Callable[[np.ndarray], np.ndarray]
#: ``dense -> dense``: the smoothing a flipped map goes through
Resmooth = Callable[[np.ndarray, Optional[ProgressCallback]], np.ndarray]


@dataclass(frozen=True)
class PartFlipParams:
    """Parameters of :func:`flip_mirrored_parts`.

    Attributes
    ----------
    threshold : float
        A source part whose smoothed orientation (in [-1, 1]) is below this is a candidate.
    stiffness : float
        Stiffness of the filter that smooths the orientation (as
        :attr:`~.smoothing.SmoothParams.stiffness`, unit area; 30 keeps limb-sized parts).
    min_share : float
        Parts with fewer than this share of the source vertices are not tried.
    margin : float
        A flipped map replaces the map only when its score is lower by more than this (gross
        shares: 0.005 is ~220 of the 44850 probe pairs).
    max_rounds : int
        At most this many parts are flipped, one per round.
    max_parts : int
        At most this many parts, the largest, are tried per round (each costs a smoothing and a
        score; the right parts of the development pairs' maps gave 2-4 candidates a round,
        maps that keep no orientation many more).
    """

    threshold: float = 0.15
    stiffness: float = 30.0
    min_share: float = 0.01
    margin: float = 0.005
    max_rounds: int = 3
    max_parts: int = 4

    def __post_init__(self) -> None:
        valid = self.stiffness > 0 and 0 <= self.min_share < 1 and self.margin >= 0
        if not (valid and self.max_rounds >= 0 and self.max_parts >= 1):
            raise CorrespondenceError(f"invalid part flip parameters: {self}")


def symmetry_map(target_graph: sp.spmatrix, points: np.ndarray, sym: np.ndarray) -> np.ndarray:
    """(n_target_vertices,) int64: each target vertex's mirror image, the mirror point of its
    nearest point along the edges.

    ``points`` (m,) int64 are target vertex ids and ``sym`` (m,) int64 rows of ``points``: the
    target's self-symmetry on its points (:func:`~.symmetry.self_symmetry`). Piecewise constant,
    so it cannot drift to the identity as a refined self-map can.
    """
    points = np.asarray(points, dtype=np.int64)
    sym = np.asarray(sym, dtype=np.int64)
    if sym.shape != points.shape or (sym.size and (sym.min() < 0 or sym.max() >= points.size)):
        raise CorrespondenceError("symmetry must give one row of the points per point")
    return points[sym][nearest_points(target_graph, points)]


def low_orientation_parts(
    source_graph: sp.spmatrix, orientation: np.ndarray, smooth: Filter, params: PartFlipParams
) -> list[np.ndarray]:
    """Connected parts of the source where the smoothed ``orientation`` is below the threshold.

    Parameters
    ----------
    source_graph : (n, n) sparse
        The source's edge graph (any non-zero entry is an edge).
    orientation : (n,) float64
        A map's local orientation, in [-1, 1].
    smooth : callable
        The filter applied to ``orientation`` first.

    Returns
    -------
    list of (k,) int64
        Vertex ids of each part with at least ``params.min_share`` of the vertices, largest
        first, at most ``params.max_parts`` of them.
    """
    value = smooth(np.asarray(orientation, dtype=np.float64)[:, None])[:, 0]
    low = value < params.threshold
    ids = np.flatnonzero(low)
    if ids.size == 0:
        return []
    graph = sp.csr_matrix(source_graph)[low][:, low]
    _, labels = connected_components(graph, directed=False)
    parts = [ids[labels == label] for label in np.unique(labels)]
    parts = [part for part in parts if part.size >= params.min_share * orientation.size]
    return sorted(parts, key=lambda part: (-part.size, int(part[0])))[: params.max_parts]


def flip_mirrored_parts(
    dense: np.ndarray,
    mirror: np.ndarray,
    source_graph: sp.spmatrix,
    orientation_of: OrientationOf,
    smooth_orientation: Filter,
    resmooth: Resmooth,
    score: Callable[[np.ndarray], float],
    params: PartFlipParams = PartFlipParams(),
    progress: Optional[ProgressCallback] = None,
) -> tuple[np.ndarray, dict]:
    """``dense`` with low-orientation parts mapped to their mirror images where that scores better.

    Parameters
    ----------
    dense : (n_source_vertices,) int64
        Target vertex of every source vertex.
    mirror : (n_target_vertices,) int64
        The target's self-symmetry (:func:`symmetry_map`).
    source_graph : (n_source_vertices, n_source_vertices) sparse
    orientation_of : callable
        A map's local orientation (:func:`~.correspondence.map_orientation` of the pair).
    smooth_orientation : callable
        The source filter of the orientation (stiffness ``params.stiffness``).
    resmooth : callable
        ``(dense, progress) -> dense``: the smoothing every flipped map goes through.
    score : callable
        Ground-truth-free score of a map, lower is better.
    params : PartFlipParams
    progress : callable, optional
        Stage ``"mirrored parts"``.

    Returns
    -------
    dense : (n_source_vertices,) int64
    summary : dict
        ``score_before``, ``score_after``, ``rounds`` (one per round: ``parts`` (sizes, share
        of the source vertices), ``scores`` (each flipped map's), ``flipped`` (the share of the
        part taken, or None)), ``flipped`` (share of the source vertices whose part was
        flipped, over all rounds).
    """
    dense = np.asarray(dense, dtype=np.int64)
    mirror = np.asarray(mirror, dtype=np.int64)
    if mirror.size == 0 or (dense.size and (dense.min() < 0 or dense.max() >= mirror.size)):
        raise CorrespondenceError("the map's values must be vertices of the mirror map")
    current, current_score = dense, float(score(dense))
    summary: dict = {"score_before": current_score, "rounds": [], "flipped": 0.0}
    for round_ in range(params.max_rounds):
        part_progress = substage(progress, round_ / params.max_rounds, (round_ + 1) / params.max_rounds)
        parts = low_orientation_parts(source_graph, orientation_of(current), smooth_orientation, params)
        candidates, scores = [], []
        for k, part in enumerate(parts):
            flipped = current.copy()
            flipped[part] = mirror[current[part]]
            flipped = resmooth(flipped, substage(part_progress, k / len(parts), (k + 1) / len(parts)))
            candidates.append(flipped)
            scores.append(float(score(flipped)))
        best = int(np.argmin(scores)) if scores else -1
        take = best >= 0 and scores[best] < current_score - params.margin
        summary["rounds"].append(
            {
                "parts": [part.size / dense.size for part in parts],
                "scores": scores,
                "flipped": parts[best].size / dense.size if take else None,
            }
        )
        if not take:
            break
        current, current_score = candidates[best], scores[best]
        summary["flipped"] += parts[best].size / dense.size
    report(progress, "mirrored parts", 1.0)
    summary["score_after"] = current_score
    return current, summary
