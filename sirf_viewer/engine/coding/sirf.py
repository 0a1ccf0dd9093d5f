"""Shift-invariant ring features (SI-RF) from SISC codes (paper section 3.3), and variants.

Paper-literal feature (``SirfOptions(kind="paper")``): for every dimension ``l`` and atom
``j``, ``|FFT(s_lj)|`` over the ring shift axis, all ``n_samples // 2 + 1`` frequencies,
concatenated: 41 x 80 x 8 = 26,240 values per point for the paper's parameters. A circular
shift of the codes multiplies every coefficient by a unit phase, so the magnitudes do not
change (paper eq. 7).

Reductions (``n_freq`` and ``pool``): keep only the first ``n_freq`` frequencies (the
code maps of smooth ring descriptors carry most of their energy in low frequencies), and/or
sum the magnitudes over groups of frequencies.

Orientation-sensitive terms (``orientation_weight > 0``; beyond the paper). ``|FFT|`` is
also invariant to traversing the ring backwards (``s[k] -> s[-k]`` conjugates the spectrum),
so the paper's feature cannot tell a point from its mirror image (left and right hand).
For two ring signals ``a, b`` sharing the same start point, the cross-spectrum
``A(w) conj(B(w))`` is invariant to a common circular shift, and its imaginary part changes
sign when both are traversed backwards. Rings are oriented counter-clockwise about the
surface normal, so ``Im(A conj B)`` measures a handedness: at ``w = 1`` it is
``|A||B| sin(phase difference)``, i.e. whether the angular "direction" of descriptor ``b``
lies counter-clockwise or clockwise of that of descriptor ``a`` around the point. We use
the descriptor rings *reconstructed from the codes* (``sum_j a_j (*) s_j``, which needs the
dictionary) or raw ring descriptors, averaged over the rings, for every pair of channels and
the first ``orientation_freqs`` nonzero frequencies: 28 pairs x 2 frequencies = 56 values.
They are multiplied by ``orientation_weight`` and appended (per point, no batch statistics:
features of one point never depend on the other points).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np


class SirfError(ValueError):
    """Bad input to the SI-RF feature (names the parameter and the problem)."""


@dataclass(frozen=True)
class SirfOptions:
    """How SI-RF is built from codes.

    Attributes
    ----------
    n_freq : int or None
        Frequencies kept (0 .. n_freq - 1); None keeps all ``n_samples // 2 + 1`` (paper).
    pool : int
        Sum |FFT| over groups of ``pool`` consecutive kept frequencies (1: no pooling).
    power : float
        Magnitudes are raised to this power (1: paper; 0.5: square-root normalisation,
        which tames the few very large coefficients).
    block_normalise : bool
        Scale each dimension's block to unit L2 norm (so that every descriptor dimension
        counts the same in distances). Paper: False.
    orientation_weight : float
        Weight of the orientation-sensitive cross-spectrum block (0: paper, none).
    orientation_freqs : int
        Nonzero frequencies used by the cross-spectra.
    """

    n_freq: Optional[int] = None
    pool: int = 1
    power: float = 1.0
    block_normalise: bool = False
    orientation_weight: float = 0.0
    orientation_freqs: int = 2

    @classmethod
    def paper(cls) -> "SirfOptions":
        """The feature of the paper: all frequencies, magnitudes, no orientation terms."""
        return cls()


#: Options chosen by the TOSCA sweep (benchmarks/sweep_sisc.py, q=16, lam=0.1, 3 pairs, raw NN,
#: fraction within 0.15): paper |FFT| (D=26,240) 0.731; 8 frequencies, sqrt, per-dimension
#: L2 blocks (D=5,120) 0.757; 4 frequencies (D=2,560) 0.758; + orientation terms (D=5,176,
#: w = 1, 2) with weight 0.25: 0.802, 0.5: 0.796, 1.0: 0.753, 2.0: 0.702; w = 1 only: 0.793;
#: w <= 3: 0.777; raw rings instead of the reconstruction: 0.800. Mirror matches forgiven,
#: |FFT| alone reaches 0.97 (so left/right flips are the main remaining error).
RECOMMENDED = SirfOptions(n_freq=8, pool=1, power=0.5, block_normalise=True, orientation_weight=0.25)


def _check_codes(codes: np.ndarray) -> np.ndarray:
    codes = np.asarray(codes)
    if codes.ndim != 4:
        raise SirfError(f"codes: expected (n_points, n_dims, n_bases, n_samples), got shape {codes.shape}")
    return codes


def code_spectra(codes: np.ndarray, n_freq: int) -> np.ndarray:
    """The first ``n_freq`` rfft coefficients of the codes along the shift axis.

    A product with an ``(n_samples, 2 n_freq)`` DFT matrix in float32 (one BLAS call): SI-RF
    keeps only a few of the ``n_samples // 2 + 1`` frequencies (8 of 41 in :data:`RECOMMENDED`),
    and this is ~20x faster than ``numpy.fft.rfft`` of all of them; it agrees with the FFT to
    float32 rounding (``tests/test_sirf.py``).

    Parameters
    ----------
    codes : (n_points, n_dims, n_bases, n_samples) float
    n_freq : int
        1 <= n_freq <= n_samples // 2 + 1.

    Returns
    -------
    (n_points, n_dims, n_bases, n_freq) complex64
    """
    n_samples = codes.shape[-1]
    rows = np.ascontiguousarray(codes, dtype=np.float32).reshape(-1, n_samples)
    spec = (rows @ _dft_matrix(n_samples, n_freq)).view(np.complex64)
    return spec.reshape(codes.shape[:-1] + (n_freq,))


def _dft_matrix(n_samples: int, n_freq: int) -> np.ndarray:
    """(n_samples, 2 n_freq) float32: columns ``cos(2 pi k f / N), -sin(2 pi k f / N)`` interleaved."""
    angle = 2.0 * np.pi * np.outer(np.arange(n_samples), np.arange(n_freq)) / n_samples
    out = np.empty((n_samples, n_freq, 2))
    out[..., 0], out[..., 1] = np.cos(angle), -np.sin(angle)
    return out.reshape(n_samples, 2 * n_freq).astype(np.float32)


def spectrum_magnitude(codes: np.ndarray, options: SirfOptions = SirfOptions()) -> np.ndarray:
    """|FFT| block of SI-RF, reduced by ``options``.

    Parameters
    ----------
    codes : (n_points, n_dims, n_bases, n_samples) float

    Returns
    -------
    (n_points, n_dims, n_bases, n_kept) float32 where ``n_kept = ceil(n_freq / pool)``.
    """
    return _magnitude(_check_codes(codes), options)[0]


def _magnitude(codes: np.ndarray, options: SirfOptions, n_extra: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(:func:`spectrum_magnitude`, the code spectra of at least ``n_extra`` frequencies)."""
    n_all = codes.shape[-1] // 2 + 1
    n_freq = n_all if options.n_freq is None else int(options.n_freq)
    if not 1 <= n_freq <= n_all:
        raise SirfError(f"n_freq must be in [1, {n_all}], got {options.n_freq}")
    if options.pool < 1:
        raise SirfError(f"pool must be >= 1, got {options.pool}")
    spec = code_spectra(codes, max(n_freq, min(n_extra, n_all)))
    mag = np.abs(spec[..., :n_freq])
    if options.pool > 1:
        edges = np.arange(0, n_freq, options.pool)
        mag = np.add.reduceat(mag, edges, axis=-1)
    if options.power != 1.0:
        mag = mag**options.power
    return mag.astype(np.float32), spec


def orientation_features(signals: np.ndarray, n_freqs: int = 2) -> np.ndarray:
    """Shift-invariant, orientation-sensitive cross-spectra between channels.

    Parameters
    ----------
    signals : (n_points, n_rings, n_samples, n_channels) float
        Ring signals (ring descriptors or their reconstruction), all channels sampled from
        the same start point along the same (counter-clockwise) ring orientation.
    n_freqs : int
        Frequencies 1 .. n_freqs are used.

    Returns
    -------
    (n_points, n_pairs * n_freqs) float32
        ``Im(A_a(w) conj(A_b(w)))`` for channel pairs a < b, averaged over rings, each
        channel's spectrum first divided by its RMS at that point (so the values are
        invariant to an affine change of each channel's scale, of order 1, and depend on
        phase relations). Invariant to a circular
        shift of all channels together; negated when the ring is traversed backwards.
    """
    x = np.asarray(signals, dtype=np.float64)
    if x.ndim != 4:
        raise SirfError(f"signals: expected (n_points, n_rings, n_samples, n_channels), got shape {x.shape}")
    n_samples = x.shape[2]
    if not 1 <= n_freqs <= n_samples // 2:
        raise SirfError(f"n_freqs must be in [1, {n_samples // 2}], got {n_freqs}")
    return _cross_spectra(np.fft.rfft(x, axis=2)[:, :, 1 : n_freqs + 1])


def _cross_spectra(spec: np.ndarray) -> np.ndarray:
    """:func:`orientation_features` from the ring spectra at frequencies 1..W, (n, R, W, C) complex."""
    energy = np.sqrt(np.mean(np.abs(spec) ** 2, axis=(1, 2), keepdims=True)) + 1e-12
    spec = spec / energy
    a, b = np.triu_indices(spec.shape[3], k=1)
    cross = np.imag(spec[..., a] * np.conj(spec[..., b])).mean(axis=1)  # (n, W, P)
    return cross.reshape(spec.shape[0], -1).astype(np.float32)


def reconstruction_spectra(dictionary, spec: np.ndarray, n_freqs: int) -> np.ndarray:
    """Spectra at frequencies 1..n_freqs of the rings rebuilt from codes (``sisc.reconstruct``).

    Frequency by frequency the reconstruction is ``scale_l sum_j A_lj(w) S_lj(w)`` (the circular
    convolution; the channel mean only adds to w = 0), so no ring is rebuilt in the sample domain.

    Parameters
    ----------
    dictionary : sisc.Dictionary
    spec : (n_points, n_dims, n_bases, >= n_freqs + 1) complex
        Code spectra (:func:`code_spectra`).

    Returns
    -------
    (n_points, n_rings, n_freqs, n_dims) complex128
    """
    atoms = np.fft.rfft(dictionary.atoms, n=dictionary.n_samples, axis=2)[:, :, 1 : n_freqs + 1]  # (L, B, W, R)
    rec = np.einsum("lbwr,nlbw->nrwl", atoms, spec[..., 1 : n_freqs + 1].astype(np.complex128))
    return rec * dictionary.scale


def sirf_features(
    codes: np.ndarray,
    options: SirfOptions = SirfOptions(),
    dictionary=None,
    ring_descriptors: Optional[np.ndarray] = None,
) -> np.ndarray:
    """SI-RF feature vectors from SISC codes.

    Parameters
    ----------
    codes : (n_points, n_dims, n_bases, n_samples) float
        From :func:`sirf_viewer.engine.coding.sisc.encode`.
    options : SirfOptions
        Default: the paper's feature (all frequencies, |FFT|, no orientation terms).
        :data:`RECOMMENDED` is the variant chosen by measurement.
    dictionary : sisc.Dictionary, optional
        Needed for the orientation terms when ``ring_descriptors`` is not given (they are
        computed on the rings reconstructed from the codes).
    ring_descriptors : (n_points, n_rings, n_samples, n_dims) float, optional
        Use these rings for the orientation terms instead of the reconstruction.

    Returns
    -------
    (n_points, D) float32
        Paper: ``D = n_dims * n_bases * (n_samples // 2 + 1)`` (26,240 for 8 x 80 x 80).
        Blocks in order: |FFT| (dimension-major, then atom, then frequency), then the
        orientation cross-spectra (pair-major within frequency).
    """
    codes = _check_codes(codes)
    orient_from_codes = options.orientation_weight > 0 and ring_descriptors is None
    if orient_from_codes and dictionary is None:
        raise SirfError("orientation terms need the dictionary (to rebuild the rings) or ring_descriptors")
    mag, spec = _magnitude(codes, options, options.orientation_freqs + 1 if orient_from_codes else 0)
    if options.block_normalise:
        norms = np.sqrt(np.sum(mag.astype(np.float64) ** 2, axis=(2, 3), keepdims=True)) + 1e-12
        mag = (mag / norms).astype(np.float32)
    feats = mag.reshape(mag.shape[0], -1)
    if options.orientation_weight <= 0:
        return np.ascontiguousarray(feats, dtype=np.float32)
    if orient_from_codes:
        n_freqs = options.orientation_freqs
        if not 1 <= n_freqs <= codes.shape[-1] // 2:
            raise SirfError(f"n_freqs must be in [1, {codes.shape[-1] // 2}], got {n_freqs}")
        orient = _cross_spectra(reconstruction_spectra(dictionary, spec, n_freqs))
    else:
        orient = orientation_features(ring_descriptors, options.orientation_freqs)
    orient = orient * np.float32(options.orientation_weight)
    return np.ascontiguousarray(np.concatenate([feats, orient], axis=1), dtype=np.float32)


def feature_dimension(n_dims: int, n_bases: int, n_samples: int, options: SirfOptions = SirfOptions()) -> int:
    """Length D of :func:`sirf_features` rows for these sizes and options."""
    n_all = n_samples // 2 + 1
    n_freq = n_all if options.n_freq is None else int(options.n_freq)
    kept = -(-n_freq // options.pool)
    extra = 0
    if options.orientation_weight > 0:
        extra = n_dims * (n_dims - 1) // 2 * options.orientation_freqs
    return n_dims * n_bases * kept + extra
