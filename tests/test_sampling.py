"""Farthest point sampling: the FPS property, determinism, seeds and errors."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse.csgraph import dijkstra

from conftest import icosphere
from sirf_viewer.engine.geometry.geodesic import edge_graph
from sirf_viewer.engine.geometry.mesh import load_mesh, mesh_from_arrays
from sirf_viewer.engine.progress import Cancelled
from sirf_viewer.engine.geometry.sampling import farthest_point_sampling


@pytest.fixture(scope="module")
def sphere():
    return mesh_from_arrays(*icosphere(3))  # 642 vertices


def test_each_point_is_farthest_from_the_previous_ones(sphere):
    graph = edge_graph(sphere)
    points = farthest_point_sampling(sphere, 40, seed=3, graph=graph)
    full = dijkstra(graph, indices=points)  # (40, n) exact edge-graph distances
    for k in range(1, points.size):
        to_set = full[:k].min(axis=0)
        assert to_set[points[k]] == pytest.approx(to_set.max(), rel=1e-12, abs=1e-12)


def test_covering_radius_does_not_grow(sphere):
    graph = edge_graph(sphere)
    points = farthest_point_sampling(sphere, 60, graph=graph)
    full = dijkstra(graph, indices=points)
    radii = [full[:k].min(axis=0).max() for k in range(1, points.size + 1)]
    assert np.all(np.diff(radii) <= 1e-12)


def test_deterministic_and_seed_picks_the_first_point(sphere):
    a = farthest_point_sampling(sphere, 50, seed=7)
    b = farthest_point_sampling(sphere, 50, seed=7)
    np.testing.assert_array_equal(a, b)
    assert a.dtype == np.int64 and a.shape == (50,)
    assert a[0] == np.random.default_rng(7).integers(sphere.n_vertices)
    firsts = {int(farthest_point_sampling(sphere, 1, seed=s)[0]) for s in range(6)}
    assert len(firsts) > 1


def test_distinct_points_and_all_vertices(sphere):
    everything = farthest_point_sampling(sphere, sphere.n_vertices, seed=1)
    np.testing.assert_array_equal(np.sort(everything), np.arange(sphere.n_vertices))


def test_same_result_with_or_without_graph(sphere):
    np.testing.assert_array_equal(
        farthest_point_sampling(sphere, 30, seed=2),
        farthest_point_sampling(sphere, 30, seed=2, graph=edge_graph(sphere)),
    )


def test_too_many_points_is_a_clear_error(sphere):
    with pytest.raises(ValueError, match=r"cannot sample 643 points from a mesh with 642 vertices"):
        farthest_point_sampling(sphere, 643)
    for bad in (0, -1, 2.5):
        with pytest.raises(ValueError, match="n_points"):
            farthest_point_sampling(sphere, bad)
    with pytest.raises(ValueError, match="graph has shape"):
        farthest_point_sampling(sphere, 5, graph=edge_graph(mesh_from_arrays(*icosphere(1))))


def test_progress_and_cancel(sphere):
    seen = []
    farthest_point_sampling(sphere, 200, progress=lambda stage, f: seen.append((stage, f)))
    assert seen[-1] == ("farthest point sampling", 1.0)
    assert all(b >= a for (_, a), (_, b) in zip(seen, seen[1:]))

    def cancel(stage, fraction):
        if fraction > 0.3:
            raise Cancelled()

    with pytest.raises(Cancelled):
        farthest_point_sampling(sphere, 200, progress=cancel)


def test_tosca_points_are_spread(tosca_dir):
    mesh = load_mesh(tosca_dir / "vtx_5k" / "cat0.off")
    graph = edge_graph(mesh)
    points = farthest_point_sampling(mesh, 1000, graph=graph)
    assert np.unique(points).size == 1000
    # every vertex is within the final covering radius, and no two samples are closer than it
    full = dijkstra(graph, indices=points[:200])
    cover = full.min(axis=0).max()
    pair = full[:, points[:200]] + np.diag(np.full(200, np.inf))
    assert pair.min() >= cover - 1e-9
