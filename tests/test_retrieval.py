"""SS-BoF, vocabularies and soft assignments on small synthetic inputs."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from sirf_viewer.engine.retrieval import (
    RetrievalInputError, bag_of_features, l2_distance_matrix, learn_vocabulary, point_distances,
    pooled_codes, soft_assignment, spatial_kernel, ss_bof,
)


def random_theta(rng, n_points, n_words):
    T = rng.random((n_points, n_words))
    return T / T.sum(axis=1, keepdims=True)


def random_distances(rng, n_points):
    X = rng.random((n_points, 3))
    return cdist(X, X)


def test_ss_bof_is_the_pair_sum():
    rng = np.random.default_rng(1)
    T, D = random_theta(rng, 7, 4), random_distances(rng, 7)
    F = np.zeros((4, 4))
    for i in range(7):
        for j in range(7):
            F += np.outer(T[i], T[j]) * np.exp(-D[i, j] ** 2 / 0.3 ** 2)
    F /= F.sum()
    vec = ss_bof(T, D, sigma=0.3, normalise="sum")
    rows, cols = np.triu_indices(4)
    assert np.allclose(vec[rows == cols], np.diag(F))
    assert np.allclose(vec[rows != cols], np.sqrt(2) * F[rows[rows != cols], cols[rows != cols]])
    assert np.linalg.norm(vec) == pytest.approx(np.linalg.norm(F))  # Frobenius norm kept
    assert np.linalg.norm(ss_bof(T, D, sigma=0.3)) == pytest.approx(1.0)


def test_ss_bof_ignores_point_order_and_count():
    rng = np.random.default_rng(2)
    T, D = random_theta(rng, 20, 5), random_distances(rng, 20)
    base = ss_bof(T, D, sigma=0.2)
    perm = rng.permutation(20)
    assert np.allclose(ss_bof(T[perm], D[np.ix_(perm, perm)], sigma=0.2), base)
    twice = np.r_[np.arange(20), np.arange(20)]  # every point sampled twice
    assert np.allclose(ss_bof(T[twice], D[np.ix_(twice, twice)], sigma=0.2), base)
    # a wide kernel forgets space: F -> outer product of the bag of features
    wide = ss_bof(T, D, sigma=1e6, normalise="sum")
    bof = bag_of_features(T)
    rows, cols = np.triu_indices(5)
    assert np.allclose(wide[rows == cols], bof ** 2)


def test_ss_bof_sees_spatial_arrangement():
    # same words, different layout: word 0 next to word 1 vs far from it
    T = np.eye(2)[[0, 1, 0, 1]]
    near = np.array([[0, .01, 1, 1], [.01, 0, 1, 1], [1, 1, 0, .01], [1, 1, .01, 0]])
    T_far = np.eye(2)[[0, 0, 1, 1]]
    a, b = ss_bof(T, near, 0.1), ss_bof(T_far, near, 0.1)
    assert np.allclose(bag_of_features(T), bag_of_features(T_far))
    assert np.linalg.norm(a - b) > 0.5


def test_pooled_codes_are_shift_invariant_word_distributions():
    rng = np.random.default_rng(3)
    codes = rng.normal(size=(6, 2, 3, 10)) * (rng.random((6, 2, 3, 10)) < 0.3)
    codes[4] = 0.0  # a point with no active basis
    theta = pooled_codes(codes)
    assert theta.shape == (6, 6)
    assert np.allclose(theta.sum(axis=1), [1, 1, 1, 1, 0, 1])
    assert np.allclose(pooled_codes(np.roll(codes, 4, axis=3)), theta)
    assert (theta >= 0).all()
    # word index = dim * n_bases + basis
    one = np.zeros((1, 2, 3, 10))
    one[0, 1, 2, 5] = -2.0
    assert np.argmax(pooled_codes(one)[0]) == 1 * 3 + 2
    # invalid or NaN points get zero rows
    codes[1, 0, 0, 0] = np.nan
    theta = pooled_codes(codes, valid=np.array([True, True, False, True, True, True]))
    assert np.allclose(theta.sum(axis=1), [1, 0, 0, 1, 0, 1])
    with pytest.raises(RetrievalInputError):
        pooled_codes(codes[0])


def test_vocabulary_recovers_blobs_and_is_seeded():
    rng = np.random.default_rng(4)
    centres = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0]], float)
    X = np.concatenate([c + 0.3 * rng.normal(size=(50, 3)) for c in centres])
    X[0] = np.nan  # dropped
    vocab = learn_vocabulary(X, n_words=3, seed=7)
    again = learn_vocabulary(X, n_words=3, seed=7)
    assert np.array_equal(vocab.words, again.words)
    found = vocab.words * vocab.scale + vocab.mean
    assert cdist(centres, found).min(axis=1).max() < 0.5
    theta = soft_assignment(X, vocab)
    assert np.allclose(theta[1:].sum(axis=1), 1.0) and np.allclose(theta[0], 0.0)
    # each point's strongest word is its blob's word
    blob = np.repeat(np.arange(3), 50)
    word_of_blob = np.argmin(cdist(centres, found), axis=1)
    assert (np.argmax(theta[1:], axis=1) == word_of_blob[blob[1:]]).all()
    with pytest.raises(RetrievalInputError):
        soft_assignment(X[:, :2], vocab)
    with pytest.raises(RetrievalInputError):
        learn_vocabulary(X[:2], n_words=3)


def test_retrieval_separates_two_synthetic_classes():
    rng = np.random.default_rng(5)
    D = random_distances(rng, 30)
    vectors = []
    for shape in range(6):
        favour = shape % 2  # class 0 favours words 0-1, class 1 words 2-3
        T = random_theta(rng, 30, 4)
        T[:, 2 * favour:2 * favour + 2] += 2.0
        vectors.append(ss_bof(T / T.sum(axis=1, keepdims=True), D, 0.3))
    dist = l2_distance_matrix(np.array(vectors))
    assert np.allclose(dist, cdist(vectors, vectors), atol=1e-7)
    same = np.equal.outer(np.arange(6) % 2, np.arange(6) % 2) & ~np.eye(6, dtype=bool)
    assert dist[same].max() < dist[~same & ~np.eye(6, dtype=bool)].min()


def test_point_distances_on_a_sphere(sphere_arrays):
    from sirf_viewer.engine.geodesic import GeodesicSolver
    from sirf_viewer.engine.mesh import mesh_from_arrays

    mesh = mesh_from_arrays(*sphere_arrays)
    points = np.array([0, 5, 100, 2000])
    D = point_distances(GeodesicSolver(mesh), points, diameter=np.pi)
    V = mesh.vertices[points]
    exact = np.arccos(np.clip(V @ V.T, -1, 1)) / np.pi  # great circle / diameter
    assert np.allclose(D, D.T) and np.allclose(np.diag(D), 0, atol=1e-2)
    assert np.abs(D - exact).max() < 0.02


def test_kernel_rejects_bad_sigma():
    with pytest.raises(RetrievalInputError):
        spatial_kernel(np.zeros((2, 2)), 0.0)
    with pytest.raises(RetrievalInputError):
        ss_bof(np.ones((3, 2)), np.zeros((2, 2)))
