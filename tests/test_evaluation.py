"""Geodesic errors, accuracy curves and mirror-forgiven scoring."""

from __future__ import annotations

import numpy as np
import pytest

from sirf_viewer.engine.matching.evaluation import (
    DEFAULT_THRESHOLDS,
    DistanceFields,
    accuracy_curve,
    geodesic_errors,
    mirror_forgiven_errors,
    score_matches,
    summarize,
)
from sirf_viewer.engine.geometry.geodesic import GeodesicSolver
from sirf_viewer.engine.geometry.mesh import mesh_from_arrays

from conftest import icosphere


@pytest.fixture(scope="module")
def sphere_solver():
    V, F = icosphere(3)
    return GeodesicSolver(mesh_from_arrays(V, F))


def test_errors_from_a_distance_matrix_by_hand():
    D = np.array([[0.0, 1.0, 4.0], [1.0, 0.0, 2.0], [4.0, 2.0, 0.0]])
    err = geodesic_errors(D, predicted_tgt=[1, 2, 2], true_tgt=[0, 0, 2], diameter=4.0)
    np.testing.assert_allclose(err, [0.25, 1.0, 0.0])


def test_errors_from_solver_match_fields(sphere_solver):
    rng = np.random.default_rng(1)
    n = sphere_solver.mesh.n_vertices
    true = rng.integers(0, n, 40)
    true[:10] = true[0]  # repeated true vertices share one field
    pred = rng.integers(0, n, 40)
    err = geodesic_errors(sphere_solver, pred, true, diameter=np.pi)
    expected = [sphere_solver.distance(int(t), "heat")[p] / np.pi for p, t in zip(pred, true)]
    np.testing.assert_allclose(err, expected, rtol=1e-5)
    assert np.all(geodesic_errors(sphere_solver, true, true, np.pi) < 1e-6)
    # on the unit sphere the heat-method distance is close to the great-circle angle
    X = sphere_solver.mesh.vertices
    angle = np.arccos(np.clip(np.einsum("ij,ij->i", X[pred], X[true]), -1, 1)) / np.pi
    assert np.max(np.abs(err - angle)) < 0.02


def test_distance_fields_cache_and_callable_agree(sphere_solver):
    fields = DistanceFields(sphere_solver)
    pred, true = np.array([3, 4, 5]), np.array([10, 10, 11])
    a = geodesic_errors(fields, pred, true, 2.0)
    b = geodesic_errors(lambda v: sphere_solver.distance(v, "heat"), pred, true, 2.0)
    np.testing.assert_allclose(a, b, rtol=1e-6)
    assert len(fields._rows) == 2


def test_bad_inputs():
    D = np.zeros((3, 3))
    with pytest.raises(ValueError, match="differ in length"):
        geodesic_errors(D, [0, 1], [0], 1.0)
    with pytest.raises(ValueError, match="diameter"):
        geodesic_errors(D, [0], [0], 0.0)


def test_accuracy_curve_by_hand():
    errors = np.array([0.0, 0.05, 0.1, 0.2, np.nan])
    curve = accuracy_curve(errors, [0.0, 0.05, 0.15, 0.25])
    np.testing.assert_allclose(curve, [0.2, 0.4, 0.6, 0.8])
    full = accuracy_curve(np.random.default_rng(0).random(100) * 0.3)
    assert full.shape == DEFAULT_THRESHOLDS.shape and np.all(np.diff(full) >= 0)
    assert summarize(np.array([0.1, 0.3]))["within"] == 0.5


def test_mirror_forgiven_is_the_smaller_error():
    D = np.array([[0.0, 1.0, 3.0], [1.0, 0.0, 2.0], [3.0, 2.0, 0.0]])
    direct = [0, 0]
    mirror = [2, 1]
    pred = [2, 1]
    err = mirror_forgiven_errors(D, pred, direct, mirror, diameter=3.0)
    np.testing.assert_allclose(err, [0.0, 0.0])
    err = mirror_forgiven_errors(D, [1, 0], direct, mirror, diameter=3.0)
    np.testing.assert_allclose(err, [1 / 3, 0.0])


def test_score_matches_with_ground_truth_pairs():
    D = np.array([[0.0, 1.0, 3.0], [1.0, 0.0, 2.0], [3.0, 2.0, 0.0]])
    gt = (np.array([0, 1, 2]), np.array([0, 1, 2]))
    gt_sym = (np.array([0, 1, 2]), np.array([2, 1, 0]))
    out = score_matches(D, 3.0, np.array([0, 1, 2]), np.array([2, 1, 1]), gt, gt_sym)
    np.testing.assert_allclose(out["errors"], [1.0, 0.0, 2 / 3])
    np.testing.assert_allclose(out["errors_mirror"], [0.0, 0.0, 1 / 3])
    assert out["within"] == pytest.approx(1 / 3)
    assert out["mean_error_mirror"] == pytest.approx(1 / 9)


def test_sparse_ground_truth_is_scored_at_its_points_only(sphere_solver):
    """Ground truth on a tenth of the vertices (the TOSCA non-isometric layout): the scored
    points are exactly the ground-truth points, each taking its own match or that of the
    nearest matched vertex along the edges."""
    from scipy.sparse.csgraph import dijkstra

    from sirf_viewer.engine.matching.evaluation import ground_truth_coverage, matches_at

    n = sphere_solver.mesh.n_vertices
    rng = np.random.default_rng(4)
    gt_src = np.sort(rng.choice(n, n // 10, replace=False))
    gt_tgt = gt_src.copy()  # identity map
    graph = sphere_solver.edge_graph
    assert ground_truth_coverage((gt_src, gt_tgt), n) == pytest.approx(gt_src.size / n)
    matched_src = np.sort(rng.choice(n, n // 3, replace=False))
    exact = score_matches(
        sphere_solver, np.pi, matched_src, matched_src, (gt_src, gt_tgt), (gt_src, gt_tgt), source_graph=graph
    )
    assert exact["scored_at"] == "ground truth"
    assert exact["errors"].size == gt_src.size
    # each ground-truth point took the nearest matched vertex: its error is that graph distance
    near = dijkstra(graph, directed=False, indices=matched_src).min(axis=0)[gt_src] / np.pi
    np.testing.assert_allclose(exact["errors"], near, atol=0.02)
    assert np.all(exact["errors"][np.isin(gt_src, matched_src)] < 1e-6)
    mapped = matches_at(graph, matched_src, matched_src, gt_src)
    assert np.array_equal(mapped[np.isin(gt_src, matched_src)], gt_src[np.isin(gt_src, matched_src)])
    # a dense ground truth keeps the old behaviour: the matched points are scored
    dense = score_matches(
        sphere_solver, np.pi, matched_src, matched_src, (np.arange(n), np.arange(n)), source_graph=graph
    )
    assert dense["scored_at"] == "matches" and dense["errors"].size == matched_src.size
