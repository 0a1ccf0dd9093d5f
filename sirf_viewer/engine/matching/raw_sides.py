"""One side for all raw SI-RF matches: synchronise them under the target's mirror symmetry.

Raw matching with side functions (:func:`~.symmetry.match_raw_with_sides`) decides left from
right point by point, and across classes (gorilla -> human) or on near-symmetric shapes it
sends some parts to the right side and others to the mirror image: on the 38 gorilla -> human
dev pairs 0.519 of the points land within 0.15 of the diameter, 0.774 when left/right mirror
matches are forgiven (docs/nonisometric.md, section 16). Each raw match and its mirror image
under the target's self-symmetry are two candidates; :func:`~.symmetry.synchronise_sides`
picks one per point so that all points agree on one side (Z2 synchronisation of the pairwise
distance agreement), which gives two whole maps: the one most points keep (the *majority*)
and its mirror image (the *minority*). Which of the two is right:

* between near-isometric shapes the majority's sparse orientation consistency
  (:func:`~.correspondence.orientation_consistency`) leads the minority's clearly (by 0.08-0.28
  on 17 TOSCA pairs, and the majority was right on all of them), and the majority is kept;
* when the lead is below :data:`RAW_SIDE_MARGIN` (most dev pairs) the side is in doubt, and the
  caller asks a more global decision: :func:`agreeing_side` keeps, of the two one-sided maps and
  the raw matches as made and mirrored, the one that agrees with reference matches, the seed of
  the oriented refinement (:func:`~.pipeline.oriented_refinement`, whose dense orientation
  decides the side).

Only a choice among four whole maps comes from the reference: every point's match is still its
SI-RF match or that match's mirror image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sirf_viewer.engine.matching.correspondence import orientation_consistency
from sirf_viewer.engine.matching.symmetry import synchronise_sides

#: :func:`synchronised_candidates`: a pair's distance disagreement counts up to this fraction of
#: the largest point distance. Across classes distances disagree more than between poses of one
#: shape (the mirror test's :data:`~.symmetry.SYNC_CAP` is 0.1). Measured on the 38 dev pairs,
#: the side then chosen by the reference (within 0.15): cap 0.05 0.596, 0.1 0.676, **0.2
#: 0.720**, 0.3 0.681, no cap 0.689 (docs/nonisometric.md, section 16)
RAW_SYNC_CAP = 0.2

#: The majority candidate is kept without a reference when its mean orientation consistency
#: leads the minority's by at least this much. Measured (section 16): 17 TOSCA pairs lead by
#: 0.081-0.281 and the majority is right on all; on the dev pairs the lead is -0.017..+0.077 and
#: the majority scores below its mirror image on 12 of the 38 (all of them below 0.03)
RAW_SIDE_MARGIN = 0.05

#: :func:`agreeing_side`: a candidate agrees with the reference at a point when their targets lie
#: within this fraction of the largest target point distance
RAW_VOTE_RADIUS = 0.1


@dataclass(frozen=True)
class SideCandidates:
    """The raw matches, their mirror image and the two one-sided maps made of them.

    Attributes
    ----------
    raw, mirrored : (n,) int64 rows of the target points
        The raw matches as made, and their image under the target's mirror symmetry.
    majority, minority : (n,) int64 rows of the target points
        The synchronised map that most points keep from the raw matches, and its mirror image.
    kept_share : float
        Share of the points whose raw match is in ``majority`` (>= 0.5).
    consistency : tuple of float
        Mean orientation consistency of ``majority`` and ``minority`` (in [-1, 1]).
    """

    raw: np.ndarray
    mirrored: np.ndarray
    majority: np.ndarray
    minority: np.ndarray
    kept_share: float
    consistency: tuple[float, float]

    @property
    def in_doubt(self) -> bool:
        """Whether the orientation does not tell the two apart (lead below :data:`RAW_SIDE_MARGIN`)."""
        return self.consistency[0] - self.consistency[1] < RAW_SIDE_MARGIN

    def maps(self) -> dict[str, np.ndarray]:
        """The four maps by name, in the order :func:`agreeing_side` prefers them on a tie."""
        return {
            "one-sided": self.majority,
            "one-sided, mirrored": self.minority,
            "as matched": self.raw,
            "as matched, mirrored": self.mirrored,
        }


def synchronised_candidates(
    raw: np.ndarray,
    sym: np.ndarray,
    source_dist: np.ndarray,
    target_dist: np.ndarray,
    source_turn: np.ndarray,
    target_turn: np.ndarray,
) -> SideCandidates:
    """The raw matches ``raw``, their mirror image ``sym[raw]`` and the two one-sided maps made of them.

    Parameters
    ----------
    raw : (n,) int64 rows of the target points
        Raw matches of the source points.
    sym : (m,) int64 rows of the target points
        The target's mirror symmetry on its points (:func:`~.symmetry.self_symmetry`).
    source_dist : (n, n) float64
    target_dist : (m, m) float64
        Geodesic distances among the points (any unit).
    source_turn : (n, n) float64
    target_turn : (m, m) float64
        Turning senses (:func:`~.correspondence.turning_sense`).
    """
    raw = np.asarray(raw, dtype=np.int64)
    mirrored = np.asarray(sym, dtype=np.int64)[raw]
    keep = synchronise_sides(raw, mirrored, source_dist, target_dist, cap=RAW_SYNC_CAP)
    majority, minority = np.where(keep, raw, mirrored), np.where(keep, mirrored, raw)
    consistency = tuple(
        float(np.mean(orientation_consistency(source_turn, target_turn, candidate, source_dist)))
        for candidate in (majority, minority)
    )
    return SideCandidates(raw, mirrored, majority, minority, float(keep.mean()), consistency)


def agreeing_side(
    candidates: SideCandidates, reference: np.ndarray, target_dist: np.ndarray
) -> tuple[str, dict[str, float]]:
    """The name of the map of ``candidates`` (:meth:`SideCandidates.maps`) that agrees with
    ``reference`` on the most points, and each map's share of agreeing points.

    When the one-sided maps are poor (the synchronisation splits the points about half and
    half, as on 4 of the 38 dev pairs), the raw matches as made may agree better; the reference
    chooses among all four (measured on the dev pairs, within 0.15: 0.720 from the two
    one-sided maps, 0.725 from the four; docs/nonisometric.md, section 16).

    Parameters
    ----------
    candidates : SideCandidates
    reference : (n,) int64 rows of the target points
        Matches of the same source points made another way (the oriented refinement's seed).
    target_dist : (m, m) float64
    """
    near = RAW_VOTE_RADIUS * float(target_dist.max())
    shares = {name: float(np.mean(target_dist[rows, reference] <= near)) for name, rows in candidates.maps().items()}
    return max(shares, key=lambda name: shares[name]), shares
