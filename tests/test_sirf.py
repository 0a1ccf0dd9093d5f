"""SI-RF features: shift invariance, reversal behaviour of the |FFT| and orientation blocks."""

from __future__ import annotations

import numpy as np
import pytest

from sirf_viewer.engine.coding import sisc
from sirf_viewer.engine.coding.sirf import (
    RECOMMENDED,
    SirfError,
    SirfOptions,
    code_spectra,
    feature_dimension,
    orientation_features,
    sirf_features,
)


@pytest.fixture(scope="module")
def codes() -> np.ndarray:
    rng = np.random.default_rng(0)
    c = rng.standard_normal((5, 3, 4, 20)).astype(np.float32)
    c[np.abs(c) < 1.0] = 0.0  # sparse like real codes
    return c


def test_paper_feature_size_and_shift_invariance(codes):
    f = sirf_features(codes)
    assert f.shape == (5, 3 * 4 * 11) and f.dtype == np.float32
    assert f.shape[1] == feature_dimension(3, 4, 20)
    for shift in (1, 6, 13):
        np.testing.assert_allclose(sirf_features(np.roll(codes, shift, axis=-1)), f, atol=1e-5)
    # first block is |FFT| of one code map
    np.testing.assert_allclose(f[0, :11], np.abs(np.fft.rfft(codes[0, 0, 0])), rtol=1e-5, atol=1e-6)


def test_reduced_variants_have_the_documented_size(codes):
    for opts in (SirfOptions(n_freq=4), SirfOptions(n_freq=9, pool=2), SirfOptions(power=0.5, block_normalise=True)):
        f = sirf_features(codes, opts)
        assert f.shape[1] == feature_dimension(3, 4, 20, opts)
        np.testing.assert_allclose(sirf_features(np.roll(codes, 3, axis=-1), opts), f, rtol=1e-4, atol=1e-5)
    blocks = sirf_features(codes, SirfOptions(block_normalise=True)).reshape(5, 3, -1)
    np.testing.assert_allclose(np.linalg.norm(blocks, axis=2), 1.0, rtol=1e-5)
    with pytest.raises(SirfError, match="n_freq"):
        sirf_features(codes, SirfOptions(n_freq=12))


def test_reversal_keeps_paper_feature_but_flips_orientation_terms(codes):
    rng = np.random.default_rng(1)
    rings = rng.standard_normal((5, 2, 20, 3))
    reversed_rings = np.roll(rings[:, :, ::-1], 1, axis=2)  # s[k] -> s[-k]
    reversed_codes = np.roll(codes[..., ::-1], 4, axis=-1)  # reversed, any start point
    opts = SirfOptions(orientation_weight=1.0, orientation_freqs=2)
    f = sirf_features(codes, opts, ring_descriptors=rings)
    g = sirf_features(reversed_codes, opts, ring_descriptors=reversed_rings)
    n_mag = feature_dimension(3, 4, 20)
    np.testing.assert_allclose(g[:, :n_mag], f[:, :n_mag], atol=1e-5)  # paper part: blind to it
    np.testing.assert_allclose(g[:, n_mag:], -f[:, n_mag:], atol=1e-5)  # orientation part: negated
    assert np.abs(f[:, n_mag:]).max() > 0.05
    # and from codes alone (rings rebuilt with a dictionary): flipping the codes changes it
    atoms = rng.standard_normal((3, 4, 5, 2))
    d = sisc.Dictionary(
        atoms=atoms / np.linalg.norm(atoms.reshape(3, 4, -1), axis=2)[..., None, None],
        lam=0.1,
        n_samples=20,
        mean=np.zeros(3),
        scale=np.ones(3),
        rho=2.0,
    )
    f = sirf_features(codes, opts, dictionary=d)
    g = sirf_features(codes[..., ::-1], opts, dictionary=d)
    np.testing.assert_allclose(g[:, :n_mag], f[:, :n_mag], atol=1e-5)
    assert np.abs(g[:, n_mag:] - f[:, n_mag:]).max() > 0.05


def test_orientation_features_are_shift_invariant():
    rng = np.random.default_rng(2)
    rings = rng.standard_normal((4, 3, 16, 4))
    o = orientation_features(rings, 3)
    assert o.shape == (4, 6 * 3)
    np.testing.assert_allclose(orientation_features(np.roll(rings, 5, axis=2), 3), o, atol=1e-6)
    np.testing.assert_allclose(orientation_features(3.0 * rings + 1.0, 3), o, rtol=1e-5, atol=1e-6)  # scale-free
    # a mirror-symmetric pattern (even in k) has no handedness
    k = np.arange(16)
    even = np.stack([np.cos(2 * np.pi * k / 16), np.cos(4 * np.pi * k / 16)], -1)[None, None]
    np.testing.assert_allclose(orientation_features(even, 2), 0.0, atol=1e-9)


def test_recommended_options_need_rings_or_dictionary(codes):
    with pytest.raises(SirfError, match="dictionary"):
        sirf_features(codes, RECOMMENDED)


def test_code_spectra_are_the_first_rfft_coefficients(codes):
    for n_freq in (1, 4, 11):
        np.testing.assert_allclose(
            code_spectra(codes, n_freq), np.fft.rfft(codes.astype(np.float64))[..., :n_freq], rtol=1e-5, atol=1e-5
        )


def test_orientation_terms_from_codes_are_those_of_the_rebuilt_rings(codes):
    """The shortcut in the frequency domain gives what the rings rebuilt by ``sisc.reconstruct`` give."""
    rng = np.random.default_rng(3)
    atoms = rng.standard_normal((3, 4, 5, 2))
    d = sisc.Dictionary(
        atoms=atoms / np.linalg.norm(atoms.reshape(3, 4, -1), axis=2)[..., None, None],
        lam=0.1,
        n_samples=20,
        mean=np.array([1.0, -2.0, 0.5]),
        scale=np.array([0.5, 2.0, 3.0]),
        rho=2.0,
    )
    for opts in (RECOMMENDED, SirfOptions(n_freq=2, orientation_weight=1.0, orientation_freqs=3)):
        from_codes = sirf_features(codes, opts, dictionary=d)
        from_rings = sirf_features(codes, opts, ring_descriptors=sisc.reconstruct(d, codes))
        np.testing.assert_allclose(from_codes, from_rings, rtol=1e-5, atol=1e-6)
        assert np.abs(from_codes[:, -6:]).max() > 0.01
