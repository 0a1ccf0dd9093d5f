"""The two-level nearest search of big dense maps agrees with the brute force."""

from __future__ import annotations

import numpy as np


def _smooth_embedding(n: int, seed: int) -> np.ndarray:
    """Points of a sphere through 30 smooth functions (like spectral coordinates of a surface)."""
    x = np.random.default_rng(seed).standard_normal((n, 3))
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    W = np.random.default_rng(7).standard_normal((3, 30)) * 1.5
    return np.cos(x @ W).astype(np.float32)


def test_two_level_search_finds_the_nearest_rows():
    from sirf_viewer.engine.matching.correspondence import _nearest_two_level, nearest_features

    reference, query = _smooth_embedding(20000, 1), _smooth_embedding(6000, 2)
    fast = _nearest_two_level(query, reference)
    exact = nearest_features(query, reference, k=1)[0][:, 0]
    assert np.mean(fast == exact) > 0.99
    dist = lambda idx: np.linalg.norm(reference[idx] - query, axis=1)  # noqa: E731
    assert np.max(dist(fast) / np.maximum(dist(exact), 1e-12)) < 1.05


def test_small_maps_stay_exact():
    from sirf_viewer.engine.matching.correspondence import TWO_LEVEL_MIN_REFERENCE, _nearest_embedding, nearest_features

    reference, query = _smooth_embedding(3000, 3), _smooth_embedding(3000, 4)
    assert reference.shape[0] < TWO_LEVEL_MIN_REFERENCE
    np.testing.assert_array_equal(
        _nearest_embedding(query, reference), nearest_features(query, reference, k=1)[0][:, 0]
    )
