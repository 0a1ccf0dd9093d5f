"""The Dirichlet-smoothed ZoomOut after the refinement (engine/matching/smoothing.py)."""

from __future__ import annotations

import numpy as np
import pytest
from test_correspondence import _bumpy, _permuted

from sirf_viewer.engine.geometry.mesh import mesh_from_arrays
from sirf_viewer.engine.matching.correspondence import CorrespondenceError
from sirf_viewer.engine.matching.smoothing import SmoothParams, smoothed_map

PARAMS = SmoothParams(k=40)


@pytest.fixture(scope="module")
def pair():
    """A bumpy shape, a vertex-permuted copy (both analysed) and the true map between them."""
    from sirf_viewer.engine.api.shape import ShapeAnalysis

    V, F = _bumpy(3)
    V2, F2, perm = _permuted(V, F)
    source, target = ShapeAnalysis(mesh_from_arrays(V, F)), ShapeAnalysis(mesh_from_arrays(V2, F2))
    return source, target, np.argsort(perm)


def _smooth(source, target, mapping, params=PARAMS, positions=None):
    _, basis_s = source.eigenpairs(40)
    _, basis_t = target.eigenpairs(40)
    positions = target.mesh.vertices if positions is None else positions
    laplacians = (source.laplacian()[0], target.laplacian()[0])
    areas = (source.vertex_areas, target.vertex_areas)
    return smoothed_map(basis_s, basis_t, *laplacians, *areas, positions, mapping, params)


def _mean_error(target, mapping, truth):
    """Mean geodesic error of a map, as a fraction of the target's diameter (every 7th vertex)."""
    rows = np.arange(0, truth.size, 7)
    return np.mean([target.solver.distance(int(truth[v]), "heat")[mapping[v]] for v in rows]) / target.diameter


def _scattered_errors(truth, share, seed):
    """The true map with ``share`` of the vertices sent to random vertices."""
    rng = np.random.default_rng(seed)
    noisy = truth.copy()
    wrong = rng.random(truth.size) < share
    noisy[wrong] = rng.integers(0, truth.size, int(wrong.sum()))
    return noisy


def test_a_right_map_stays_right(pair):
    source, target, truth = pair
    smoothed = _smooth(source, target, truth)
    assert np.mean(smoothed == truth) > 0.9
    assert _mean_error(target, smoothed, truth) < 0.01


def test_scattered_wrong_matches_are_repaired(pair):
    """Isolated wrong matches have neighbours that agree with each other: the smoothed
    coordinates (and the functional map fitted to the mostly right map) pull them back."""
    source, target, truth = pair
    noisy = _scattered_errors(truth, 0.15, seed=1)
    smoothed = _smooth(source, target, noisy)
    assert np.mean(noisy == truth) < 0.9 < np.mean(smoothed == truth)
    assert _mean_error(target, smoothed, truth) < 0.2 * _mean_error(target, noisy, truth)


def test_the_map_does_not_depend_on_the_target_scale_or_position(pair):
    source, target, truth = pair
    noisy = _scattered_errors(truth, 0.15, seed=2)
    moved = 7.0 * target.mesh.vertices + np.array([3.0, -1.0, 2.0])
    # the eigenvectors and areas are those of the unscaled mesh, so scale them the same way
    _, basis_t = target.eigenpairs(40)
    _, basis_s = source.eigenpairs(40)
    as_given = _smooth(source, target, noisy)
    laplacians = (source.laplacian()[0], target.laplacian()[0])
    areas = (source.vertex_areas, 49.0 * target.vertex_areas)
    scaled = smoothed_map(basis_s, basis_t / 7.0, *laplacians, *areas, moved, noisy, PARAMS)
    assert np.mean(scaled == as_given) > 0.99


def test_even_strong_smoothing_keeps_a_right_map_between_isometric_shapes(pair):
    """The smoothed pulled-back coordinates are compared with the target's coordinates smoothed
    by the same filter, which commutes with an isometry: a right map between a shape and its
    permuted copy stays right however strong the smoothing (the paper's comparison with the
    unsmoothed coordinates moves it: a smoothed position lies inside the surface)."""
    source, target, truth = pair
    strong = SmoothParams(stiffness=1.0, weights=(3.0,) * 5, k=40)
    assert np.mean(_smooth(source, target, truth, strong) == truth) > 0.99


def test_smoothing_checks_its_inputs(pair):
    source, target, truth = pair
    with pytest.raises(CorrespondenceError):
        _smooth(source, target, truth[:-1])
    with pytest.raises(CorrespondenceError):
        _smooth(source, target, truth + truth.size)
    for bad in (SmoothParams(weights=(), k=40), SmoothParams(stiffness=0.0, k=40)):
        with pytest.raises(CorrespondenceError):
            _smooth(source, target, truth, bad)


class _Measure:
    """A stand-in for MapMeasure: the gross share is the share of wrong matches (or its opposite)."""

    def __init__(self, truth, reverse=False):
        self.truth, self.reverse = truth, reverse

    def __call__(self, dense):
        wrong = float(np.mean(dense != self.truth))
        share = 1.0 - wrong if self.reverse else wrong
        return share, share, share


def test_checked_smoothing_keeps_the_map_that_distorts_less(pair):
    from sirf_viewer.engine.matching.pipeline import MatchedPoints, checked_smoothing

    source, target, truth = pair
    matched = MatchedPoints(source, target, *(np.zeros(1),) * 6)
    noisy = _scattered_errors(truth, 0.15, seed=4)
    dense, summary = checked_smoothing(matched, noisy, "zoomout", False, _Measure(truth), PARAMS)
    assert summary["ran"] and summary["kept"] and summary["score_after"] < summary["score_before"]
    assert np.mean(dense == truth) > 0.9
    dense, summary = checked_smoothing(matched, noisy, "zoomout", False, _Measure(truth, reverse=True), PARAMS)
    assert summary["ran"] and not summary["kept"]
    assert np.array_equal(dense, noisy)
    dense, summary = checked_smoothing(matched, noisy, "seed", False, _Measure(truth), PARAMS)
    assert summary == {"ran": False, "skipped": "seed kept"} and np.array_equal(dense, noisy)
    dense, summary = checked_smoothing(matched, noisy, "zoomout", True, _Measure(truth), PARAMS)
    assert summary == {"ran": False, "skipped": "near-isometric"} and np.array_equal(dense, noisy)
