"""Ground-truth-free quality of a dense map between two shapes (issue 14's checked refinement).

* :class:`MapMeasure`: the share of random source point pairs whose edge-graph distance a map
  changes grossly (:func:`~.correspondence.gross_distortion`, at :data:`GROSS_THRESHOLD` and, to
  break ties, :data:`FINE_THRESHOLD`) and the mean distortion; computed once per map.
* :func:`choose_map`: the rule that picks a map among scored candidates (a refined one, the seed
  only when clearly lower).
* :func:`local_orientation`, :func:`mean_orientation`: whether a map keeps the surface's
  orientation (+1) or mirrors it (-1), per source vertex and on average.

:mod:`.pipeline` (the checked refinement, the smoothing, the part flips, the rivals of a kept
seed) judges every candidate map with these; the measurements behind the thresholds are in
docs/nonisometric.md.
"""

from __future__ import annotations

from typing import Optional, Protocol

import numpy as np

from sirf_viewer.engine.geometry.distances import DistanceRowCache, point_distances
from sirf_viewer.engine.geometry.geodesic import GeodesicSolver
from sirf_viewer.engine.geometry.mesh import Mesh
from sirf_viewer.engine.matching.correspondence import gross_distortion, map_distortion, map_orientation


class MeasuredShape(Protocol):
    """What measuring a map asks of a shape (a :class:`~.pipeline.MatchShape` has it)."""

    mesh: Mesh
    solver: GeodesicSolver

    @property
    def vertex_areas(self) -> np.ndarray: ...


def local_orientation(source: MeasuredShape, target: MeasuredShape, dense: np.ndarray) -> np.ndarray:
    """(n_source_vertices,) float64 in [-1, 1]: :func:`~.correspondence.map_orientation` of a
    dense map between the two shapes."""
    return map_orientation(source.mesh.vertices, source.mesh.faces, target.mesh.vertices, target.mesh.faces, dense)


def mean_orientation(source: MeasuredShape, target: MeasuredShape, dense: np.ndarray) -> float:
    """Area-weighted mean over the source of :func:`local_orientation`, in [-1, 1]: +1 for a map
    that keeps the orientation everywhere, -1 for a mirror image."""
    return float(np.average(local_orientation(source, target, dense), weights=source.vertex_areas))


class MapMeasure:
    """The measures :func:`~.pipeline.checked_refinement` judges a dense map by, computed once per map.

    ``MapMeasure(source, target, scales)(dense)`` -> ``(gross share at GROSS_THRESHOLD, at
    FINE_THRESHOLD, mean distortion)`` of a ``(n_source_vertices,) int64`` map, on
    :data:`QUALITY_POINTS` random source vertices (seeded by ``seed``): edge-graph distances
    among them and among their images (one Dijkstra per distinct image, each image's row kept
    for the next maps, :class:`~sirf_viewer.engine.geometry.distances.DistanceRowCache`: the
    candidates of a pair share most images), divided by ``scales``
    ``(source length, target length)`` (:func:`~.correspondence.gross_distortion`,
    :func:`~.correspondence.map_distortion`). The Dijkstra rows run in the worker processes when
    those are in use (the same values; at 80k vertices 14 s instead of 25 s for the probe and two
    maps, docs/speed.md "Session 9").
    """

    def __init__(self, source: MeasuredShape, target: MeasuredShape, scales: tuple[float, float], seed: int = 0):
        n = source.mesh.n_vertices
        self.probe = np.sort(np.random.default_rng(seed).choice(n, min(QUALITY_POINTS, n), replace=False))
        self.source_dist = point_distances(source.solver, self.probe)
        self.target, self.scales = target, scales
        self._target_distances = DistanceRowCache(target.solver)
        self._measured: dict[bytes, tuple[float, float, float]] = {}

    def __call__(self, dense: np.ndarray) -> tuple[float, float, float]:
        images = np.asarray(dense, dtype=np.int64)[self.probe]
        key = images.tobytes()
        if key not in self._measured:
            distinct, rows = np.unique(images, return_inverse=True)
            dt, rows = self._target_distances(distinct), rows.reshape(-1)
            ds, scales = self.source_dist, self.scales
            self._measured[key] = (
                gross_distortion(ds, dt, rows, GROSS_THRESHOLD, scales=scales),
                gross_distortion(ds, dt, rows, FINE_THRESHOLD, scales=scales),
                map_distortion(ds, dt, rows, scales=scales),
            )
        return self._measured[key]


def choose_map(scores: dict[str, float], fine: Optional[dict[str, float]] = None) -> str:
    """The name :func:`~.pipeline.checked_refinement` keeps (lower scores are better).

    ``scores``: each candidate's gross-distortion share at :data:`GROSS_THRESHOLD`; ``fine``
    (default: ``scores``): at :data:`FINE_THRESHOLD`, which breaks ties. Of the refined
    candidates (every name but ``"seed"``), the lowest ``(score, fine)``, but ``"zoomout"``
    whenever its score is as low and its fine score within :data:`PLAIN_MARGIN`; ``"seed"``
    instead only when its score is lower than that one's by more than :data:`SEED_MARGIN`.
    Without refined candidates, ``"seed"``.
    """
    fine = scores if fine is None else fine
    refined = [name for name in scores if name != "seed"]
    if not refined:
        return "seed"
    best = min(refined, key=lambda name: (scores[name], fine[name], name != "zoomout"))
    if "zoomout" in scores and scores["zoomout"] <= scores[best] and fine["zoomout"] <= fine[best] + PLAIN_MARGIN:
        best = "zoomout"
    if "seed" in scores and scores["seed"] < scores[best] - SEED_MARGIN:
        return "seed"
    return best


#: Random source vertices (seeded) :func:`~.pipeline.checked_refinement` measures on: one edge-graph
#: Dijkstra per distinct image of a map (~0.3 s per candidate at 5k)
QUALITY_POINTS = 300

#: A pair's distance changed by more than this fraction of the sparse points' largest distance
#: counts as grossly distorted (:func:`~.correspondence.gross_distortion`). At 0.1 the intrinsic
#: non-isometry of TOSCA poses already counts (dog0 -> dog6: 6-7% of the pairs for every map,
#: the seed lowest although ZoomOut is better by the ground truth); at 0.2 right maps of TOSCA
#: pairs score ~0 and wrong limbs still count (docs/nonisometric.md)
GROSS_THRESHOLD = 0.2

#: The finer threshold that breaks ties between refined candidates (often all 0 at 0.2 on
#: near-isometric pairs)
FINE_THRESHOLD = 0.1

#: Another refined candidate replaces plain ZoomOut only when its fine share is lower by more
#: than this (TOSCA isometric: ~0.0002-0.005 for right maps)
PLAIN_MARGIN = 0.001

#: The seed replaces the refined map only when its share is lower by more than this (~90 of the
#: 44850 probe pairs)
SEED_MARGIN = 0.002

#: What :func:`~.pipeline.checked_refinement` measures (reported in ``MatchResult.quality``)
QUALITY_CRITERION = (
    "gross distortion: share of pairs of 300 random source vertices whose edge-graph distance the "
    "map changes by more than 0.2 of the sparse points' largest distance (ties: 0.1); lower is "
    "better; plain zoomout unless another refined map is lower, the seed only when lower by "
    "more than 0.002"
)
