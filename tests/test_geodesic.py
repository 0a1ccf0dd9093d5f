"""Geodesic distances: whole-mesh solvers on a sphere and the local patches used for rings."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import icosphere
from sirf_viewer.engine.geometry.geodesic import GeodesicSolver, edge_graph
from sirf_viewer.engine.geometry.mesh import load_mesh, mesh_from_arrays
from sirf_viewer.engine.geometry.patch import PatchError, center_frame, local_patch, patch_index


@pytest.fixture(scope="module")
def sphere():
    return mesh_from_arrays(*icosphere(4))  # unit sphere, 2562 vertices


def mean_edge(mesh) -> float:
    return float(edge_graph(mesh).data.mean())


@pytest.mark.parametrize("method", ["fmm", "heat"])
def test_sphere_distances_match_great_circles(sphere, method):
    """Both solvers are first-order: max error < h/2, mean error < h/4 (h = mean edge length, 0.075)."""
    solver = GeodesicSolver(sphere)
    V = sphere.vertices
    tolerance = 0.5 * mean_edge(sphere)
    for source in (0, 777, 2000):
        great_circle = np.arccos(np.clip(V @ V[source], -1.0, 1.0))
        distance = solver.distance(source, method)
        assert distance[source] == pytest.approx(0.0, abs=1e-9)
        assert np.abs(distance - great_circle).max() < tolerance
        assert np.abs(distance - great_circle).mean() < 0.5 * tolerance


def test_local_patch_equals_whole_mesh_fast_marching(sphere):
    """Below ``trusted`` the local run is the whole-mesh run (to rounding)."""
    solver = GeodesicSolver(sphere)
    for center in (0, 1234):
        patch = local_patch(sphere, center, 0.5)
        assert patch.trusted > 0.5
        assert patch.vertex_ids.size < sphere.n_vertices / 4  # local, not global
        whole = solver.distance(center, "fmm")[patch.vertex_ids]
        inside = patch.distance < patch.trusted
        assert inside.sum() > 50
        np.testing.assert_allclose(patch.distance[inside], whole[inside], rtol=0, atol=1e-10)


def test_local_patch_on_tosca(tosca_dir):
    mesh = load_mesh(tosca_dir / "vtx_5k" / "cat0.off")
    solver = GeodesicSolver(mesh)
    index = patch_index(mesh, solver.edge_graph)
    radius = 16.4  # 0.08 of cat0's geodesic diameter
    for center in (0, 1950, 2625, 4999):
        patch = local_patch(mesh, center, radius, index)
        assert patch.trusted > radius
        whole = solver.distance(center, "fmm")[patch.vertex_ids]
        inside = patch.distance < patch.trusted
        np.testing.assert_allclose(patch.distance[inside], whole[inside], rtol=0, atol=1e-9)


def test_patch_input_errors(sphere):
    with pytest.raises(PatchError, match="out of range"):
        local_patch(sphere, sphere.n_vertices, 0.5)
    with pytest.raises(PatchError, match="radius"):
        local_patch(sphere, 0, 0.0)
    with pytest.raises(PatchError, match="graph has shape"):
        patch_index(mesh_from_arrays(*icosphere(2)), edge_graph(sphere))


def test_center_frame_is_right_handed_and_outward(sphere):
    index = patch_index(sphere)
    for center in (0, 5, 2000):
        e1, e2, n = center_frame(sphere, index, center)
        np.testing.assert_allclose(np.cross(e1, e2), n, atol=1e-12)
        assert n @ sphere.vertices[center] > 0.99  # outward on the sphere
        assert abs(e1 @ n) < 1e-12
