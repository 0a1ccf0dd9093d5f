"""Correspondence on synthetic cases whose answer is known."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from sirf_viewer.engine.matching.correspondence import (
    CorrespondenceError,
    RefineParams,
    SpectralParams,
    laplacian_eigenpairs,
    reassign_by_anchors,
    match_raw,
    match_spectral,
    nearest_features,
    refine_dense,
    turning_sense,
)

from conftest import icosphere


def _bumpy(subdivisions: int = 3):
    """An asymmetric closed surface: an icosphere stretched and bumped (no intrinsic symmetry)."""
    V, F = icosphere(subdivisions)
    V = V * np.array([1.4, 1.0, 0.7])
    V = V * (1.0 + 0.25 * np.exp(-8 * np.sum((V - [1.0, 0.5, 0.2]) ** 2, axis=1)))[:, None]
    V = V * (1.0 + 0.15 * np.exp(-6 * np.sum((V - [-0.3, -0.8, 0.4]) ** 2, axis=1)))[:, None]
    return V, F


def _permuted(V, F, seed=0):
    perm = np.random.default_rng(seed).permutation(len(V))  # new vertex k is old vertex perm[k]
    inverse = np.argsort(perm)
    return V[perm], inverse[F], perm


@pytest.mark.parametrize("dim", [5, 40])
def test_raw_recovers_a_permutation(dim):
    rng = np.random.default_rng(dim)
    features = rng.standard_normal((300, dim))
    perm = rng.permutation(300)
    matched = match_raw(features, features[perm])
    assert np.array_equal(perm[matched], np.arange(300))


def test_nearest_features_kdtree_and_brute_force_agree():
    rng = np.random.default_rng(3)
    src, tgt = rng.standard_normal((50, 20)), rng.standard_normal((80, 20))
    idx, dist = nearest_features(src, tgt, k=4)  # brute force (D >= 16)
    full = np.linalg.norm(src[:, None] - tgt[None], axis=2)
    np.testing.assert_array_equal(idx, np.argsort(full, axis=1)[:, :4])
    np.testing.assert_allclose(dist, np.sort(full, axis=1)[:, :4], rtol=1e-6)
    idx2, _ = nearest_features(src[:, :5], tgt[:, :5], k=4)  # KD-tree
    np.testing.assert_array_equal(
        idx2, np.argsort(np.linalg.norm(src[:, None, :5] - tgt[None, :, :5], axis=2), axis=1)[:, :4]
    )


@pytest.mark.parametrize("k", [1, 3])
def test_brute_force_gives_the_bits_of_the_plain_formula(k):
    """The maps are bit-for-bit those of ``target_sq - 2 * (block @ target.T)`` per block (the
    search folds the -2 into the target, which is exact, and adds in place)."""
    rng = np.random.default_rng(5)
    src = rng.standard_normal((300, 40)).astype(np.float32)
    tgt = rng.standard_normal((500, 40)).astype(np.float32)
    idx, dist = nearest_features(src, tgt, k=k, chunk=64)
    tgt_sq = np.einsum("ij,ij->i", tgt, tgt)
    for start in range(0, 300, 64):
        block = src[start : start + 64]
        d2 = tgt_sq[None, :] - 2.0 * (block @ tgt.T)
        order = np.argsort(d2, axis=1, kind="stable")[:, :k]
        vals = np.take_along_axis(d2, order, axis=1)
        np.testing.assert_array_equal(np.take_along_axis(d2, idx[start : start + 64], axis=1), vals)
        block_sq = np.einsum("ij,ij->i", block, block)[:, None]
        np.testing.assert_array_equal(dist[start : start + 64], np.sqrt(np.maximum(vals + block_sq, 0.0)))


def test_features_must_fit():
    with pytest.raises(CorrespondenceError):
        match_raw(np.zeros((3, 2)), np.zeros((3, 4)))
    with pytest.raises(CorrespondenceError):
        match_raw(np.full((3, 2), np.nan), np.zeros((3, 2)))


def _shuffled_pair(seed: int, n: int, noise: float):
    """Random points in a box and a shuffled copy: (noisy source features, target features,
    source distances, target distances, truth) with source i -> target truth[i]."""
    rng = np.random.default_rng(seed)
    X = rng.random((n, 3)) * [3.0, 2.0, 1.0]
    perm = rng.permutation(n)
    D = np.linalg.norm(X[:, None] - X[None], axis=2)
    features = rng.standard_normal((n, 4))
    noisy = features + noise * rng.standard_normal((n, 4))  # raw nearest neighbour often wrong
    return noisy, features[perm], D, D[np.ix_(perm, perm)], np.argsort(perm)


def test_spectral_repairs_corrupted_candidates():
    noisy, target, D, D_t, truth = _shuffled_pair(7, 120, 0.6)
    raw = match_raw(noisy, target)
    result = match_spectral(noisy, target, D, D_t, SpectralParams(n_candidates=8, sigma=0.02, reassign_rounds=0))
    candidates, _ = nearest_features(noisy, target, k=8)
    reachable = (candidates == truth[:, None]).any(axis=1)  # truth among the candidates
    raw_ok = np.mean(raw == truth)
    assert raw_ok < 0.5 and reachable.mean() > 0.7
    assert np.mean(result.target[reachable] == truth[reachable]) > 0.97
    assert np.mean(result.target == truth) > raw_ok + 0.3
    greedy = result.confidence > 0  # the one-to-one greedy choices
    assert len(set(result.target[greedy].tolist())) == int(greedy.sum())


def test_reassignment_settles_a_mirror_from_anchors():
    """A left/right symmetric point set: candidates are each point and its mirror image, in a
    random order; anchors on both sides (correct) pick the true one for every off-plane point."""
    rng = np.random.default_rng(3)
    half = rng.random((60, 3)) * [1.0, 2.0, 1.5] + [0.2, 0.0, 0.0]
    X = np.concatenate([half, half * [-1.0, 1.0, 1.0]])  # i and i + 60 mirror each other
    D = np.linalg.norm(X[:, None] - X[None], axis=2)
    D /= D.max()
    n = X.shape[0]
    mirror = np.r_[np.arange(60, 120), np.arange(60)]
    cand = np.column_stack([np.arange(n), mirror])
    swap = rng.random(n) < 0.5
    cand[swap] = cand[swap][:, ::-1]
    anchors = rng.choice(n, 20, replace=False)
    chosen = reassign_by_anchors(cand, D, D, anchors, anchors, sigma=0.02)
    assert np.array_equal(chosen, np.arange(n))
    flipped = reassign_by_anchors(cand, D, D, anchors, mirror[anchors], sigma=0.02)
    assert np.array_equal(flipped, mirror)  # it follows the anchors


def test_spectral_reassignment_beats_plain_lh05():
    noisy, target, D, D_t, truth = _shuffled_pair(11, 150, 0.7)
    args = (noisy, target, D, D_t)
    plain = match_spectral(*args, SpectralParams(n_candidates=8, sigma=0.02, reassign_rounds=0)).target
    again = match_spectral(*args, SpectralParams(n_candidates=8, sigma=0.02, reassign_candidates=20)).target
    assert np.mean(again == truth) > np.mean(plain == truth)
    candidates, _ = nearest_features(noisy, target, k=20)
    reachable = (candidates == truth[:, None]).any(axis=1)
    assert np.mean(again[reachable] == truth[reachable]) > 0.97


def test_turning_sense_flips_under_a_mirror():
    V, F = _bumpy(2)
    scalar = V[:, 0] + 0.3 * V[:, 1] ** 2
    points = np.arange(0, len(V), 7)
    turn = turning_sense(V, F, scalar, points)
    mirrored = turning_sense(V * [1, 1, -1], F[:, ::-1], scalar, points)
    np.testing.assert_allclose(mirrored, -turn, atol=1e-9)
    assert np.abs(turn).max() <= 1 + 1e-12


@pytest.fixture(scope="module")
def permuted_pair():
    V, F = _bumpy(3)
    V2, F2, perm = _permuted(V, F)
    _, basis_s, mass_s = laplacian_eigenpairs(V, F, 40)
    _, basis_t, _ = laplacian_eigenpairs(V2, F2, 40)
    return V, basis_s, mass_s, basis_t, np.argsort(perm)


def test_refined_recovers_the_dense_permuted_map(permuted_pair):
    V, basis_s, mass_s, basis_t, truth = permuted_pair
    rng = np.random.default_rng(0)
    seeds = rng.choice(len(V), 60, replace=False)
    dense = refine_dense(basis_s, basis_t, seeds, truth[seeds], RefineParams(k_init=10, k_final=40), source_mass=mass_s)
    assert dense.shape == (len(V),)
    assert np.mean(dense == truth) > 0.95


def test_refined_tolerates_wrong_seeds(permuted_pair):
    V, basis_s, mass_s, basis_t, truth = permuted_pair
    rng = np.random.default_rng(1)
    seeds = rng.choice(len(V), 150, replace=False)
    targets = truth[seeds].copy()
    wrong = rng.random(150) < 0.2
    targets[wrong] = rng.integers(0, len(V), int(wrong.sum()))
    dense = refine_dense(basis_s, basis_t, seeds, targets, RefineParams(k_init=8, k_final=40), source_mass=mass_s)
    assert np.mean(dense == truth) > 0.9


def test_refined_with_subsampled_targets(permuted_pair):
    """ZoomOut iterating onto a random third of the target still recovers the map (the final
    map searches all target vertices), and a limit above the mesh size changes nothing."""
    V, basis_s, mass_s, basis_t, truth = permuted_pair
    seeds = np.random.default_rng(0).choice(len(V), 60, replace=False)
    params = RefineParams(k_init=10, k_final=40)
    full = refine_dense(basis_s, basis_t, seeds, truth[seeds], params, source_mass=mass_s)
    sub = refine_dense(
        basis_s, basis_t, seeds, truth[seeds], replace(params, max_target_samples=len(V) // 3), source_mass=mass_s
    )
    same = refine_dense(
        basis_s, basis_t, seeds, truth[seeds], replace(params, max_target_samples=len(V)), source_mass=mass_s
    )
    assert np.mean(sub == truth) > 0.95
    assert np.array_equal(same, full)


def test_refine_needs_seeds(permuted_pair):
    _, basis_s, _, basis_t, _ = permuted_pair
    with pytest.raises(CorrespondenceError):
        refine_dense(basis_s, basis_t, np.array([0, 1]), np.array([0, 1]))


def test_map_coverage_counts_distinct_targets():
    from sirf_viewer.engine.matching.correspondence import map_coverage

    assert map_coverage(np.array([0, 1, 2, 3]), 4) == 1.0
    assert map_coverage(np.array([0, 0, 2, 2]), 4) == 0.5  # a fold halves it
    with pytest.raises(CorrespondenceError):
        map_coverage(np.array([0]), 0)


def test_self_match_with_excluded_neighbourhood_finds_the_mirror():
    """Matching a symmetric point set to itself: with each point's own neighbourhood excluded,
    symmetric features lead to the mirror image instead of the identity."""
    rng = np.random.default_rng(4)
    half = rng.random((50, 3)) * [1.0, 2.0, 1.5] + [0.3, 0.0, 0.0]
    X = np.concatenate([half, half * [-1.0, 1.0, 1.0]])
    D = np.linalg.norm(X[:, None] - X[None], axis=2)
    features = np.column_stack([np.abs(X[:, 0]), X[:, 1], X[:, 2]])  # the same on both sides
    mirror = np.r_[np.arange(50, 100), np.arange(50)]
    plain = match_spectral(features, features, D, D, SpectralParams(n_candidates=6, sigma=0.02)).target
    assert np.mean(plain == np.arange(100)) > 0.9
    found = match_spectral(
        features, features, D, D, SpectralParams(n_candidates=6, sigma=0.02, exclude_radius=0.05)
    ).target
    assert np.mean(found == mirror) > 0.9
    with pytest.raises(CorrespondenceError, match="same points"):
        match_spectral(features, features[:90], D, D[:90, :90], SpectralParams(exclude_radius=0.05))


def test_symmetric_affinity_is_the_coo_matrix_element_for_element():
    """The in-place affinity build gives the csr arrays the coo conversion gives, for the blocks
    match_spectral makes and for entries in another order (the fallback)."""
    import scipy.sparse as sp

    from sirf_viewer.engine.matching import correspondence as corr

    rng = np.random.default_rng(4)
    n, k = 60, 4
    ds = rng.random((n, n))
    ds = (ds + ds.T) / 2
    np.fill_diagonal(ds, 0.0)
    cand = np.argsort(rng.random((n, n)), axis=1)[:, :k]
    turn = rng.uniform(-1, 1, (n, n))
    pairs = corr._source_pairs(ds, 6, 4, 0)
    params = corr.SpectralParams(n_candidates=k, sigma=0.3)
    diagonal = rng.random(n * k)

    def reference(blocks):
        rows, cols, vals = (np.concatenate(part) for part in zip(*blocks))
        d = np.arange(n * k, dtype=rows.dtype)
        return sp.coo_matrix(
            (np.r_[vals, vals, diagonal], (np.r_[rows, cols, d], np.r_[cols, rows, d])), shape=(n * k, n * k)
        ).tocsr()

    old_block = corr.PAIR_BLOCK
    try:
        corr.PAIR_BLOCK = 37  # several blocks
        blocks = list(corr._pair_affinity_blocks(pairs, cand, ds, ds, params, turn, turn))
    finally:
        corr.PAIR_BLOCK = old_block
    assert len(blocks) > 3 and sum(b[0].size for b in blocks) > 1000
    shuffled = [tuple(part[::-1] for part in block) for block in blocks[::-1]]  # columns decrease in rows
    for case in (blocks, shuffled):
        got, want = corr.symmetric_affinity(case, diagonal), reference(case)
        assert np.array_equal(got.indptr, want.indptr) and np.array_equal(got.indices, want.indices)
        assert got.data.tobytes() == want.data.tobytes()
        assert got.has_sorted_indices
