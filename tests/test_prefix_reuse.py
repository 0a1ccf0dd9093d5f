"""Refined matching's seeds reuse the SI-RF and distances of the larger FPS set (nested samples)."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import icosphere

pytestmark = pytest.mark.filterwarnings("ignore::sirf_viewer.engine.geometry.mesh.MeshWarning")


@pytest.fixture(scope="module")
def shape_and_dictionary():
    from sirf_viewer.cli.match import resolve_dictionary
    from sirf_viewer.engine.geometry.mesh import mesh_from_arrays

    V, F = icosphere(3)
    V = V * np.array([1.4, 1.0, 0.7])
    V = V * (1.0 + 0.3 * np.exp(-6 * np.sum((V - [1.0, 0.5, 0.2]) ** 2, axis=1)))[:, None]
    return mesh_from_arrays(V, F, source="bumpy"), resolve_dictionary(None, "sirf")


def test_fps_samples_are_nested(shape_and_dictionary):
    from sirf_viewer.engine.api.shape import ShapeAnalysis
    from sirf_viewer.engine.matching.pipeline import feature_points

    mesh, _ = shape_and_dictionary
    many = feature_points(ShapeAnalysis(mesh), 60)
    assert np.array_equal(feature_points(ShapeAnalysis(mesh), 25), many[:25])


def test_subset_features_and_distances_equal_a_fresh_computation(shape_and_dictionary, monkeypatch):
    from sirf_viewer.engine.api import shape as shape_module
    from sirf_viewer.engine.api.shape import ShapeAnalysis
    from sirf_viewer.engine.matching.pipeline import feature_points, sirf_features_at

    mesh, dictionary = shape_and_dictionary
    fresh = ShapeAnalysis(mesh)
    points = feature_points(fresh, 25)
    expected_f = sirf_features_at(fresh, points, dictionary)
    expected_d = fresh.point_distances(points)

    warm = ShapeAnalysis(mesh)
    many = feature_points(warm, 60)
    sirf_features_at(warm, many, dictionary)
    warm.point_distances(many)

    def no_rings(*args, **kwargs):
        raise AssertionError("the subset must come from the kept 60-point result")

    monkeypatch.setattr(shape_module.ShapeAnalysis, "rings", no_rings)
    # the coding batches 16 points: a last, partial batch rounds differently in float32
    np.testing.assert_allclose(sirf_features_at(warm, many[:25], dictionary), expected_f, rtol=1e-3, atol=1e-5)
    np.testing.assert_array_equal(warm.point_distances(many[:25]), expected_d)
    with pytest.raises(AssertionError, match="kept 60-point"):  # not a prefix: computed
        sirf_features_at(warm, many[1:26], dictionary)


def test_refined_samples_are_capped():
    from sirf_viewer.engine.matching.pipeline import REFINE_SAMPLES, sample_counts

    assert sample_counts("raw", 1000) == (1000, 1000)
    assert sample_counts("spectral", 1000, 600) == (1000, 600)
    assert sample_counts("refined", 2000) == (REFINE_SAMPLES, REFINE_SAMPLES)
    assert sample_counts("refined", 1000, refine_samples=500) == (500, 500)
    assert sample_counts("refined", 1000, 800, refine_samples=500) == (500, 800)
    assert sample_counts("refined", 100) == (100, 100)
