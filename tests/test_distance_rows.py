"""DistanceRowCache: point_distances of overlapping point sets, reusing the rows it has."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import icosphere
from sirf_viewer.engine.geometry import distances
from sirf_viewer.engine.geometry.distances import DistanceRowCache, distance_rows, point_distances
from sirf_viewer.engine.geometry.geodesic import GeodesicSolver
from sirf_viewer.engine.geometry.mesh import mesh_from_arrays


@pytest.fixture(scope="module")
def solver():
    return GeodesicSolver(mesh_from_arrays(*icosphere(3)))  # 642 vertices


def overlapping_sets(n_vertices: int, seed: int = 3) -> list[np.ndarray]:
    """Point sets that share most points, in any order, some with repeats (as a map's images)."""
    rng = np.random.default_rng(seed)
    base = rng.choice(n_vertices, 40, replace=False)
    sets = [base]
    for _ in range(5):
        moved = base.copy()
        change = rng.choice(base.size, 8, replace=False)
        moved[change] = rng.choice(n_vertices, 8)
        sets.append(rng.permutation(moved))
    sets.append(np.concatenate([base[:10], base[:10]]))
    return sets


def test_rows_are_the_dijkstra_rows(solver):
    from scipy.sparse.csgraph import dijkstra

    points = np.array([5, 0, 300, 5])
    rows = distance_rows(solver, points, processes=1)
    assert rows.shape == (4, solver.mesh.n_vertices)
    assert np.array_equal(rows, dijkstra(solver.edge_graph, indices=points))


def test_cached_sets_equal_point_distances_exactly(solver, monkeypatch):
    cache = DistanceRowCache(solver)
    searched = []
    original = distances.distance_rows

    def counting(solver_, points, **kwargs):
        searched.append(np.asarray(points).size)
        return original(solver_, points, **kwargs)

    monkeypatch.setattr(distances, "distance_rows", counting)
    sets = overlapping_sets(solver.mesh.n_vertices)
    for points in sets:
        got = cache(points)
        assert got.tobytes() == point_distances(solver, points).tobytes()
    distinct = np.unique(np.concatenate(sets)).size
    assert sum(searched) == distinct  # every point searched once
    assert searched[0] == 40 and all(n <= 8 for n in searched[1:])


def test_the_cache_holds_at_most_its_bound(solver):
    n = solver.mesh.n_vertices
    cache = DistanceRowCache(solver, max_entries=50 * n)
    assert cache.max_rows == 50
    for points in overlapping_sets(n, seed=4) + overlapping_sets(n, seed=5):
        got = cache(points)
        assert len(cache._rows) <= 50
        assert got.tobytes() == point_distances(solver, points).tobytes()


def test_a_set_larger_than_the_cache_is_computed_directly(solver):
    cache = DistanceRowCache(solver, max_entries=10 * solver.mesh.n_vertices)
    points = np.arange(0, solver.mesh.n_vertices, 20)  # 33 > 10 rows
    assert cache(points).tobytes() == point_distances(solver, points).tobytes()
    assert len(cache._rows) == 0
