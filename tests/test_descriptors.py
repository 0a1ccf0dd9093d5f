"""The 8-vector f(x): layout, determinism, invariances, progress and cancellation."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import icosphere
from sirf_viewer.engine.features.agd import average_geodesic_distance
from sirf_viewer.engine.features.descriptors import DESCRIPTOR_NAMES, DescriptorParams, vertex_descriptors
from sirf_viewer.engine.geometry.geodesic import GeodesicSolver
from sirf_viewer.engine.features.hks import eigenpairs, si_hks
from sirf_viewer.engine.geometry.mesh import load_mesh, mesh_from_arrays
from sirf_viewer.engine.progress import Cancelled
from sirf_viewer.engine.features.sdf import sdf_normalized

PARAMS = DescriptorParams(n_eigenpairs=40, agd_sources=16)


@pytest.fixture(scope="module")
def shape():
    V, F = icosphere(3)
    V = V * (1 + 0.25 * np.sin(2 * V[:, [0]] + 1) * np.cos(3 * V[:, [2]])) * [1.7, 1.0, 0.8]
    return mesh_from_arrays(V, F)


@pytest.fixture(scope="module")
def base(shape):
    return vertex_descriptors(shape, seed=0, params=PARAMS)


def test_names_and_layout(shape, base):
    assert DESCRIPTOR_NAMES == ("SDF", "SI-HKS 1", "SI-HKS 2", "SI-HKS 3", "SI-HKS 4", "SI-HKS 5", "SI-HKS 6", "AGD")
    assert base.shape == (shape.n_vertices, 8) and base.dtype == np.float64
    assert np.isfinite(base).all()
    assert base[:, 7].mean() == pytest.approx(1.0, abs=1e-12)
    evals, evecs = eigenpairs(shape, 40)
    np.testing.assert_allclose(base[:, 1:7], si_hks(evals, evecs), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(base[:, 0], sdf_normalized(shape, seed=0), rtol=1e-12)
    np.testing.assert_allclose(base[:, 7], average_geodesic_distance(shape, n_sources=16), rtol=1e-12)


def test_deterministic_given_seed(shape, base):
    again = vertex_descriptors(shape, solver=GeodesicSolver(shape), seed=0, params=PARAMS)
    np.testing.assert_allclose(again, base, rtol=1e-10, atol=1e-12)
    other = vertex_descriptors(shape, seed=3, params=PARAMS)
    assert not np.allclose(other[:, 0], base[:, 0], rtol=1e-12)  # the SDF ray pattern moved


def test_precomputed_eigenpairs_are_used(shape, base):
    eig = eigenpairs(shape, 40)
    np.testing.assert_allclose(vertex_descriptors(shape, eig=eig, params=PARAMS), base, rtol=1e-6, atol=1e-9)
    with pytest.raises(ValueError, match="eigenvectors"):
        vertex_descriptors(shape, eig=(eig[0], eig[1][:10]), params=PARAMS)


def test_invariant_to_rigid_motion_and_scale(shape, base):
    q, _ = np.linalg.qr(np.random.default_rng(0).standard_normal((3, 3)))
    moved = mesh_from_arrays(shape.vertices @ q.T * 5.0 + [1.0, 2.0, -3.0], shape.faces)
    other = vertex_descriptors(moved, seed=0, params=PARAMS)
    spread = base.std(axis=0)
    assert np.all(np.abs(other - base).max(axis=0) < 1e-3 * spread)


def test_progress_stages_and_cancel(shape):
    seen: list[tuple[str, float]] = []
    vertex_descriptors(shape, params=PARAMS, progress=lambda stage, f: seen.append((stage, f)))
    stages = [s for s, _ in seen]
    for name in ("eigenpairs", "SI-HKS", "SDF", "AGD"):
        assert name in stages
    fractions = [f for _, f in seen]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0

    def cancel(stage: str, fraction: float) -> None:
        if stage == "SDF":
            raise Cancelled()

    with pytest.raises(Cancelled):
        vertex_descriptors(shape, params=PARAMS, progress=cancel)


def test_tosca_descriptors(tosca_dir):
    mesh = load_mesh(tosca_dir / "vtx_5k" / "cat0.off")
    f = vertex_descriptors(mesh, params=DescriptorParams(agd_sources=32))
    assert f.shape == (mesh.n_vertices, 8) and np.isfinite(f).all()
    assert (f.std(axis=0) > 0).all()
    # columns carry different information: no two are almost perfectly correlated
    corr = np.corrcoef(f.T)
    assert np.abs(corr[np.triu_indices(8, 1)]).max() < 0.995
