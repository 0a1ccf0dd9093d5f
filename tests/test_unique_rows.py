"""``ops.unique_rows`` gives exactly what ``numpy.unique(axis=0)`` gives (mesh cleaning relies on it)."""

import numpy as np
import pytest

from sirf_viewer.engine.geometry.ops import unique_rows


def _random_rows(rng: np.random.Generator, trial: int) -> np.ndarray:
    n, k = int(rng.integers(0, 300)), int(rng.integers(1, 4))
    if trial % 3 == 0:
        return rng.integers(0, 6, (n, k))
    if trial % 3 == 1:
        return rng.integers(-3, 3, (n, k))  # negative ints: the lexsort path
    return rng.choice(np.array([0.0, -0.0, 1.5, 2.0, -3.0]), (n, k))  # -0.0 equals 0.0


@pytest.mark.parametrize("trial", range(60))
def test_unique_rows_matches_numpy(trial: int) -> None:
    rows = _random_rows(np.random.default_rng(trial), trial)
    expected = np.unique(rows, axis=0, return_index=True, return_inverse=True, return_counts=True)
    got = unique_rows(rows, return_index=True, return_inverse=True, return_counts=True)
    for want, have in zip(expected, got):
        np.testing.assert_array_equal(np.asarray(want).reshape(have.shape), have)


def test_unique_rows_alone_returns_the_rows() -> None:
    rows = np.array([[2, 1], [0, 5], [2, 1]])
    np.testing.assert_array_equal(unique_rows(rows), [[0, 5], [2, 1]])


def test_unique_rows_refuses_one_dimension() -> None:
    with pytest.raises(ValueError, match="2-D"):
        unique_rows(np.arange(4))
