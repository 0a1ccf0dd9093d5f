"""Laplace-Beltrami eigenpairs and the scale-invariant heat kernel signature (SI-HKS).

The Laplace-Beltrami operator is discretised by the intrinsic-Delaunay cotan
Laplacian ``L`` (positive semi-definite) with a lumped (diagonal) mass matrix
``M`` from :func:`robust_laplacian.mesh_laplacian`; the eigenpairs solve
``L phi = lambda M phi``.

SI-HKS follows Bronstein & Kokkinos (CVPR 2010) with the parameters of the
SI-RF paper (section 2.3): times ``t = t0 * 2**tau`` for tau = 1, 1.2, ..., 20
(96 samples), the heat kernel signature ``h(x, t) = sum_k exp(-lambda_k t)
phi_k(x)**2`` over the first 100 eigenpairs, its log, the forward difference in
tau, the magnitude of the discrete Fourier transform, and the first six
frequencies. **The DC term counts** as the first frequency (it is the
telescoped difference ``log h(t_max) - log h(t_min)``, itself scale invariant);
pass ``include_dc=False`` to start at the first non-zero frequency.

Choice of t0
------------
Scaling a shape by ``beta`` divides every eigenvalue by ``beta**2`` and every
``phi_k**2`` by ``beta**2``: ``log h`` gains a constant (killed by the
derivative) and is shifted by ``2 log2(beta)`` in tau (killed by ``|FFT|`` only if
the derivative is ~0 at both ends of the window, otherwise the shift is not
circular). With the fixed ``t0 = 0.01`` of many codes the window is misplaced for
most meshes and the descriptor is *not* scale invariant. Here ``t0`` is derived
from the spectrum (:func:`spectral_t0`): every ``lambda_k t`` is then unchanged
by scaling, so the descriptor is scale invariant by construction (to eigensolver
precision), and in addition the window is placed on the support of the
derivative, so that a residual shift (e.g. between two poses whose spectra
differ slightly) is handled by the ``|FFT|`` as the method intends. The
placement balances the two ends of the window: at large t the derivative decays
like ``x exp(-x)`` with ``x = lambda_1 t``, at small t (below the resolution of
the truncated spectrum) like ``t * mean(lambda)``; ``spectral_t0`` solves for the
shift that makes both end residuals equal (see its docstring).

The scale invariance measured on TOSCA is in docs/method.md, "SI-HKS".
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from sirf_viewer.engine.geometry.mesh import Mesh
from sirf_viewer.engine.progress import ProgressCallback, report

TAU_START = 1.0
TAU_STOP = 20.0
TAU_STEP = 0.2
LOG_BASE = 2.0
DENSE_LIMIT = 600  # below this many vertices the generalized eigenproblem is solved densely
#: from this many vertices the Lanczos solve runs in a worker process when processes are in use
#: (:func:`~sirf_viewer.engine.parallel.pool.call_in_worker`); the two shapes of a pair then solve at once without
#: sharing the GIL (20k pair: that stage at 100% of both cores, against 58-87% in two threads)
WORKER_MIN_VERTICES = 2000


class SpectrumError(ValueError):
    """Eigenpairs cannot be computed for this mesh / parameter combination."""


def laplacian(mesh: Mesh) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """Cotan Laplacian and lumped mass matrix of a mesh.

    Returns
    -------
    L : (n_vertices, n_vertices) CSR float64
        Symmetric positive semi-definite intrinsic-Delaunay cotan Laplacian
        (dimensionless: invariant under scaling of the mesh).
    M : (n_vertices, n_vertices) CSR float64, diagonal
        Lumped vertex areas (mesh units squared).
    """
    import robust_laplacian

    L, M = robust_laplacian.mesh_laplacian(
        np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)
    )
    return sp.csr_matrix(L, dtype=np.float64), sp.csr_matrix(M, dtype=np.float64)


def eigenpairs(
    mesh: Mesh,
    k: int = 100,
    progress: Optional[ProgressCallback] = None,
    seed: int = 0,
    operators: Optional[tuple[sp.csr_matrix, sp.csr_matrix]] = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` smallest Laplace-Beltrami eigenpairs, ``L phi = lambda M phi``.

    Solved by shift-invert Lanczos (``scipy.sparse.linalg.eigsh``, sigma slightly
    below 0; :func:`shift_invert_eigsh`, on one BLAS thread) on the mesh rescaled to unit
    area, so the shift and tolerance mean the same for every mesh size; results are mapped
    back to mesh units. Meshes with fewer than ``DENSE_LIMIT`` vertices are solved densely;
    from ``WORKER_MIN_VERTICES`` on, in a worker process when processes are in use (the
    same values).

    Parameters
    ----------
    mesh : Mesh
    k : int
        Number of eigenpairs, ``1 <= k <= n_vertices``.
    progress : callable, optional
        Stage ``"eigenpairs"``.
    seed : int
        Seeds the Lanczos start vector (results do not depend on it beyond
        solver tolerance; it makes runs bit-reproducible).
    operators : (L, M), optional
        :func:`laplacian` of ``mesh`` when the caller already has it.

    Returns
    -------
    evals : (k,) float64
        Ascending eigenvalues in 1 / mesh units squared, ``evals[0] ~ 0`` (clipped at 0).
    evecs : (n_vertices, k) float64
        M-orthonormal eigenvectors: ``evecs.T @ M @ evecs = I``.
    """
    n = mesh.n_vertices
    if not 1 <= int(k) <= n:
        raise SpectrumError(
            f"{mesh.source}: k={k} eigenpairs requested, but the mesh has {n} vertices (need 1 <= k <= {n})"
        )
    k = int(k)
    report(progress, "eigenpairs", 0.0)
    L, M = operators if operators is not None else laplacian(mesh)
    area = float(M.sum())
    if not area > 0:
        raise SpectrumError(f"{mesh.source}: the mesh has zero area")
    M_unit = M / area  # the mesh scaled to unit area: L unchanged, M / area
    report(progress, "eigenpairs", 0.1)
    if n <= max(DENSE_LIMIT, 2 * k + 2):
        evals, evecs = scipy.linalg.eigh(L.toarray(), M_unit.toarray())
        evals, evecs = evals[:k], evecs[:, :k]
    else:
        from sirf_viewer.engine.parallel import pool

        v0 = np.random.default_rng(seed).standard_normal(n)
        args = (L, M_unit, k, -1e-2 * 4 * np.pi, v0)
        if n >= WORKER_MIN_VERTICES:  # ARPACK's loop holds the GIL: the other shape's thread would wait
            evals, evecs = pool.call_in_worker(
                shift_invert_eigsh, *args, what=f"{mesh.source}: eigenpairs", progress=progress
            )
        else:
            evals, evecs = shift_invert_eigsh(*args)
    order = np.argsort(evals)
    evals = np.clip(evals[order], 0.0, None) / area
    evecs = np.ascontiguousarray(evecs[:, order]) / np.sqrt(area)
    report(progress, "eigenpairs", 1.0)
    return evals.astype(np.float64), evecs.astype(np.float64)


def shift_invert_eigsh(
    L: sp.spmatrix, M: sp.spmatrix, k: int, sigma: float, v0: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``k`` eigenpairs of ``L phi = lambda M phi`` nearest ``sigma`` (shift-invert Lanczos).

    OpenBLAS runs on one thread, wherever this is called (two shapes' solves at once, a
    worker process or alone), so the arithmetic and the result are always the same.
    """
    from sirf_viewer.engine.parallel.threads import single_threaded_blas

    with single_threaded_blas():
        return spla.eigsh(L, k=k, M=M, sigma=sigma, which="LM", v0=v0)


def tau_grid(tau_start: float = TAU_START, tau_stop: float = TAU_STOP, tau_step: float = TAU_STEP) -> np.ndarray:
    """(n_tau,) float64 log-time samples ``tau_start, tau_start + step, ..., tau_stop``."""
    n = int(round((tau_stop - tau_start) / tau_step)) + 1
    return tau_start + tau_step * np.arange(n, dtype=np.float64)


def heat_kernel_signature(evals: np.ndarray, evecs: np.ndarray, times: np.ndarray) -> np.ndarray:
    """(n_vertices, n_times) float64 ``HKS(x, t) = sum_k exp(-lambda_k t) phi_k(x)**2``."""
    evals = np.asarray(evals, dtype=np.float64)
    decay = np.exp(-np.outer(evals, np.asarray(times, dtype=np.float64)))  # (k, n_times)
    return (np.asarray(evecs, dtype=np.float64) ** 2) @ decay


def log_derivative(evals: np.ndarray, weights: np.ndarray, times: np.ndarray, log_base: float = LOG_BASE) -> np.ndarray:
    """Exact ``d log HKS(x, t) / d tau`` for ``t = t0 * base**tau``.

    ``= -ln(base) * t * sum_k lambda_k exp(-lambda_k t) w_k(x) / sum_k exp(-lambda_k t) w_k(x)``
    with ``w_k(x) = phi_k(x)**2``.

    Parameters
    ----------
    evals : (k,) float64
    weights : (n, k) float64
        ``phi_k(x)**2`` (or any non-negative stand-in, e.g. ones).
    times : (n_times,) float64

    Returns
    -------
    (n, n_times) float64
    """
    lam = np.asarray(evals, dtype=np.float64)
    times = np.asarray(times, dtype=np.float64)
    decay = np.exp(-np.outer(lam, times))  # (k, n_times)
    numerator = weights @ (lam[:, None] * decay)
    denominator = np.maximum(weights @ decay, np.finfo(np.float64).tiny)
    return -np.log(log_base) * times * numerator / denominator


def spectral_t0(
    evals: np.ndarray,
    evecs: Optional[np.ndarray] = None,
    tau_start: float = TAU_START,
    tau_stop: float = TAU_STOP,
    log_base: float = LOG_BASE,
    quantile: float = 99.0,
    max_vertices: int = 2000,
    margin: float = 0.0,
) -> float:
    """Base time t0 that puts the SI-HKS window on the support of d log HKS / d tau.

    The window is ``t in [t_min, t_min * base**(tau_stop - tau_start)]`` with
    ``t_min = base**s / lambda_K`` (``lambda_K`` the largest eigenvalue used). The
    derivative ``g = d log HKS / d tau`` (:func:`log_derivative`, exact, no finite
    difference) rises from ~0 below the resolution of the truncated spectrum
    (``t lambda_K << 1``, like ``t * mean lambda``) and falls back to ~0 once only
    the constant eigenfunction is left (``t lambda_1 >> 1``, like ``x exp(-x)``).
    ``s`` is the unique value, found by bisection among the windows that contain
    the peak of ``g``, at which the ``quantile``-th percentile over vertices of
    ``|g|`` is the same at both ends: the two flanks are cut at the same (small)
    height. On TOSCA 5k meshes with 100 eigenpairs that height is ~0.3% of the
    peak of ``|g|``.

    The rule depends only on the products ``lambda_k t`` and on ratios of
    ``phi_k**2``, so scaling the mesh by ``beta`` multiplies t0 by ``beta**2``
    exactly and the SI-HKS built with it is scale invariant to eigensolver
    precision, besides being robust (through the |FFT|) to small spectral shifts.

    Parameters
    ----------
    evals : (k,) float64
        Ascending eigenvalues; at least one must be positive.
    evecs : (n_vertices, k) float64, optional
        Eigenvectors; if omitted, ``phi_k**2`` is replaced by a constant (a
        spectrum-only model of the derivative).
    quantile : float
        Percentile of ``|g|`` over vertices compared at the two ends.
    max_vertices : int
        At most this many vertices (every m-th one) are used.
    margin : float
        Octaves kept in reserve at each end: the heights are balanced at
        ``s + margin`` and ``s + span - margin``. 0 (default) makes the derivative
        smallest at the window ends; a margin trades that for robustness to
        large spectral shifts with a *fixed* t0. Measured on TOSCA cat0 / david0
        (error relative to the spread between vertices, t0 kept fixed while the
        spectrum is scaled by f**-2, i.e. the shape by f):

        ======  ==========  =============  ===========  ===========
        margin  ends/peak   f = 1.1, 1/1.1  f = 2        f = 1/2
        ======  ==========  =============  ===========  ===========
        0       0.2-0.3%    0.05-0.07%     9-21%        1.0-1.1%
        1       0.4-0.5%    0.11-0.15%     1.2-4.3%     1.8-1.9%
        2       0.7-0.9%    0.19-0.25%     0.7%         2.9-3.3%
        ======  ==========  =============  ===========  ===========

    Returns
    -------
    float
        t0 in mesh units squared.
    """
    evals = np.asarray(evals, dtype=np.float64).reshape(-1)
    if not (evals > 0).any():
        raise SpectrumError("spectral_t0: no positive eigenvalue (need k >= 2 on a connected mesh)")
    if evecs is None:
        weights = np.ones((1, evals.size))
    else:
        evecs = np.asarray(evecs, dtype=np.float64)
        stride = max(1, -(-evecs.shape[0] // max_vertices))
        weights = evecs[::stride] ** 2
    span = tau_stop - tau_start
    reference = 1.0 / evals.max()

    def height(s: np.ndarray) -> np.ndarray:
        return np.percentile(
            np.abs(log_derivative(evals, weights, reference * log_base**s, log_base)), quantile, axis=0
        )

    grid = np.arange(-60.0, 40.0, 0.05)
    u_peak = grid[int(np.argmax(height(grid)))]
    inner = span - 2.0 * margin
    if inner <= 0:
        raise SpectrumError(f"spectral_t0: margin={margin} leaves no window (span {span} octaves)")
    lo, hi = u_peak - inner, u_peak  # inner windows [s + margin, s + span - margin] containing the peak
    if not height(np.array([u_peak]))[0] > 0:
        raise SpectrumError("spectral_t0: the heat kernel signature does not vary with time")
    for _ in range(80):  # start height rises with s, end height falls: bisection on their log ratio
        mid = 0.5 * (lo + hi)
        start, end = height(np.array([mid, mid + inner]))
        if start < end:
            lo = mid
        else:
            hi = mid
    s = 0.5 * (lo + hi) - margin
    return float(reference * log_base**s / log_base**tau_start)


def si_hks(
    evals: np.ndarray,
    evecs: np.ndarray,
    n_frequencies: int = 6,
    t0: Optional[float] = None,
    tau_start: float = TAU_START,
    tau_stop: float = TAU_STOP,
    tau_step: float = TAU_STEP,
    log_base: float = LOG_BASE,
    include_dc: bool = True,
    progress: Optional[ProgressCallback] = None,
) -> np.ndarray:
    """Scale-invariant heat kernel signature (Bronstein & Kokkinos 2010).

    Parameters
    ----------
    evals : (k,) float64
        Ascending Laplace-Beltrami eigenvalues (1 / mesh units squared).
    evecs : (n_vertices, k) float64
        M-orthonormal eigenvectors.
    n_frequencies : int
        Number of |FFT| components kept (paper: 6).
    t0 : float, optional
        Base time in mesh units squared; default :func:`spectral_t0` ``(evals, evecs)``.
    tau_start, tau_stop, tau_step, log_base
        Log-time window ``t = t0 * log_base**tau`` (paper: 1 .. 20 step 0.2, base 2).
    include_dc : bool
        Whether the zero frequency is the first component (default, see module doc).
    progress : callable, optional
        Stage ``"SI-HKS"``.

    Returns
    -------
    (n_vertices, n_frequencies) float64
        ``|FFT(d/dtau log HKS)|`` at the kept frequencies (dimensionless).
    """
    evals = np.asarray(evals, dtype=np.float64).reshape(-1)
    evecs = np.asarray(evecs, dtype=np.float64)
    if evecs.ndim != 2 or evecs.shape[1] != evals.size:
        raise SpectrumError(f"si_hks: evecs has shape {evecs.shape}, expected (n_vertices, {evals.size})")
    taus = tau_grid(tau_start, tau_stop, tau_step)
    first = 0 if include_dc else 1
    n_freq_available = (taus.size - 1) // 2 + 1 - first
    if not 1 <= n_frequencies <= n_freq_available:
        raise SpectrumError(
            f"si_hks: n_frequencies={n_frequencies} must be in 1..{n_freq_available} for {taus.size} time samples"
        )
    if t0 is None:
        t0 = spectral_t0(evals, evecs, tau_start, tau_stop, log_base)
    if not t0 > 0:
        raise SpectrumError(f"si_hks: t0 must be positive, got {t0}")
    report(progress, "SI-HKS", 0.0)
    out = np.empty((evecs.shape[0], n_frequencies), dtype=np.float64)
    times = t0 * log_base**taus
    chunk = 4096
    for start in range(0, evecs.shape[0], chunk):
        hks = heat_kernel_signature(evals, evecs[start : start + chunk], times)
        log_hks = np.log(np.maximum(hks, np.finfo(np.float64).tiny))
        derivative = np.diff(log_hks, axis=1)  # (n, n_tau - 1), per step of tau (not per unit tau)
        spectrum = np.abs(np.fft.rfft(derivative, axis=1))
        out[start : start + chunk] = spectrum[:, first : first + n_frequencies]
        report(progress, "SI-HKS", min(1.0, (start + chunk) / evecs.shape[0]))
    return out
