"""Big meshes are matched on a decimated copy: the copy's vertices are the mesh's own, every vertex
finds its nearest copy vertex, and a proxied match reports a right map in the mesh's own ids."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest
from scipy.sparse.csgraph import dijkstra

from sirf_viewer.engine.api.shape import ShapeAnalysis
from sirf_viewer.engine.geometry.geodesic import edge_graph
from sirf_viewer.engine.geometry.mesh import load_mesh
from sirf_viewer.engine.geometry.proxy import ProxyError, decimated_proxy, lift_dense_map
from sirf_viewer.engine.matching.pipeline import MatchError, MatchOptions, match_shapes

ASSETS = Path(__file__).resolve().parents[1] / "sirf_viewer" / "assets"


@functools.lru_cache(maxsize=1)
def _demo_a():
    mesh = load_mesh(ASSETS / "demo_a.off")
    return mesh, edge_graph(mesh)


def test_the_proxy_keeps_vertices_in_place_and_leads_back_to_the_nearest():
    mesh, graph = _demo_a()
    proxy = decimated_proxy(mesh, 1500, graph)
    assert 1400 <= proxy.mesh.n_vertices <= 1600 and proxy.mesh.repairs == ()
    np.testing.assert_array_equal(proxy.mesh.vertices, mesh.vertices[proxy.full_ids])  # not moved: the same bits
    assert np.unique(proxy.full_ids).size == proxy.full_ids.size
    # each vertex's proxy vertex is (one of) the nearest along the edges
    from_proxy = dijkstra(graph, indices=proxy.full_ids)
    chosen = from_proxy[proxy.nearest, np.arange(mesh.n_vertices)]
    np.testing.assert_allclose(chosen, from_proxy.min(axis=0), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(proxy.nearest[proxy.full_ids], np.arange(proxy.full_ids.size))


def test_the_proxy_is_deterministic_and_refuses_a_size_it_cannot_have():
    mesh, graph = _demo_a()
    first, second = decimated_proxy(mesh, 2000, graph), decimated_proxy(mesh, 2000, graph)
    np.testing.assert_array_equal(first.mesh.faces, second.mesh.faces)
    np.testing.assert_array_equal(first.full_ids, second.full_ids)
    with pytest.raises(ProxyError, match="demo_a.off"):
        decimated_proxy(mesh, mesh.n_vertices, graph)


def test_the_identity_of_the_proxies_lifts_to_the_identity_of_the_meshes():
    mesh, graph = _demo_a()
    proxy = decimated_proxy(mesh, 1500, graph)
    lifted = lift_dense_map(mesh, proxy, mesh, proxy, np.arange(proxy.mesh.n_vertices))
    assert np.mean(lifted == np.arange(mesh.n_vertices)) > 0.95  # measured 0.975
    assert np.mean(proxy.full_ids[proxy.nearest] == np.arange(mesh.n_vertices)) < 0.4  # the nearest alone: 0.32


def test_where_the_proxy_map_tears_a_vertex_takes_its_nearest_proxy_vertex_image():
    mesh, graph = _demo_a()
    proxy = decimated_proxy(mesh, 1500, graph)
    scrambled = np.random.default_rng(0).permutation(proxy.mesh.n_vertices)  # tears everywhere
    lifted = lift_dense_map(mesh, proxy, mesh, proxy, scrambled)
    assert np.mean(lifted == proxy.full_ids[scrambled[proxy.nearest]]) > 0.99


def test_proxy_options_are_checked():
    with pytest.raises(MatchError, match="proxy_vertices"):
        MatchOptions(proxy_vertices=50)
    with pytest.raises(MatchError, match="max_vertices"):
        MatchOptions(max_vertices=5000, proxy_vertices=8000)
    assert MatchOptions(max_vertices=None).max_vertices is None


def _demo_truth() -> np.ndarray:
    pairs = np.loadtxt(ASSETS / "demo_map.txt", dtype=np.int64)
    truth = np.empty(pairs.shape[0], dtype=np.int64)
    truth[pairs[:, 0]] = pairs[:, 1]
    return truth


def _within(shape_b: ShapeAnalysis, source: np.ndarray, target: np.ndarray, truth: np.ndarray) -> float:
    """Share of matches within 0.1 of B's size (Euclidean) of the truth (the demo meshes keep file ids)."""
    size = np.ptp(shape_b.mesh.vertices, axis=0).max()
    error = np.linalg.norm(shape_b.mesh.vertices[target] - shape_b.mesh.vertices[truth[source]], axis=1)
    return float(np.mean(error < 0.1 * size))


@pytest.mark.slow
def test_a_proxied_refined_match_is_a_right_dense_map_on_the_full_meshes():
    a, b = (ShapeAnalysis.from_file(ASSETS / name) for name in ("demo_a.off", "demo_b.off"))
    options = MatchOptions(method="refined", n_samples=300, max_vertices=3000, proxy_vertices=2500)
    result = match_shapes(a, b, options)
    assert result.matched_on is not None and all(2300 <= n <= 2700 for n in result.matched_on)
    np.testing.assert_array_equal(result.source_vertices, np.arange(a.mesh.n_vertices))
    assert result.target_vertices.min() >= 0 and result.target_vertices.max() < b.mesh.n_vertices
    assert np.unique(result.target_vertices).size > 0.4 * b.mesh.n_vertices * 2500 / 4713
    truth = _demo_truth()
    assert _within(b, result.source_vertices, result.target_vertices, truth) > 0.9
    assert _within(b, result.sparse_source, result.sparse_target, truth) > 0.8
    assert result.timings["proxy"] >= 0
    explicit = np.array([0, 17, 4000, 4712])
    picked = match_shapes(a, b, options, source_vertices=explicit)
    np.testing.assert_array_equal(picked.source_vertices, explicit)
    np.testing.assert_array_equal(picked.target_vertices, result.target_vertices[explicit])


@pytest.mark.slow
def test_a_raw_match_through_proxies_reports_own_vertices_and_small_shapes_are_not_proxied():
    a, b = (ShapeAnalysis.from_file(ASSETS / name) for name in ("demo_a.off", "demo_b.off"))
    proxied = match_shapes(a, b, MatchOptions(n_samples=300, max_vertices=3000, proxy_vertices=2500))
    assert proxied.matched_on is not None and proxied.source_vertices.size == 300
    _, proxy_a = a.proxy(2500)
    assert np.isin(proxied.source_vertices, proxy_a.full_ids).all()  # FPS points of the copy, in A's ids
    assert _within(b, proxied.source_vertices, proxied.target_vertices, _demo_truth()) > 0.6
    plain = match_shapes(a, b, MatchOptions(n_samples=300, method="spectral"))
    assert plain.matched_on is None
