"""The ground-truth-free map quality, the bidirectional refinement and the checked refinement."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse.csgraph import dijkstra
from test_correspondence import _bumpy, _permuted

from sirf_viewer.engine.matching.correspondence import (
    CorrespondenceError,
    RefineParams,
    laplacian_eigenpairs,
    map_distortion,
    nearest_points,
    refine_bijective,
)
from sirf_viewer.engine.geometry.geodesic import edge_graph
from sirf_viewer.engine.geometry.mesh import mesh_from_arrays
from sirf_viewer.engine.geometry.sampling import farthest_point_sampling


@pytest.fixture(scope="module")
def bumpy():
    V, F = _bumpy(3)
    mesh = mesh_from_arrays(V, F)
    graph = edge_graph(mesh)
    points = farthest_point_sampling(mesh, 120, seed=0)
    dist = dijkstra(graph, directed=False, indices=points)[:, points]
    return V, F, graph, points, 0.5 * (dist + dist.T)


def test_distortion_is_zero_for_the_identity_and_scale_free(bumpy):
    *_, dist = bumpy
    same = np.arange(dist.shape[0])
    assert map_distortion(dist, dist, same) == pytest.approx(0.0, abs=1e-12)
    assert map_distortion(dist, 3.0 * dist, same) == pytest.approx(0.0, abs=1e-12)


def test_distortion_grows_with_the_share_of_wrong_matches(bumpy):
    *_, dist = bumpy
    rng = np.random.default_rng(0)
    n = dist.shape[0]
    values = []
    for share in (0.0, 0.1, 0.3, 0.6):
        matched = np.arange(n)
        wrong = rng.random(n) < share
        matched[wrong] = rng.integers(0, n, int(wrong.sum()))
        values.append(map_distortion(dist, dist, matched))
        values.append(map_distortion(dist, dist, matched, local=0.2))
    assert values[0] == values[1] == 0.0
    assert all(b > a for a, b in zip(values[0::2], values[2::2]))  # global
    assert all(b > a for a, b in zip(values[1::2], values[3::2]))  # local


def test_distortion_checks_its_inputs(bumpy):
    *_, dist = bumpy
    with pytest.raises(CorrespondenceError):
        map_distortion(dist, dist, np.arange(5))
    with pytest.raises(CorrespondenceError):
        map_distortion(dist, dist, np.arange(dist.shape[0]), local=1e-9)


def test_nearest_points_is_the_graph_voronoi_cell(bumpy):
    V, _, graph, points, _ = bumpy
    near = nearest_points(graph, points)
    full = dijkstra(graph, directed=False, indices=points)  # (m, n)
    assert near.shape == (V.shape[0],)
    assert np.array_equal(near[points], np.arange(points.size))
    chosen = full[near, np.arange(V.shape[0])]
    np.testing.assert_allclose(chosen, full.min(axis=0))


@pytest.fixture(scope="module")
def permuted_pair():
    V, F = _bumpy(3)
    V2, F2, perm = _permuted(V, F)
    _, basis_s, mass_s = laplacian_eigenpairs(V, F, 40)
    _, basis_t, mass_t = laplacian_eigenpairs(V2, F2, 40)
    return V, basis_s, mass_s, basis_t, mass_t, np.argsort(perm)


def test_bijective_refinement_recovers_both_directions(permuted_pair):
    V, basis_s, mass_s, basis_t, mass_t, truth = permuted_pair
    rng = np.random.default_rng(1)
    seeds = rng.choice(len(V), 150, replace=False)
    targets = truth[seeds].copy()
    wrong = rng.random(150) < 0.2
    targets[wrong] = rng.integers(0, len(V), int(wrong.sum()))
    forward, backward = refine_bijective(
        basis_s, basis_t, seeds, targets, RefineParams(k_init=8, k_final=40), mass_s, mass_t
    )
    inverse = np.argsort(truth)
    assert np.mean(forward == truth) > 0.9
    assert np.mean(backward == inverse) > 0.9
    with pytest.raises(CorrespondenceError):
        refine_bijective(basis_s, basis_t, seeds[:2], targets[:2])


def test_bijectivity_term_keeps_the_maps_inverse(permuted_pair):
    """With the term, forward o backward is the identity on more target vertices than two
    independent ZoomOuts give from the same noisy seeds."""
    V, basis_s, mass_s, basis_t, mass_t, truth = permuted_pair
    rng = np.random.default_rng(3)
    seeds = rng.choice(len(V), 80, replace=False)
    targets = truth[seeds].copy()
    wrong = rng.random(80) < 0.6  # noisy enough that two independent ZoomOuts disagree (0.25 vs 0.92 measured)
    targets[wrong] = rng.integers(0, len(V), int(wrong.sum()))
    params = RefineParams(k_init=12, k_final=30)
    scores = []
    for weight in (0.0, 1.0):
        forward, backward = refine_bijective(basis_s, basis_t, seeds, targets, params, mass_s, mass_t, weight)
        scores.append(np.mean(forward[backward] == np.arange(len(V))))
    assert scores[1] > scores[0] + 0.2, scores


@pytest.fixture(scope="module")
def analysed_pair():
    """A bumpy shape and a vertex-permuted copy, analysed, with exact matches at FPS points."""
    from sirf_viewer.engine.api.shape import ShapeAnalysis
    from sirf_viewer.engine.matching.correspondence import turning_sense
    from sirf_viewer.engine.features.descriptors import AGD_COLUMN

    V, F = _bumpy(3)
    V2, F2, perm = _permuted(V, F)
    source, target = ShapeAnalysis(mesh_from_arrays(V, F)), ShapeAnalysis(mesh_from_arrays(V2, F2))
    truth = np.argsort(perm)  # source vertex -> target vertex
    src_points = farthest_point_sampling(source.mesh, 150, seed=0)
    tgt_points = farthest_point_sampling(target.mesh, 150, seed=1)
    near = nearest_points(target.edge_graph, tgt_points)
    matched = near[truth[src_points]]  # the best seed the target points allow
    d_src, d_tgt = source.point_distances(src_points), target.point_distances(tgt_points)
    turns = [
        turning_sense(s.mesh.vertices, s.mesh.faces, s.vertex_descriptors()[:, AGD_COLUMN], p)
        for s, p in ((source, src_points), (target, tgt_points))
    ]
    return source, target, truth, src_points, tgt_points, matched, d_src, d_tgt, turns


def test_checked_refinement_keeps_a_seed_the_refinement_would_damage(analysed_pair):
    """ZoomOut confined to 2 -> 3 eigenfunctions cannot represent the map and scrambles it: the check
    keeps the seed (extended to every vertex), which is the more accurate map."""
    from sirf_viewer.engine.matching.pipeline import checked_refinement, refined_candidates

    source, target, truth, src_points, tgt_points, matched, d_src, d_tgt, (ts, tt) = analysed_pair
    crippled = RefineParams(k_init=2, k_final=3, step=1)
    dense, quality = checked_refinement(
        source, target, src_points, tgt_points, matched, None, d_src, d_tgt, ts, tt, crippled
    )
    assert quality["kept"] == "seed"
    assert set(quality["scores"]) >= {"seed", "zoomout", "zoomout-all"}
    assert all(quality["scores"]["seed"] < v for k, v in quality["scores"].items() if k != "seed")
    seed_map = tgt_points[matched][nearest_points(source.edge_graph, src_points)]
    assert np.array_equal(dense, seed_map)
    # the refinement really was worse, by the ground truth
    damaged = refined_candidates(
        source, target, src_points, tgt_points[matched], matched, None, d_src, ts, tt, crippled, lambda d: 0.0
    )
    geo = target.solver

    def err(m):
        return np.mean([geo.distance(int(t), "heat")[m[v]] for v, t in zip(src_points[::10], truth[src_points[::10]])])

    assert all(err(m) > err(seed_map) for m in damaged.values())


def test_checked_refinement_keeps_a_good_refinement(analysed_pair):
    from sirf_viewer.engine.matching.pipeline import checked_refinement

    source, target, truth, src_points, tgt_points, matched, d_src, d_tgt, (ts, tt) = analysed_pair
    rng = np.random.default_rng(2)
    matched = matched.copy()
    wrong = rng.random(matched.size) < 0.15  # a seed with 15% random matches
    matched[wrong] = rng.integers(0, tgt_points.size, int(wrong.sum()))
    dense, quality = checked_refinement(
        source, target, src_points, tgt_points, matched, None, d_src, d_tgt, ts, tt, RefineParams(k_init=10, k_final=40)
    )
    assert quality["kept"] != "seed"
    assert quality["scores"][quality["kept"]] <= quality["scores"]["seed"]
    assert set(quality["mean_distortion"]) == set(quality["scores"])
    seed_map = tgt_points[matched][nearest_points(source.edge_graph, src_points)]
    assert np.mean(dense == truth) > 0.9 > np.mean(seed_map == truth)


def test_distortion_slack_forgives_snapping_only(bumpy):
    """A map whose true images lie off the points by ``r``: with the snapping distance as slack it
    costs less than without, never below 0, and zero slack changes nothing."""
    *_, dist = bumpy
    rng = np.random.default_rng(5)
    n = dist.shape[0]
    matched = np.arange(n)
    wrong = rng.random(n) < 0.3
    matched[wrong] = rng.integers(0, n, int(wrong.sum()))
    plain = map_distortion(dist, dist, matched)
    assert map_distortion(dist, dist, matched, slack=np.zeros(n)) == pytest.approx(plain)
    small = map_distortion(dist, dist, matched, slack=np.full(n, 0.01 * dist.max()))
    assert 0.0 < small < plain
    assert map_distortion(dist, dist, matched, slack=np.full(n, dist.max())) == 0.0


def test_gross_distortion_ignores_small_errors_and_counts_wrong_matches(bumpy):
    """A map off by one point everywhere (small errors) has no gross share but a mean
    distortion; a map exact except for 10% random matches has a gross share."""
    from sirf_viewer.engine.matching.correspondence import gross_distortion

    *_, dist = bumpy
    n = dist.shape[0]
    same = np.arange(n)
    assert gross_distortion(dist, dist, same, 0.1) == 0.0
    assert gross_distortion(dist, 2.5 * dist, same, 0.1) == 0.0  # scale free
    nearest = np.argsort(dist, axis=1)[:, 1]  # every point sent to its nearest other point
    # a pair's distance changes by at most the two moves (triangle inequality)
    threshold = 2.0 * dist[same, nearest].max() / dist.max() * 1.001
    assert threshold < 0.5
    assert map_distortion(dist, dist, nearest) > 0.0
    assert gross_distortion(dist, dist, nearest, threshold) == 0.0
    rng = np.random.default_rng(4)
    shares = []
    for share in (0.1, 0.3, 0.6):
        matched = same.copy()
        wrong = rng.random(n) < share
        matched[wrong] = rng.integers(0, n, int(wrong.sum()))
        shares.append(gross_distortion(dist, dist, matched, threshold))
    assert 0.0 < shares[0] < shares[1] < shares[2] <= 1.0
    with pytest.raises(CorrespondenceError):
        gross_distortion(dist, dist, same, 0.0)
    with pytest.raises(CorrespondenceError):
        gross_distortion(dist, dist, same[:5], 0.1)


def test_choose_map_prefers_plain_zoomout_and_keeps_the_seed_only_when_better():
    from sirf_viewer.engine.matching.map_quality import PLAIN_MARGIN, SEED_MARGIN, choose_map

    # equal gross shares: the finer share decides, plain ZoomOut within the margin
    fine = {"seed": 0.5, "zoomout": 0.2, "zoomout-all": 0.2 - 0.5 * PLAIN_MARGIN}
    assert choose_map({"seed": 0.0, "zoomout": 0.0, "zoomout-all": 0.0}, fine) == "zoomout"
    fine["zoomout-all"] = 0.2 - 2 * PLAIN_MARGIN
    assert choose_map({"seed": 0.0, "zoomout": 0.0, "zoomout-all": 0.0}, fine) == "zoomout-all"
    # a lower gross share wins whatever the finer one says
    assert choose_map({"seed": 0.5, "zoomout": 0.3, "zoomout-all": 0.2, "reoriented": 0.1}) == "reoriented"
    # the seed only when lower than the refined map that would be kept, by more than the margin
    assert choose_map({"seed": 0.2 - 0.5 * SEED_MARGIN, "zoomout": 0.2, "zoomout-all": 0.3}) == "zoomout"
    assert choose_map({"seed": 0.2 - 2 * SEED_MARGIN, "zoomout": 0.2, "zoomout-all": 0.3}) == "seed"
    assert choose_map({"seed": 0.1}) == "seed"
    rng = np.random.default_rng(0)
    names = ("seed", "zoomout", "zoomout-all", "reoriented")
    for _ in range(300):  # never a kept map the criterion rates worse than the seed or the best refined map
        scores = dict(zip(names, rng.random(4).round(1) + rng.integers(0, 2, 4) * 0.001))
        fine = dict(zip(names, rng.random(4).round(2)))
        kept = choose_map(scores, fine)
        assert scores[kept] <= scores["seed"] + SEED_MARGIN
        assert scores[kept] == min(v for k, v in scores.items() if k != "seed") or kept == "seed"
