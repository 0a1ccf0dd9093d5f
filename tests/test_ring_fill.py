"""fill_failed_rings: failed outer rings take the values of the nearest valid inner ring."""

import numpy as np

from sirf_viewer.engine.rings.iso_rings import fill_failed_rings


def test_failed_rings_copy_the_nearest_valid_inner_ring():
    rng = np.random.default_rng(0)
    desc = rng.random((4, 4, 80, 8))
    desc[0, 3] = np.nan  # outer ring wrapped
    desc[1, 2:] = np.nan  # two outer rings
    desc[2, 0] = np.nan  # the first ring failed: nothing inside to copy
    filled, n_filled = fill_failed_rings(desc)
    np.testing.assert_array_equal(n_filled, [1, 2, 0, 0])
    np.testing.assert_array_equal(filled[0, 3], desc[0, 2])
    np.testing.assert_array_equal(filled[1, 2], desc[1, 1])
    np.testing.assert_array_equal(filled[1, 3], desc[1, 1])
    assert np.isnan(filled[2, 0]).all()
    np.testing.assert_array_equal(filled[3], desc[3])
    assert np.isnan(desc[0, 3]).all(), "the input must not be modified"
