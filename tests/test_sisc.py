"""SISC: circular convolution, learning constraints, determinism, shift equivariance, convergence."""

from __future__ import annotations

import numpy as np
import pytest

from sirf_viewer.engine.coding import sisc
from sirf_viewer.engine.progress import Cancelled
from sirf_viewer.engine.coding.sirf import sirf_features


def smooth_rings(n: int, n_rings: int = 4, n_samples: int = 32, n_dims: int = 2, seed: int = 0) -> np.ndarray:
    """Random low-frequency ring descriptors with different scales per channel."""
    rng = np.random.default_rng(seed)
    k = np.arange(n_samples)
    out = rng.standard_normal((n, 1, 1, n_dims))
    for h in range(1, 4):
        amp = rng.standard_normal((n, n_rings, 1, n_dims)) / h
        phase = rng.uniform(0, 2 * np.pi, (n, n_rings, 1, n_dims))
        out = out + amp * np.cos(2 * np.pi * h * k[None, None, :, None] / n_samples + phase)
    out = out + 0.05 * rng.standard_normal(out.shape)
    return out * (10.0 ** np.arange(n_dims))


def tiny_dictionary(n_bases=3, q=4, n_rings=2, n_samples=12, lam=0.05, seed=1) -> sisc.Dictionary:
    rng = np.random.default_rng(seed)
    atoms = rng.standard_normal((1, n_bases, q, n_rings))
    atoms /= np.linalg.norm(atoms.reshape(1, n_bases, -1), axis=2)[..., None, None]
    return sisc.Dictionary(
        atoms=atoms, lam=lam, n_samples=n_samples, mean=np.zeros(1), scale=np.ones(1), rho=sisc.default_rho(lam)
    )


def direct_convolution(atoms: np.ndarray, codes: np.ndarray) -> np.ndarray:
    """sum_j sum_k s_j[k] a_j[(n - k) mod Ns, r], by loops."""
    n_points, n_bases, ns = codes.shape
    q, n_rings = atoms.shape[1:]
    out = np.zeros((n_points, n_rings, ns))
    for i in range(n_points):
        for j in range(n_bases):
            for k in range(ns):
                for t in range(q):
                    out[i, :, (k + t) % ns] += codes[i, j, k] * atoms[j, t]
    return out


def conv_matrix(atoms: np.ndarray, ns: int) -> np.ndarray:
    """Dense (n_rings * ns, n_bases * ns) matrix of the circular convolution."""
    n_bases = atoms.shape[0]
    cols = []
    for j in range(n_bases):
        for k in range(ns):
            e = np.zeros((1, n_bases, ns))
            e[0, j, k] = 1.0
            cols.append(direct_convolution(atoms, e)[0].ravel())
    return np.array(cols).T


def test_circular_convolution_matches_direct_loops():
    rng = np.random.default_rng(0)
    atoms = rng.standard_normal((3, 5, 2))
    codes = rng.standard_normal((2, 3, 11))
    np.testing.assert_allclose(sisc.circular_convolve(atoms, codes), direct_convolution(atoms, codes), atol=1e-12)


@pytest.fixture(scope="module")
def learned():
    x = smooth_rings(200, n_samples=32, n_dims=2)
    return x, sisc.learn_dictionary(x, n_bases=10, q=8, lam=0.1, n_iter=12, seed=3)


def test_atoms_have_norm_at_most_one_and_history_decreases(learned):
    x, d = learned
    assert d.atoms.shape == (2, 10, 8, 4)
    norms = np.sqrt(np.sum(d.atoms**2, axis=(2, 3)))
    assert np.all(norms <= 1 + 1e-9)
    assert np.all(norms > 0.1)  # atoms are used, not collapsed to zero
    assert d.history.shape == (2, 12)
    assert np.all(d.history[:, -1] < 0.9 * d.history[:, 0])
    # channels with scales 1 and 10 are standardised
    np.testing.assert_allclose(d.scale / x.std(axis=(0, 1, 2)), 1.0)


def test_learning_is_deterministic_for_a_seed(learned):
    x, d = learned
    again = sisc.learn_dictionary(x, n_bases=10, q=8, lam=0.1, n_iter=12, seed=3, n_threads=1)
    np.testing.assert_array_equal(d.atoms, again.atoms)
    other = sisc.learn_dictionary(x, n_bases=10, q=8, lam=0.1, n_iter=12, seed=4)
    assert not np.allclose(d.atoms, other.atoms)


def test_codes_reconstruct_and_beat_zero(learned):
    x, d = learned
    codes = sisc.encode(d, x[:40], n_iter=100)
    assert codes.shape == (40, 2, 10, 32) and codes.dtype == np.float32
    xn = sisc.normalise(d, x[:40])
    for l in range(2):
        zero = sisc.objective(d.atoms[l], np.zeros_like(codes[:, l]), xn[..., l], d.lam)
        assert sisc.objective(d.atoms[l], codes[:, l], xn[..., l], d.lam) < 0.5 * zero
    rebuilt = sisc.reconstruct(d, codes)
    rel = np.linalg.norm(rebuilt - x[:40]) / np.linalg.norm(x[:40] - d.mean)
    assert rel < 0.5


def test_circular_shift_of_rings_shifts_codes_and_keeps_sirf(learned):
    x, d = learned
    for shift in (1, 7, 20):
        a = sisc.encode(d, x[:20], n_iter=60, precision="double")
        b = sisc.encode(d, np.roll(x[:20], shift, axis=2), n_iter=60, precision="double")
        np.testing.assert_allclose(b, np.roll(a, shift, axis=-1), atol=1e-5 * np.abs(a).max())
        np.testing.assert_allclose(sirf_features(b), sirf_features(a), rtol=1e-4, atol=1e-5 * np.abs(a).max())
    single = sisc.encode(d, np.roll(x[:20], 5, axis=2), n_iter=60)
    np.testing.assert_allclose(
        single, np.roll(sisc.encode(d, x[:20], n_iter=60), 5, axis=-1), atol=1e-4 * np.abs(single).max()
    )


def test_codes_do_not_depend_on_batch_or_threads(learned):
    x, d = learned
    full = sisc.encode(d, x[:100], n_iter=30, n_threads=2)
    alone = sisc.encode(d, x[70:71], n_iter=30, n_threads=1)
    # equal up to float rounding (SIMD paths differ with the batch size), no batch statistics
    np.testing.assert_allclose(alone, full[70:71], atol=1e-5 * np.abs(full).max())


def lasso_reference(A: np.ndarray, b: np.ndarray, lam: float, n_iter: int = 20000) -> np.ndarray:
    """Slow, plain ISTA on the explicit matrix (float64)."""
    step = 1.0 / np.linalg.norm(A, 2) ** 2
    z = np.zeros(A.shape[1])
    for _ in range(n_iter):
        g = z - step * (A.T @ (A @ z - b))
        z = np.sign(g) * np.maximum(np.abs(g) - step * lam, 0.0)
    return z


def test_encode_converges_to_the_lasso_solution():
    d = tiny_dictionary()
    rng = np.random.default_rng(5)
    x = rng.standard_normal((3, 2, 12, 1))
    A = conv_matrix(d.atoms[0], 12)
    objs = []
    for n_iter in (5, 50, 2000):
        codes = sisc.encode(d, x, n_iter=n_iter, precision="double")
        objs.append(sisc.objective(d.atoms[0], codes[:, 0].astype(float), x[..., 0], d.lam))
    assert objs[0] > objs[1] > objs[2] - 1e-9
    codes = sisc.encode(d, x, n_iter=2000, precision="double")[:, 0].astype(np.float64)
    for i in range(3):
        b = x[i, :, :, 0].ravel()
        z = codes[i].ravel()
        ref = lasso_reference(A, b, d.lam)
        ours = 0.5 * np.sum((A @ z - b) ** 2) + d.lam * np.abs(z).sum()
        theirs = 0.5 * np.sum((A @ ref - b) ** 2) + d.lam * np.abs(ref).sum()
        assert ours <= theirs * (1 + 1e-4) + 1e-8
        # KKT: A^T (b - A z) = lam sign(z) on the support, |.| <= lam elsewhere
        corr = A.T @ (b - A @ z)
        on = np.abs(z) > 1e-6
        assert on.any()
        np.testing.assert_allclose(corr[on], d.lam * np.sign(z[on]), atol=1e-3)
        assert np.all(np.abs(corr[~on]) <= d.lam * (1 + 1e-3))


def test_progress_reports_objective_and_cancels():
    x = smooth_rings(60, n_samples=16, n_dims=2)
    stages, values = [], []
    sisc.learn_dictionary(
        x,
        n_bases=4,
        q=4,
        n_iter=3,
        progress=lambda s, f: stages.append((s, f)),
        on_iteration=lambda l, it, v: values.append((l, it, v)),
    )
    assert ("dictionary l=1", 1.0) in stages and ("dictionary l=2", 1.0) in stages
    assert [(l, it) for l, it, _ in values] == [(l, it) for l in range(2) for it in range(3)]

    def cancel(stage, fraction):
        if stage == "dictionary l=2":
            raise Cancelled()

    with pytest.raises(Cancelled):
        sisc.learn_dictionary(x, n_bases=4, q=4, n_iter=3, progress=cancel)


def test_bad_input_is_refused():
    x = smooth_rings(10, n_samples=16)
    with pytest.raises(sisc.SiscError, match="q"):
        sisc.learn_dictionary(x, q=17)
    with pytest.raises(sisc.SiscError, match="shape"):
        sisc.learn_dictionary(x[0])
    bad = x.copy()
    bad[0, 0, 0, 0] = np.nan
    with pytest.raises(sisc.SiscError, match="NaN"):
        sisc.learn_dictionary(bad)
    d = tiny_dictionary()
    with pytest.raises(sisc.SiscError, match="n_samples"):
        sisc.encode(d, np.zeros((2, 2, 16, 1)))


def test_learned_dictionary_does_not_depend_on_threads():
    """The per-frequency Gram products of the dictionary update are split over threads: same atoms."""
    rng = np.random.default_rng(2)
    t = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    signals = np.sin(t[None, None, :, None] * rng.integers(1, 4, (40, 1, 1, 2)) + rng.random((40, 2, 1, 2)) * 6)
    one = sisc.learn_dictionary(signals, n_bases=3, q=5, n_iter=3, seed=0, n_threads=1)
    for n_threads in (2, 4):
        many = sisc.learn_dictionary(signals, n_bases=3, q=5, n_iter=3, seed=0, n_threads=n_threads)
        assert many.atoms.tobytes() == one.atoms.tobytes()
        assert np.array_equal(many.history, one.history)


def test_initial_dual_is_the_clipped_correlation():
    d = tiny_dictionary()
    rng = np.random.default_rng(7)
    x = rng.standard_normal((3, 2, 12, 1))
    solver = sisc._CodeSolver(sisc.atom_spectra(d.atoms[0], 12), d.lam, d.rho, 12, np.float64)
    u = solver.initial_dual(solver.signal_spectra(x[..., 0]))  # (Ns, B, n)
    A = conv_matrix(d.atoms[0], 12)  # rows (r, n), columns (j, k)
    thr = d.lam / d.rho
    for i in range(3):
        expected = np.clip(A.T @ x[i, :, :, 0].ravel() / d.rho, -thr, thr).reshape(3, 12)
        np.testing.assert_allclose(u[:, :, i].T, expected, atol=1e-12)
    assert np.abs(u).max() <= thr + 1e-15
    assert np.any(np.abs(u) == thr) and np.any(np.abs(u) < thr)  # the box is active, not all of it


def test_objective_decreases_with_iterations_on_learned_atoms(learned):
    x, d = learned
    xn = sisc.normalise(d, x[:30])
    values = []
    counts = sorted({2, 5, 20, sisc.DEFAULT_CODE_ITER, 300})
    for n_iter in counts:
        codes = sisc.encode(d, x[:30], n_iter=n_iter, precision="double")
        values.append(sum(sisc.objective(d.atoms[l], codes[:, l], xn[..., l], d.lam) for l in range(2)))
    assert all(a > b for a, b in zip(values, values[1:])), values
    # the default iteration count is close to converged (TOSCA rings: +4.0% at 15, +8.3% at 10, module docstring)
    assert values[counts.index(sisc.DEFAULT_CODE_ITER)] < 1.15 * values[-1]


def test_encode_refuses_bad_parameters():
    d = tiny_dictionary()
    x = np.zeros((2, 2, 12, 1))
    for kwargs, word in (
        ({"n_iter": 0}, "n_iter"),
        ({"n_iter": 2.5}, "n_iter"),
        ({"n_threads": 0}, "n_threads"),
        ({"precision": "half"}, "precision"),
    ):
        with pytest.raises(sisc.SiscError, match=word):
            sisc.encode(d, x, **kwargs)
    with pytest.raises(sisc.SiscError, match="n_dims"):
        sisc.encode(d, np.zeros((2, 2, 12, 3)))
    with pytest.raises(sisc.SiscError, match="NaN"):
        sisc.encode(d, np.full((2, 2, 12, 1), np.inf))
    with pytest.raises(sisc.SiscError, match="no points"):
        sisc.encode(d, np.zeros((0, 2, 12, 1)))


def test_single_threaded_blas_overlapping_in_two_threads_restores_the_count():
    """Two shapes code in two threads: the first to leave must not restore, the last must."""
    import threading

    from sirf_viewer.engine.parallel.threads import blas_thread_counts, single_threaded_blas

    before = blas_thread_counts()
    if not before:
        pytest.skip("no BLAS loaded")
    a_in, b_in, a_out = threading.Event(), threading.Event(), threading.Event()
    seen = {}

    def first():
        with single_threaded_blas():
            a_in.set()
            b_in.wait(5)
        a_out.set()

    def second():
        a_in.wait(5)
        with single_threaded_blas():
            b_in.set()
            a_out.wait(5)
            seen["inside after the first left"] = blas_thread_counts()

    threads = [threading.Thread(target=first), threading.Thread(target=second)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert seen["inside after the first left"] == [1] * len(before)
    assert blas_thread_counts() == before


def _plain_admm(solver: "sisc._CodeSolver", bf: np.ndarray, z: np.ndarray, u: np.ndarray, n_iter: int):
    """The over-relaxed ADMM of ``_CodeSolver.iterate`` written out plainly (numpy FFTs, complex products)."""
    ns, thr = solver.n_samples, solver.lam / solver.rho
    for _ in range(n_iter):
        v = z - u
        vf = np.fft.rfft(v, axis=0)
        x = v + np.fft.irfft(solver.DH @ (solver.M @ bf - solver.MD @ vf), n=ns, axis=0)
        w = sisc.ALPHA * x + (1 - sisc.ALPHA) * z + u
        z = np.sign(w) * np.maximum(np.abs(w) - thr, 0.0)
        u = w - z
    return z, u


@pytest.mark.parametrize("n_samples", [12, 13])
def test_admm_iterations_equal_the_plain_formula(n_samples):
    """The fused iteration (ducc0 FFTs into buffers, alpha D^H y as one real product) is the ADMM."""
    d = tiny_dictionary(n_bases=5, q=4, n_rings=3, n_samples=n_samples)
    solver = sisc._CodeSolver(sisc.atom_spectra(d.atoms[0], n_samples), d.lam, d.rho, n_samples, np.float64)
    rng = np.random.default_rng(3)
    bf = solver.signal_spectra(rng.standard_normal((7, 3, n_samples)))
    z0 = np.zeros((n_samples, 5, 7))
    u0 = solver.initial_dual(bf)
    want_z, want_u = _plain_admm(solver, bf, z0, u0, 9)
    got_z, got_u = solver.iterate(bf, z0.copy(), u0.copy(), 9)
    assert np.count_nonzero(want_z) > 0
    np.testing.assert_allclose(got_z, want_z, atol=1e-12)
    np.testing.assert_allclose(got_u, want_u, atol=1e-12)


def test_stacked_dual_product_is_the_complex_product():
    rng = np.random.default_rng(4)
    a = (rng.standard_normal((6, 9, 4)) + 1j * rng.standard_normal((6, 9, 4))).astype(np.complex64)
    y = (rng.standard_normal((6, 4, 5)) + 1j * rng.standard_normal((6, 4, 5))).astype(np.complex64)
    real = np.concatenate([a.real, -a.imag], axis=2).astype(np.float32)
    out = np.empty((6, 9, 5), np.complex64)
    np.matmul(real, sisc._stacked_dual(y, np.empty((6, 8, 10), np.float32)), out=out.view(np.float32))
    np.testing.assert_allclose(out, a @ y, rtol=1e-5, atol=1e-5)
