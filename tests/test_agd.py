"""Average geodesic distance: normalisation, exactness with all sources, symmetry, estimate error."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import icosphere
from sirf_viewer.engine.features.agd import average_geodesic_distance, geodesic_fps_fields
from sirf_viewer.engine.geometry.geodesic import GeodesicSolver
from sirf_viewer.engine.geometry.mesh import load_mesh, mesh_from_arrays
from sirf_viewer.engine.geometry.ops import vertex_areas


@pytest.fixture(scope="module")
def ellipsoid():
    V, F = icosphere(3)
    return mesh_from_arrays(V * [2.0, 1.0, 0.6], F)


@pytest.fixture(scope="module")
def exact(ellipsoid):
    return average_geodesic_distance(ellipsoid, n_sources=ellipsoid.n_vertices)


def test_mean_is_exactly_one(ellipsoid):
    agd = average_geodesic_distance(ellipsoid, n_sources=20)
    assert agd.shape == (ellipsoid.n_vertices,) and agd.dtype == np.float64
    assert agd.mean() == pytest.approx(1.0, abs=1e-12)
    weights = vertex_areas(ellipsoid.vertices, ellipsoid.faces)
    area_agd = average_geodesic_distance(ellipsoid, n_sources=20, weighting="area")
    assert np.sum(weights * area_agd) / weights.sum() == pytest.approx(1.0, abs=1e-12)


def test_all_sources_is_the_definition(ellipsoid, exact):
    solver = GeodesicSolver(ellipsoid)
    D = np.array([solver.distance(s) for s in range(ellipsoid.n_vertices)])
    raw = D.mean(axis=0)
    np.testing.assert_allclose(exact, raw / raw.mean(), rtol=1e-12)


def test_ellipsoid_tips_are_farthest(ellipsoid, exact):
    x = ellipsoid.vertices[:, 0]
    assert exact[np.argmax(np.abs(x))] > np.percentile(exact, 99)
    assert exact[np.argmin(np.abs(x))] < np.percentile(exact, 10)


def test_estimate_converges_to_the_exact_value(ellipsoid, exact):
    errors = [np.abs(average_geodesic_distance(ellipsoid, n_sources=n) - exact).mean() for n in (4, 16, 64)]
    assert errors[2] < errors[0]
    assert errors[2] < 0.01


def test_fps_sources_are_spread_and_seeded(ellipsoid):
    solver = GeodesicSolver(ellipsoid)
    a, fields = geodesic_fps_fields(solver, 10, seed=1)
    b, _ = geodesic_fps_fields(solver, 10, seed=1)
    c, _ = geodesic_fps_fields(solver, 10, seed=2)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert len(set(a.tolist())) == 10
    np.testing.assert_allclose(fields[3], solver.distance(int(a[3])))


def test_scale_and_rigid_motion_invariance(ellipsoid):
    base = average_geodesic_distance(ellipsoid, n_sources=16, seed=0)
    moved = mesh_from_arrays(ellipsoid.vertices[:, [1, 2, 0]] * 7.0 + 3.0, ellipsoid.faces)
    np.testing.assert_allclose(average_geodesic_distance(moved, n_sources=16, seed=0), base, rtol=1e-6)


def test_bad_parameters(ellipsoid):
    with pytest.raises(ValueError, match="n_sources"):
        average_geodesic_distance(ellipsoid, n_sources=0)
    with pytest.raises(ValueError, match="weighting"):
        average_geodesic_distance(ellipsoid, weighting="volume")
    with pytest.raises(ValueError, match="sources"):
        average_geodesic_distance(ellipsoid, sources=[ellipsoid.n_vertices])


def test_tosca_estimate_against_a_denser_estimate(tosca_dir):
    """64 FPS sources against 256 (exact 5000-source figures are in the benchmark)."""
    mesh = load_mesh(tosca_dir / "vtx_5k" / "cat0.off")
    solver = GeodesicSolver(mesh)
    coarse = average_geodesic_distance(mesh, solver, n_sources=64)
    fine = average_geodesic_distance(mesh, solver, n_sources=256, seed=1)
    assert np.abs(coarse - fine).mean() < 0.01
    assert np.abs(coarse - fine).max() < 0.05
