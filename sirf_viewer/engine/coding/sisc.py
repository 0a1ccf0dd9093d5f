"""Shift-invariant sparse coding (SISC) of ring descriptors (paper sections 3.2-3.3).

For every descriptor dimension ``l`` (8 of them) a separate dictionary of ``n_bases``
atoms ``a_j`` of shape ``(q, n_rings)`` is learned. Each atom is replicated at every
*circular* shift along the ring (the ``n_samples`` axis); one coefficient map ``s_j``
of length ``n_samples`` per atom is shared by all rings::

    F_l[n, r] ~= sum_j sum_k s_j[k] * a_j[(n - k) mod n_samples, r]     (atoms zero-padded)

Objective (per dimension, summed over the signals ``i``)::

    sum_i  0.5 * ||F_i - sum_j a_j (*) s_ij||^2  +  lam * ||s_i||_1,   ||a_j||_2 <= 1

This is the paper's eq. (4)-(5) with the usual factor 0.5 on the data term (the
convention of sporco): our ``lam`` equals the paper's lambda / 2.

Everything linear is solved in the rfft domain (Grosse et al. 2007), where the
circular convolution is a product per frequency; there are only ``n_samples // 2 + 1``
frequencies and per frequency the code system ``(D^H D + rho I)`` is
``n_bases x n_bases`` of rank ``n_rings``, so it is inverted by the Woodbury identity
with one ``n_rings x n_rings`` matrix per frequency, shared by all signals:

    x = v + D^H M (b - D v),   M = (rho I + D D^H)^-1.

Codes: ADMM (Boyd et al. 2011, over-relaxed) with a fixed penalty and a fixed
iteration count, started from codes 0 and the dual of that start projected onto the dual's
box (``clip(A^T b / rho, +-lam / rho)``), so that the codes of a point never depend on the
other points of the batch. Dictionary: alternating (a few warm-started code iterations, then an
ADMM dictionary update with the support and norm constraint, as in the CCMOD
method of Wohlberg 2016) for ``n_iter`` outer iterations.

Measurements behind these choices (coding speed, iterations against quality, the solvers
tried and rejected, learning time against sporco) are in docs/method.md, "Sparse coding".

Input descriptors are standardised per channel (mean and standard deviation of
that channel over all training ring samples) before coding: the 8 descriptors have
very different scales and a common ``lam`` would otherwise mean different things.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable, Iterator, Optional

import ducc0
import numpy as np
import scipy.fft as sfft
import scipy.linalg.blas as sla_blas

from sirf_viewer.engine.parallel.threads import default_threads, single_threaded_blas
from sirf_viewer.engine.progress import ProgressCallback, report

#: signals per chunk in the code step: the working set of one chunk (~5 arrays of
#: 80 x 80 x CHUNK float32, ~2 MB at 16) stays in the L2 cache. Measured on TOSCA rings,
#: one dimension, 952 signals, 40 iterations, one thread, load ~2: 2.27 s CPU at 64, 1.50 s at
#: 32, 1.21-1.33 s at 16, 1.60 s at 8; with other processes sharing the caches (load 5) all
#: sizes took 12-14 s for 8 dimensions (benchmarks/bench_sisc.py --chunks).
CHUNK = 16
#: ADMM over-relaxation
ALPHA = 1.8

#: Defaults, chosen by the (q, lam) sweep in benchmarks/results/sweep_q_lambda.txt
#: (benchmarks/sweep_sisc.py: q in 8-32, lam in 0.03-0.3, learned on cat2, david1, horse5, raw
#: nearest-neighbour matching of cat0-cat1, david0-david11, horse0-horse6, fraction within 0.15).
#: At lam = 0.1, q = 32 against the former q = 16: sirf.RECOMMENDED 0.812 vs 0.802, paper |FFT|
#: 0.748 vs 0.735, |FFT| 8 freq sqrt+block 0.785 vs 0.767, better on each of the 3 pairs for each
#: variant (small: +0.003 to +0.023). lam barely matters for RECOMMENDED (0.79-0.81 over the
#: grid); lam = 0.03 suits the paper variant (0.756 at q = 32) but doubles the nonzeros at small q.
#: Learning and coding times do not depend on q or lam (learn 54-75 s CPU on one thread, coding
#: per 1000 points 5.8-7.6 s CPU at 20 iterations, both under load).
#: 15 code iterations from the dual start: objective 4.0% above the converged value on TOSCA
#: rings (10: 8.3%, 20: 2.3%, 30: 1.2%). 12 iterations kept raw, spectral and refined accuracy on
#: 7 TOSCA 5k pairs but cost the 20k cat0 -> cat1 refined map (1.000 / 0.0171 -> 0.988 / 0.0321
#: within 0.15 / mean error; docs/speed.md), so the count stays 15.
DEFAULT_Q = 32
DEFAULT_LAM = 0.1
DEFAULT_N_ITER = 25
DEFAULT_CODE_ITER = 15

#: Bumped whenever :func:`encode` gives other codes for the same input and parameters (caches of
#: codes should include it in their key). 2: dual warm start (before: zero dual). 3: 12 iterations
#: (before: 15) and the fused update of :meth:`_CodeSolver.iterate` (the same codes to float32
#: rounding). 4: 15 iterations again, fused update kept. 5: the ADMM's FFTs by ducc0 and alpha D^H y
#: as one real product (float32 rounding).
CODING_VERSION = 5

IterationCallback = Callable[[int, int, float], None]

#: points coded at once by :func:`encode_chunks` (memory: ~26 MB of codes and ~27 MB of their spectra per block)
CODING_CHUNK = 128


class SiscError(ValueError):
    """Bad input to sparse coding (names the parameter and the problem)."""


@dataclass(frozen=True, eq=False)
class Dictionary:
    """One SISC dictionary per descriptor dimension, plus the input normalisation.

    Attributes
    ----------
    atoms : (n_dims, n_bases, q, n_rings) float64
        Atom ``j`` of dimension ``l`` is ``atoms[l, j]``; samples along the ring by
        rings. Every atom has Euclidean norm <= 1.
    lam : float
        Sparsity weight of the objective (0.5 ||.||^2 + lam ||.||_1, normalised units).
    n_samples : int
        Ns, ring samples the dictionary was learned for (circular shift length).
    mean, scale : (n_dims,) float64
        Channel normalisation: coded signals are ``(F[..., l] - mean[l]) / scale[l]``.
    rho : float
        ADMM penalty used when coding with this dictionary.
    history : (n_dims, n_iter) float64
        Objective per outer learning iteration, mean per training signal.
    params : dict
        The learning parameters (n_iter, seed, n_train, ...), for the record.
    """

    atoms: np.ndarray
    lam: float
    n_samples: int
    mean: np.ndarray
    scale: np.ndarray
    rho: float
    history: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    params: dict = field(default_factory=dict)

    @property
    def n_dims(self) -> int:
        return int(self.atoms.shape[0])

    @property
    def n_bases(self) -> int:
        return int(self.atoms.shape[1])

    @property
    def q(self) -> int:
        return int(self.atoms.shape[2])

    @property
    def n_rings(self) -> int:
        return int(self.atoms.shape[3])


def default_rho(lam: float) -> float:
    """ADMM penalty for the code step (tuned on standardised ring descriptors)."""
    return float(10.0 * lam + 1.0)


# ----------------------------------------------------------------------------- helpers


def _check_descriptors(ring_descriptors: np.ndarray, name: str = "ring_descriptors") -> np.ndarray:
    x = np.asarray(ring_descriptors, dtype=np.float64)
    if x.ndim != 4:
        raise SiscError(f"{name}: expected (n_points, n_rings, n_samples, n_dims), got shape {x.shape}")
    if x.shape[0] == 0:
        raise SiscError(f"{name}: no points")
    if not np.all(np.isfinite(x)):
        raise SiscError(f"{name}: contains NaN or infinite values")
    return x


def atom_spectra(atoms: np.ndarray, n_samples: int) -> np.ndarray:
    """rfft of zero-padded atoms of one dimension.

    Parameters
    ----------
    atoms : (n_bases, q, n_rings) float
    n_samples : int

    Returns
    -------
    (n_freq, n_rings, n_bases) complex128, ``n_freq = n_samples // 2 + 1``.
    """
    return np.fft.rfft(atoms, n=n_samples, axis=1).transpose(1, 2, 0).copy()


def circular_convolve(atoms: np.ndarray, codes: np.ndarray) -> np.ndarray:
    """Reconstruction ``sum_j a_j (*) s_j`` of one dimension (circular along the ring).

    Parameters
    ----------
    atoms : (n_bases, q, n_rings) float
    codes : (n_points, n_bases, n_samples) float

    Returns
    -------
    (n_points, n_rings, n_samples) float64
    """
    n_samples = codes.shape[-1]
    spec = atom_spectra(atoms, n_samples)  # (F, R, B)
    cf = np.fft.rfft(np.asarray(codes, np.float64), axis=-1)  # (N, B, F)
    rf = np.einsum("frb,nbf->nrf", spec, cf)
    return np.fft.irfft(rf, n=n_samples, axis=-1)


def reconstruct(dictionary: Dictionary, codes: np.ndarray) -> np.ndarray:
    """Ring descriptors rebuilt from codes, in the input's units.

    Parameters
    ----------
    codes : (n_points, n_dims, n_bases, n_samples) float

    Returns
    -------
    (n_points, n_rings, n_samples, n_dims) float64
    """
    out = np.stack([circular_convolve(dictionary.atoms[l], codes[:, l]) for l in range(dictionary.n_dims)], -1)
    return out * dictionary.scale + dictionary.mean


def normalise(dictionary: Dictionary, ring_descriptors: np.ndarray) -> np.ndarray:
    """``(F - mean) / scale`` per channel; (n_points, n_rings, n_samples, n_dims) float64."""
    return (ring_descriptors - dictionary.mean) / dictionary.scale


def objective(atoms: np.ndarray, codes: np.ndarray, signals: np.ndarray, lam: float) -> float:
    """Total SISC objective of one dimension (normalised units).

    Parameters
    ----------
    atoms : (n_bases, q, n_rings); codes : (n_points, n_bases, n_samples);
    signals : (n_points, n_rings, n_samples)
    """
    resid = circular_convolve(atoms, codes) - signals
    return float(0.5 * np.sum(resid**2) + lam * np.sum(np.abs(codes)))


def _freq_weights(n_samples: int) -> np.ndarray:
    """Parseval weights of the rfft bins: ||x||^2 = sum_f w_f |X_f|^2."""
    w = np.full(n_samples // 2 + 1, 2.0)
    w[0] = 1.0
    if n_samples % 2 == 0:
        w[-1] = 1.0
    return w / n_samples


# ----------------------------------------------------------------------------- code step


class _CodeSolver:
    """ADMM state shared by all signals for one dimension's dictionary."""

    def __init__(self, spectra: np.ndarray, lam: float, rho: float, n_samples: int, dtype=np.float32):
        self.n_samples = n_samples
        self.lam, self.rho = float(lam), float(rho)
        self.dtype = dtype
        ctype = np.complex64 if dtype == np.float32 else np.complex128
        n_rings = spectra.shape[1]
        gram = spectra @ spectra.conj().transpose(0, 2, 1)  # (F, R, R)
        M = np.linalg.inv(rho * np.eye(n_rings) + gram)
        self.D = spectra.astype(ctype)  # (F, R, B)
        self.DH = spectra.conj().transpose(0, 2, 1).astype(ctype)  # (F, B, R)
        # alpha D^H as one real (F, B, 2R) matrix [Re, -Im]: times the (F, 2R, 2n) real stack of
        # y and -i y (:func:`_stacked_dual`) it gives alpha D^H y as a complex (F, B, n) array
        # viewed as real, one float32 product instead of a complex one with inner size R
        dh_alpha = (ALPHA * spectra.conj().transpose(0, 2, 1)).astype(ctype)  # (F, B, R)
        self.DH_alpha_real = np.ascontiguousarray(np.concatenate([dh_alpha.real, -dh_alpha.imag], axis=2), dtype=dtype)
        self.M = M.astype(ctype)  # (F, R, R)
        self.MD = (M @ spectra).astype(ctype)  # (F, R, B)

    def signal_spectra(self, signals: np.ndarray) -> np.ndarray:
        """(n, R, Ns) float -> (F, R, n) complex."""
        return np.fft.rfft(signals, axis=-1).transpose(2, 1, 0).astype(self.D.dtype)

    def initial_dual(self, bf: np.ndarray) -> np.ndarray:
        """Scaled dual at codes 0: ``clip(A^T b / rho, +-lam / rho)``, (Ns, B, n) float.

        ``A^T b`` (the correlation of the signal with every shifted atom) is minus the gradient
        of the data term at 0, so this is the dual of the zero start projected onto the dual's
        feasible box. Measured on TOSCA rings (q=16, lam=0.1): objective after 15 iterations
        +4.0% over the converged value instead of +6.6% from a zero dual, after 10 iterations
        +8.3% instead of +22.8% (benchmarks/bench_sisc.py). Shift-equivariant, and per signal.
        """
        thr = self.lam / self.rho
        corr = sfft.irfft(self.DH @ bf, n=self.n_samples, axis=0)
        corr *= 1.0 / self.rho
        return np.clip(corr, -thr, thr, out=corr).astype(self.dtype, copy=False)

    def iterate(self, bf: np.ndarray, z: np.ndarray, u: np.ndarray, n_iter: int) -> tuple[np.ndarray, np.ndarray]:
        """``n_iter`` over-relaxed ADMM iterations on one chunk.

        bf : (F, R, n) complex signal spectra; z, u : (Ns, B, n) float sparse codes and scaled
        dual, updated in place and returned (warm start: pass the previous ones back in).

        With ``v = z - u`` and ``x = v + D^H M (b - D v)`` the relaxed point is
        ``w = alpha x + (1 - alpha) z + u = z + (1 - alpha) u + alpha D^H M (b - D v)``: the
        factor alpha is folded into ``D^H`` (:attr:`DH_alpha_real`) and ``v`` is never added back
        in the frequency domain, so one iteration is two FFTs, two rank-``n_rings`` products
        per frequency (the second one real, :func:`_stacked_dual`) and five element-wise passes (a
        fused ``axpy`` for ``w += (1 - alpha) u``), all into buffers made once per chunk. The FFTs
        are ducc0's (:func:`_rfft_samples`).
        """
        thr = self.lam / self.rho
        ns = self.n_samples
        beta = 1.0 - ALPHA
        mb = self.M @ bf  # (F, R, n), fixed over the iterations
        z, u = np.ascontiguousarray(z), np.ascontiguousarray(u)  # flat views below
        v, w = np.empty_like(z), np.empty_like(z)
        vf = np.empty((ns // 2 + 1,) + z.shape[1:], self.D.dtype)  # (F, B, n)
        xf = np.empty_like(vf)
        y = np.empty(mb.shape, self.D.dtype)  # (F, R, n)
        stacked = np.empty((y.shape[0], 2 * y.shape[1], 2 * y.shape[2]), self.dtype)  # (F, 2R, 2n)
        xf_real = xf.view(self.dtype)  # (F, B, 2n): real and imaginary parts interleaved
        axpy = _axpy(z.dtype)
        flat_u, flat_w = u.reshape(-1), w.reshape(-1)
        for _ in range(n_iter):
            np.subtract(z, u, out=v)
            _rfft_samples(v, out=vf)
            np.matmul(self.MD, vf, out=y)
            np.subtract(mb, y, out=y)  # M (b - D v)
            np.matmul(self.DH_alpha_real, _stacked_dual(y, stacked), out=xf_real)  # alpha D^H y
            _irfft_samples(xf, ns, out=w)  # alpha (x - v)
            w += z
            axpy(flat_u, flat_w, a=beta)  # w = z + (1 - alpha) u + alpha (x - v)
            np.clip(w, -thr, thr, out=u)  # u' = w - shrink(w)
            np.subtract(w, u, out=z)  # z' = shrink(w)
        return z, u


def _stacked_dual(y: np.ndarray, out: np.ndarray) -> np.ndarray:
    """(F, 2R, 2n) real ``[y; -i y]`` of a complex (F, R, n) ``y``, each viewed as real.

    Row ``r`` holds ``(Re y_r, Im y_r)`` per column pair and row ``R + r`` holds ``(Im y_r, -Re y_r)``,
    so ``[Re A, -Im A] @ out`` is ``A @ y`` with real and imaginary parts interleaved as a complex
    array stores them: a float32 product with inner size 2R. Per 16-signal chunk (41, 80, 4) @
    (41, 4, 16) took 62-68 us this way against 91-114 us for the complex matmul (one thread).
    """
    n_rings = y.shape[1]
    parts = y.view(out.dtype)  # (F, R, 2n)
    out[:, :n_rings] = parts
    out[:, n_rings:, 0::2] = parts[:, :, 1::2]
    np.negative(parts[:, :, 0::2], out=out[:, n_rings:, 1::2])
    return out


def _rfft_samples(x: np.ndarray, out: np.ndarray) -> np.ndarray:
    """rfft along axis 0 (the ring samples) into ``out``, by ducc0 (one thread, GIL released).

    ducc0 is the successor of the pocketfft that scipy.fft wraps, by the same author; on the
    ADMM's (80, 80, 16) float32 blocks it took 106-149 us per transform against 164-326 us for
    ``scipy.fft.rfft`` (and 112-127 against 176-289 us inverse). With :func:`_stacked_dual` the coding
    of 400 cat0 points took 1.40-1.58 s CPU on one thread instead of 1.98-2.10 s, with codes equal
    to float32 rounding (docs/speed.md, session 15).
    """
    return ducc0.fft.r2c(x, axes=(0,), out=out)


def _irfft_samples(x: np.ndarray, n_samples: int, out: np.ndarray) -> np.ndarray:
    """irfft along axis 0 to ``n_samples`` real samples into ``out`` (ducc0; ``x`` is overwritten)."""
    return ducc0.fft.c2r(
        x, axes=(0,), lastsize=n_samples, forward=False, inorm=2, out=out, allow_overwriting_input=True
    )


def _axpy(dtype):
    """BLAS ``y += a x`` (in place, one pass) for contiguous 1-D arrays of ``dtype``."""
    return sla_blas.saxpy if dtype == np.float32 else sla_blas.daxpy


def encode(
    dictionary: Dictionary,
    ring_descriptors: np.ndarray,
    n_iter: int = DEFAULT_CODE_ITER,
    precision: str = "single",
    n_threads: Optional[int] = None,
    progress: Optional[ProgressCallback] = None,
) -> np.ndarray:
    """Sparse codes of ring descriptors (ADMM, fixed iteration count).

    Parameters
    ----------
    dictionary : Dictionary
    ring_descriptors : (n_points, n_rings, n_samples, n_dims) float
        Raw descriptors (normalised here with the dictionary's mean and scale).
    n_iter : int
        ADMM iterations per signal. The result of a point depends only on that point.
    precision : "single" or "double"
        Arithmetic of the iterations (single is about twice as fast).
    n_threads : int or None
        Worker threads (default :func:`default_threads`); the result does not depend on it.
    progress : ProgressCallback or None
        Called as ``progress("coding", fraction)``.

    Returns
    -------
    (n_points, n_dims, n_bases, n_samples) float32
        ``codes[i, l, j, k]``: weight of atom ``j`` of dimension ``l`` placed at shift ``k``.
    """
    x = _check_descriptors(ring_descriptors)
    check_shape(dictionary, x.shape[1], x.shape[2], x.shape[3])
    if precision not in ("single", "double"):
        raise SiscError(f"precision must be 'single' or 'double', got {precision!r}")
    if not (isinstance(n_iter, (int, np.integer)) and n_iter >= 1):
        raise SiscError(f"n_iter must be an integer >= 1, got {n_iter!r}")
    if n_threads is not None and not (isinstance(n_threads, (int, np.integer)) and n_threads >= 1):
        raise SiscError(f"n_threads must be an integer >= 1 or None, got {n_threads!r}")
    dtype = np.float32 if precision == "single" else np.float64
    x = normalise(dictionary, x)
    n_threads = default_threads() if n_threads is None else int(n_threads)
    n_points, ns = x.shape[0], dictionary.n_samples
    codes = np.empty((n_points, dictionary.n_dims, dictionary.n_bases, ns), np.float32)
    report(progress, "coding", 0.0)
    with single_threaded_blas():
        _encode_dims(dictionary, x, codes, n_iter, dtype, n_threads, progress)
    return codes


def encode_chunks(
    dictionary: Dictionary,
    ring_descriptors: np.ndarray,
    chunk: int = CODING_CHUNK,
    *,
    n_iter: int = DEFAULT_CODE_ITER,
    n_threads: Optional[int] = None,
    progress: Optional[ProgressCallback] = None,
) -> Iterator[tuple[slice, np.ndarray]]:
    """:func:`encode` of ``chunk`` points at a time: yields ``(part, codes)`` per chunk, in order.

    The codes are ``n_dims * n_bases * n_samples`` floats per point (205 MB for 1000 points), and
    what is made of them (SI-RF, code words) makes copies; in chunks the peak memory and the page
    faults stay small. A point's code depends on that point only, so the codes are those of one
    :func:`encode` call. ``part`` is the slice of ``ring_descriptors`` coded; progress
    ``("coding", fraction)`` runs over all chunks.
    """
    if int(chunk) < 1:
        raise SiscError(f"chunk must be at least 1, got {chunk!r}")
    n = ring_descriptors.shape[0]
    for start in range(0, n, int(chunk)):
        part = slice(start, min(start + int(chunk), n))
        done, size = start / max(n, 1), (part.stop - start) / max(n, 1)
        callback = (
            None
            if progress is None
            else (lambda _stage, fraction, done=done, size=size: progress("coding", done + size * fraction))
        )
        yield part, encode(dictionary, ring_descriptors[part], n_iter=n_iter, n_threads=n_threads, progress=callback)


def _encode_dims(
    dictionary: Dictionary,
    x: np.ndarray,
    codes: np.ndarray,
    n_iter: int,
    dtype,
    n_threads: int,
    progress: Optional[ProgressCallback],
) -> None:
    """Fill ``codes`` (n_points, n_dims, n_bases, Ns) from normalised descriptors ``x``."""
    n_points, ns = x.shape[0], dictionary.n_samples
    starts = list(range(0, n_points, CHUNK))
    for l in range(dictionary.n_dims):
        solver = _CodeSolver(atom_spectra(dictionary.atoms[l], ns), dictionary.lam, dictionary.rho, ns, dtype)

        def code_chunk(c: int, l: int = l, solver: _CodeSolver = solver) -> None:
            sig = x[starts[c] : starts[c] + CHUNK, :, :, l]  # (n, R, Ns)
            bf = solver.signal_spectra(sig)
            z = np.zeros((ns, dictionary.n_bases, sig.shape[0]), dtype)
            z, _ = solver.iterate(bf, z, solver.initial_dual(bf), n_iter)
            codes[starts[c] : starts[c] + CHUNK, l] = z.transpose(2, 1, 0)

        _map_chunks(code_chunk, len(starts), n_threads)
        report(progress, "coding", (l + 1) / dictionary.n_dims)


def check_shape(dictionary: Dictionary, n_rings: int, n_samples: int, n_dims: int) -> None:
    """Raise :class:`SiscError` when descriptors do not fit the dictionary."""
    if (n_rings, n_samples, n_dims) != (dictionary.n_rings, dictionary.n_samples, dictionary.n_dims):
        raise SiscError(
            f"ring descriptors have n_rings={n_rings}, n_samples={n_samples}, n_dims={n_dims}; "
            f"the dictionary was learned for n_rings={dictionary.n_rings}, "
            f"n_samples={dictionary.n_samples}, n_dims={dictionary.n_dims}"
        )


# ----------------------------------------------------------------------------- dictionary step


def _project_atoms(g: np.ndarray, q: int) -> np.ndarray:
    """Project spatial atoms (Ns, R, B) onto support [0, q) and the unit ball."""
    g[q:] = 0.0
    norms = np.sqrt(np.sum(g[:q] ** 2, axis=(0, 1)))
    g[:q] /= np.maximum(norms, 1.0)
    return g


def _init_atoms(signals: np.ndarray, n_bases: int, q: int, rng: np.random.Generator) -> np.ndarray:
    """Atoms from random circular windows of random training signals, unit norm.

    signals : (n, R, Ns) -> (Ns, R, B) spatial, zero beyond q.
    """
    n, n_rings, ns = signals.shape
    idx = rng.integers(0, n, n_bases)
    start = rng.integers(0, ns, n_bases)
    pos = (start[:, None] + np.arange(q)[None, :]) % ns  # (B, q)
    win = signals[idx[:, None], :, pos]  # (B, q, R)
    win = win + 1e-3 * rng.standard_normal(win.shape)
    win /= np.linalg.norm(win.reshape(n_bases, -1), axis=1)[:, None, None]
    g = np.zeros((ns, n_rings, n_bases))
    g[:q] = win.transpose(1, 2, 0)
    return g


def _map_chunks(fn: Callable[[int], object], n_chunks: int, n_threads: int) -> list:
    """``[fn(c) for c in range(n_chunks)]``, on ``n_threads`` threads (numpy releases the GIL)."""
    if n_threads <= 1 or n_chunks <= 1:
        return [fn(c) for c in range(n_chunks)]
    with ThreadPoolExecutor(max_workers=n_threads) as pool:
        return list(pool.map(fn, range(n_chunks)))


def _gram(xf: np.ndarray, bf: np.ndarray, n_threads: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Per frequency X X^H (F, B, B) and B X^H (F, R, B) for xf (F, B, n), bf (F, R, n).

    The frequencies are split over ``n_threads`` threads; every frequency is computed by
    the same call whatever the split, so the result does not depend on ``n_threads``.
    """
    n_freq = xf.shape[0]
    xxh = np.empty((n_freq, xf.shape[1], xf.shape[1]), xf.dtype)
    bxh = np.empty((n_freq, bf.shape[1], xf.shape[1]), xf.dtype)
    bounds = np.linspace(0, n_freq, max(1, min(n_threads, n_freq)) + 1).astype(int)

    def part(k: int) -> None:
        f = slice(bounds[k], bounds[k + 1])
        xc = xf[f].conj().transpose(0, 2, 1)
        np.matmul(xf[f], xc, out=xxh[f])
        np.matmul(bf[f], xc, out=bxh[f])

    _map_chunks(part, len(bounds) - 1, n_threads)
    return xxh, bxh


def _learn_one(
    signals: np.ndarray,
    n_bases: int,
    q: int,
    lam: float,
    rho: float,
    n_iter: int,
    rng: np.random.Generator,
    code_steps: int,
    dict_steps: int,
    n_threads: int,
    on_step: Callable[[int, float], None],
) -> tuple[np.ndarray, np.ndarray]:
    """Learn one dimension's atoms. signals (n, R, Ns) normalised; returns atoms (B, q, R), history."""
    n, n_rings, ns = signals.shape
    weights = _freq_weights(ns)
    g = _init_atoms(signals, n_bases, q, rng)  # (Ns, R, B) constrained atoms
    h = np.zeros_like(g)  # dictionary ADMM dual
    bf = np.fft.rfft(signals, axis=-1).transpose(2, 1, 0).astype(np.complex64)  # (F, R, n)
    chunks = [slice(s, min(s + CHUNK, n)) for s in range(0, n, CHUNK)]
    z = [np.zeros((ns, n_bases, c.stop - c.start), np.float32) for c in chunks]
    u = [np.zeros_like(a) for a in z]
    bfc = [np.ascontiguousarray(bf[:, :, c]) for c in chunks]
    history = np.zeros(n_iter)
    eye = np.eye(n_bases)
    for it in range(n_iter):
        solver = _CodeSolver(np.fft.rfft(g, axis=0), lam, rho, ns, np.float32)
        steps = code_steps * (3 if it == 0 else 1)

        def code_chunk(c: int) -> np.ndarray:
            z[c], u[c] = solver.iterate(bfc[c], z[c], u[c], steps)
            return sfft.rfft(z[c], axis=0)  # (F, B, n_c) complex64

        xf = np.concatenate(_map_chunks(code_chunk, len(chunks), n_threads), axis=2)
        # dictionary update, per frequency: D (X X^H + sigma I) = B X^H + sigma (G - H)
        xxh, bxh = _gram(xf, bf, n_threads)
        xxh, bxh = xxh.astype(np.complex128), bxh.astype(np.complex128)
        sigma = max(float(np.mean(np.einsum("fbb->fb", xxh).real)), 1e-6)
        inv = np.linalg.inv(xxh + sigma * eye)
        for _ in range(dict_steps):
            d = np.fft.irfft((bxh + sigma * np.fft.rfft(g - h, axis=0)) @ inv, n=ns, axis=0)
            dr = ALPHA * d + (1.0 - ALPHA) * g
            g = _project_atoms(dr + h, q)
            h = h + dr - g
        resid = np.fft.rfft(g, axis=0).astype(np.complex64) @ xf - bf  # (F, R, n)
        data = 0.5 * float(np.sum(weights[:, None, None] * (resid.real**2 + resid.imag**2)))
        l1 = float(sum(np.abs(zc).sum(dtype=np.float64) for zc in z))
        history[it] = (data + lam * l1) / n
        on_step(it, history[it])
    return np.ascontiguousarray(g[:q].transpose(2, 0, 1)), history


def learn_dictionary(
    ring_descriptors: np.ndarray,
    n_bases: int = 80,
    q: int = DEFAULT_Q,
    lam: float = DEFAULT_LAM,
    n_iter: int = DEFAULT_N_ITER,
    seed: int = 0,
    progress: Optional[ProgressCallback] = None,
    on_iteration: Optional[IterationCallback] = None,
    code_steps: int = 3,
    dict_steps: int = 10,
    rho: Optional[float] = None,
    n_threads: Optional[int] = None,
) -> Dictionary:
    """Learn one SISC dictionary per descriptor dimension.

    Parameters
    ----------
    ring_descriptors : (n_points, n_rings, n_samples, n_dims) float
        Training ring descriptors (paper eq. 2), e.g. FPS points of several shapes.
    n_bases : int
        Nb, atoms per dimension (paper: 80).
    q : int
        Atom length along the ring, 1 <= q <= n_samples.
    lam : float
        Sparsity weight (our objective has 0.5 on the data term; normalised units).
    n_iter : int
        Outer alternating iterations per dimension.
    seed : int
        Seeds the atom initialisation (random training windows). Same seed, same result.
    progress : ProgressCallback or None
        Called as ``progress("dictionary l=3", fraction)`` (l counted from 1); raise
        :class:`~sirf_viewer.engine.progress.Cancelled` in it to stop.
    on_iteration : callable(l, iteration, objective) or None
        Called after every outer iteration with the objective (mean per signal).
    code_steps, dict_steps : int
        ADMM iterations of the code and dictionary sub-problems per outer iteration.
    rho : float or None
        Code-step ADMM penalty (default :func:`default_rho`).
    n_threads : int or None
        Threads for the code step (default: :func:`default_threads`). The result does
        not depend on it.

    Returns
    -------
    Dictionary
        Its ``history`` holds the objective per iteration, shape (n_dims, n_iter).
    """
    x = _check_descriptors(ring_descriptors)
    n_points, n_rings, ns, n_dims = x.shape
    for name, value, low, high in (("n_bases", n_bases, 1, 10_000), ("q", q, 1, ns), ("n_iter", n_iter, 1, 100_000)):
        if not (isinstance(value, (int, np.integer)) and low <= value <= high):
            raise SiscError(f"{name} must be an integer in [{low}, {high}], got {value!r}")
    if not lam > 0:
        raise SiscError(f"lam must be > 0, got {lam!r}")
    rho = default_rho(lam) if rho is None else float(rho)
    n_threads = default_threads() if n_threads is None else int(n_threads)
    mean = x.mean(axis=(0, 1, 2))
    scale = x.std(axis=(0, 1, 2))
    scale = np.where(scale > 1e-12 * np.maximum(1.0, np.abs(mean)), scale, 1.0)
    xn = (x - mean) / scale
    rng = np.random.default_rng(seed)
    atoms = np.zeros((n_dims, n_bases, q, n_rings))
    history = np.zeros((n_dims, n_iter))
    for l in range(n_dims):
        stage = f"dictionary l={l + 1}"
        report(progress, stage, 0.0)

        def on_step(it: int, value: float, l: int = l, stage: str = stage) -> None:
            if on_iteration is not None:
                on_iteration(l, it, value)
            report(progress, stage, (it + 1) / n_iter)

        dim_rng = np.random.default_rng(rng.integers(2**63))
        with single_threaded_blas():
            atoms[l], history[l] = _learn_one(
                np.ascontiguousarray(xn[..., l]),
                n_bases,
                q,
                lam,
                rho,
                n_iter,
                dim_rng,
                code_steps,
                dict_steps,
                n_threads,
                on_step,
            )
    params = dict(
        n_bases=n_bases,
        q=q,
        lam=float(lam),
        n_iter=n_iter,
        seed=seed,
        n_train=n_points,
        code_steps=code_steps,
        dict_steps=dict_steps,
        rho=rho,
    )
    return Dictionary(
        atoms=atoms, lam=float(lam), n_samples=ns, mean=mean, scale=scale, rho=rho, history=history, params=params
    )
