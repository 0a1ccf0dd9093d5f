"""Laplace-Beltrami eigenpairs and SI-HKS: spectrum facts and scale invariance."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import icosphere
from sirf_viewer.engine.features import hks
from sirf_viewer.engine.geometry.mesh import load_mesh, mesh_from_arrays


def bumpy_ellipsoid(subdivisions: int = 4):
    """Non-symmetric closed surface: an ellipsoid with a few bumps (no repeated eigenvalues)."""
    V, F = icosphere(subdivisions)
    bumps = (
        1.0
        + 0.15 * np.exp(-8 * np.sum((V - [0.6, 0.5, 0.62]) ** 2, axis=1))
        + 0.1 * np.exp(-10 * np.sum((V - [-0.7, 0.1, -0.7]) ** 2, axis=1))
    )
    return mesh_from_arrays(V * bumps[:, None] * [1.6, 1.0, 0.7], F)


def relative_error(a: np.ndarray, b: np.ndarray) -> float:
    """Mean distance between matching rows of a and b over the mean distance between rows of a."""
    spread = np.linalg.norm(a[:, None, :] - a[None, ::7, :], axis=2).mean()
    return float(np.linalg.norm(a - b, axis=1).mean() / spread)


@pytest.fixture(scope="module")
def shape():
    mesh = bumpy_ellipsoid()
    return mesh, hks.eigenpairs(mesh, k=60)


def test_sphere_spectrum_matches_spherical_harmonics():
    mesh = mesh_from_arrays(*icosphere(4, radius=2.0))
    evals, evecs = hks.eigenpairs(mesh, k=16)
    exact = np.repeat([l * (l + 1) / 4.0 for l in range(4)], [1, 3, 5, 7])  # l(l+1)/r^2, multiplicity 2l+1
    assert evals[0] == pytest.approx(0.0, abs=1e-8)
    np.testing.assert_allclose(evals[1:], exact[1:], rtol=0.02)
    assert np.all(np.diff(evals) >= 0)


def test_eigenvectors_are_mass_orthonormal(shape):
    mesh, (evals, evecs) = shape
    _, M = hks.laplacian(mesh)
    assert evals.shape == (60,) and evecs.shape == (mesh.n_vertices, 60)
    np.testing.assert_allclose(evecs.T @ (M @ evecs), np.eye(60), atol=1e-8)


def test_sparse_and_dense_solvers_agree(monkeypatch):
    mesh = bumpy_ellipsoid(3)  # 642 vertices
    monkeypatch.setattr(hks, "DENSE_LIMIT", 0)
    sparse, _ = hks.eigenpairs(mesh, k=30)
    monkeypatch.setattr(hks, "DENSE_LIMIT", 10**9)
    dense, _ = hks.eigenpairs(mesh, k=30)
    np.testing.assert_allclose(dense[1:], sparse[1:], rtol=1e-7)


def test_eigenvalues_scale_with_inverse_squared_length(shape):
    mesh, (evals, _) = shape
    scaled, _ = hks.eigenpairs(mesh_from_arrays(mesh.vertices * 3.0, mesh.faces), k=60)
    np.testing.assert_allclose(scaled[1:] * 9.0, evals[1:], rtol=1e-8)


def test_bad_k_is_a_clear_error(shape):
    mesh, _ = shape
    with pytest.raises(ValueError, match="eigenpairs"):
        hks.eigenpairs(mesh, k=mesh.n_vertices + 1)


def test_log_derivative_matches_finite_difference(shape):
    _, (evals, evecs) = shape
    t0 = hks.spectral_t0(evals, evecs)
    taus = hks.tau_grid()
    log_h = np.log(hks.heat_kernel_signature(evals, evecs[:50], t0 * 2.0**taus))
    mid = t0 * 2.0 ** (0.5 * (taus[1:] + taus[:-1]))
    exact = hks.log_derivative(evals, evecs[:50] ** 2, mid)
    np.testing.assert_allclose(np.diff(log_h, axis=1) / hks.TAU_STEP, exact, atol=2e-3)


def test_window_covers_the_support_of_the_derivative(shape):
    """With the spectral t0 the derivative of log HKS has died out at both ends of the window."""
    _, (evals, evecs) = shape
    t0 = hks.spectral_t0(evals, evecs)
    times = t0 * 2.0 ** hks.tau_grid()
    g = np.abs(hks.log_derivative(evals, evecs**2, times))
    peak = g.max(axis=1).mean()
    assert np.percentile(g[:, 0], 99) < 0.01 * peak
    assert np.percentile(g[:, -1], 99) < 0.01 * peak
    # and a fixed t0 = 0.01 does not (this shape has diameter ~3, the window is misplaced)
    g_fixed = np.abs(hks.log_derivative(evals, evecs**2, 0.01 * 2.0 ** hks.tau_grid()))
    assert np.percentile(g_fixed[:, -1], 99) > 0.1 * peak or np.percentile(g_fixed[:, 0], 99) > 0.1 * peak


def test_si_hks_shape_and_dc_option(shape):
    _, (evals, evecs) = shape
    with_dc = hks.si_hks(evals, evecs)
    without_dc = hks.si_hks(evals, evecs, include_dc=False)
    assert with_dc.shape == (evecs.shape[0], 6) and with_dc.dtype == np.float64
    assert np.isfinite(with_dc).all()
    np.testing.assert_allclose(without_dc[:, :5], with_dc[:, 1:], rtol=1e-12)
    assert with_dc.std(axis=0).min() > 0  # every component varies over the shape


def test_si_hks_is_scale_invariant(shape):
    """Scaling by 2: equal to the original within 1e-6 of the spread between vertices."""
    mesh, (evals, evecs) = shape
    scaled = mesh_from_arrays(mesh.vertices * 2.0, mesh.faces)
    evals2, evecs2 = hks.eigenpairs(scaled, k=60)
    original, rescaled = hks.si_hks(evals, evecs), hks.si_hks(evals2, evecs2)
    assert relative_error(original, rescaled) < 1e-6
    # the plain fixed-t0 SI-HKS is not
    assert relative_error(hks.si_hks(evals, evecs, t0=0.01), hks.si_hks(evals2, evecs2, t0=0.01)) > 1e-2


def test_frozen_t0_small_scale_change_is_absorbed_by_the_fft(shape):
    """Keep t0 fixed and scale the spectrum by 10%: only the |FFT| makes it invariant."""
    _, (evals, evecs) = shape
    t0 = hks.spectral_t0(evals, evecs)
    original = hks.si_hks(evals, evecs, t0=t0)
    shifted = hks.si_hks(evals / 1.1**2, evecs / 1.1, t0=t0)
    assert relative_error(original, shifted) < 0.01


def test_tosca_si_hks_is_scale_invariant(tosca_dir):
    mesh = load_mesh(tosca_dir / "vtx_5k" / "cat0.off")
    evals, evecs = hks.eigenpairs(mesh, k=100)
    scaled = mesh_from_arrays(mesh.vertices * 2.0, mesh.faces)
    evals2, evecs2 = hks.eigenpairs(scaled, k=100)
    assert relative_error(hks.si_hks(evals, evecs), hks.si_hks(evals2, evecs2)) < 1e-6


def test_margin_trades_end_height_for_large_shift_robustness(shape):
    _, (evals, evecs) = shape
    t_plain, t_margin = hks.spectral_t0(evals, evecs), hks.spectral_t0(evals, evecs, margin=2.0)
    errors = []
    for t0 in (t_plain, t_margin):
        original = hks.si_hks(evals, evecs, t0=t0)
        errors.append(relative_error(original, hks.si_hks(evals / 4.0, evecs / 2.0, t0=t0)))
    assert errors[1] < errors[0]
    with pytest.raises(ValueError, match="margin"):
        hks.spectral_t0(evals, evecs, margin=10.0)
