"""Parts of a map sent to their mirror image, flipped back (engine/matching/mirrored_parts.py)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from conftest import icosphere
from sirf_viewer.engine.geometry.mesh import mesh_from_arrays
from sirf_viewer.engine.matching.correspondence import CorrespondenceError, gross_distortion, map_orientation
from sirf_viewer.engine.matching.mirrored_parts import (
    PartFlipParams,
    flip_mirrored_parts,
    low_orientation_parts,
    symmetry_map,
)
from sirf_viewer.engine.matching.smoothing import SmoothParams, smoothed_map, smoothing_filter


@pytest.fixture(scope="module")
def shape():
    """A closed surface symmetric under x -> -x (stretched, two bumps placed symmetrically) and
    the mirror permutation of its vertices."""
    from sirf_viewer.engine.api.shape import ShapeAnalysis

    V, F = icosphere(3)
    V = V * np.array([1.4, 1.0, 0.7])
    bumps = [1.0 + 0.25 * np.exp(-8 * np.sum((V - [side, 0.5, 0.2]) ** 2, axis=1)) for side in (1.0, -1.0)]
    V = V * (bumps[0] * bumps[1])[:, None]
    distance, mirror = cKDTree(V).query(V * np.array([-1.0, 1.0, 1.0]))
    assert distance.max() < 1e-6  # the icosphere's vertices are symmetric
    return ShapeAnalysis(mesh_from_arrays(V, F)), mirror.astype(np.int64)


def _tools(analysis):
    mesh = analysis.mesh
    probe = np.arange(0, mesh.n_vertices, 9)
    source_dist = dijkstra(analysis.edge_graph, directed=False, indices=probe)[:, probe]

    def orientation_of(mapping):
        return map_orientation(mesh.vertices, mesh.faces, mesh.vertices, mesh.faces, mapping)

    def score(mapping):
        images, rows = np.unique(mapping[probe], return_inverse=True)
        target_dist = dijkstra(analysis.edge_graph, directed=False, indices=images)[:, images]
        return gross_distortion(source_dist, target_dist, rows.reshape(-1), 0.2)

    smooth = smoothing_filter(analysis.laplacian()[0], analysis.vertex_areas, 30.0)
    return orientation_of, smooth, score


def _keep(mapping, progress=None):
    return mapping


def _resmooth(analysis):
    """The pipeline's resmoothing: Dirichlet-smoothed ZoomOut of the shape onto itself."""
    _, basis = analysis.eigenpairs(40)
    laplacian, areas = analysis.laplacian()[0], analysis.vertex_areas
    params = SmoothParams(k=40)

    def resmooth(mapping, progress=None):
        return smoothed_map(basis, basis, laplacian, laplacian, areas, areas, analysis.mesh.vertices, mapping, params)

    return resmooth


def _half_mirrored(analysis, mirror):
    """The identity with the cap x > 0.4 sent to its mirror image: two caps folded onto one."""
    identity = np.arange(analysis.mesh.n_vertices)
    part = analysis.mesh.vertices[:, 0] > 0.4
    broken = identity.copy()
    broken[part] = mirror[part]
    return identity, broken, part


def test_symmetry_map_extends_a_point_symmetry_to_every_vertex(shape):
    analysis, mirror = shape
    n = analysis.mesh.n_vertices
    half = np.flatnonzero(analysis.mesh.vertices[:, 0] > 0)[::4]
    points = np.concatenate([half, mirror[half]])  # a symmetric point set
    sym = np.concatenate([np.arange(half.size) + half.size, np.arange(half.size)])
    dense = symmetry_map(analysis.edge_graph, points, sym)
    assert dense.shape == (n,) and np.isin(dense, points).all()
    assert np.array_equal(dense[points], mirror[points])
    gap = np.linalg.norm(analysis.mesh.vertices[dense] - analysis.mesh.vertices[mirror], axis=1)
    assert np.median(gap) < 0.25 and gap.max() < 0.6  # within a point spacing of the true mirror
    with pytest.raises(CorrespondenceError, match="symmetry"):
        symmetry_map(analysis.edge_graph, points, sym[:-1])


def test_a_mirrored_part_reads_unoriented_and_is_found(shape):
    analysis, mirror = shape
    identity, broken, part = _half_mirrored(analysis, mirror)
    orientation_of, smooth, _ = _tools(analysis)
    assert low_orientation_parts(analysis.edge_graph, orientation_of(identity), smooth, PartFlipParams()) == []
    parts = low_orientation_parts(analysis.edge_graph, orientation_of(broken), smooth, PartFlipParams())
    assert len(parts) == 1
    found = np.zeros(part.size, bool)
    found[parts[0]] = True
    assert np.mean(found[part]) > 0.9 and np.mean(part[found]) > 0.8  # the smoothed cue spreads a little
    # a part smaller than min_share is not tried
    tiny = PartFlipParams(min_share=0.9)
    assert low_orientation_parts(analysis.edge_graph, orientation_of(broken), smooth, tiny) == []


def test_at_most_max_parts_are_tried_the_largest_first(shape):
    analysis, mirror = shape
    V = analysis.mesh.vertices
    two = np.arange(V.shape[0])
    caps = [V[:, 0] > 0.9, V[:, 0] < -1.1]  # the two ends, of different sizes, sent to their mirror images
    for cap in caps:
        two[cap] = mirror[cap]
    orientation_of, smooth, _ = _tools(analysis)
    parts = low_orientation_parts(analysis.edge_graph, orientation_of(two), smooth, PartFlipParams())
    assert len(parts) == 2 and parts[0].size >= parts[1].size
    largest = low_orientation_parts(analysis.edge_graph, orientation_of(two), smooth, PartFlipParams(max_parts=1))
    assert len(largest) == 1 and np.array_equal(largest[0], parts[0])
    with pytest.raises(CorrespondenceError, match="part flip"):
        PartFlipParams(max_parts=0)


def test_the_mirrored_part_is_flipped_back(shape):
    analysis, mirror = shape
    identity, broken, part = _half_mirrored(analysis, mirror)
    orientation_of, smooth, score = _tools(analysis)
    assert score(broken) > 0.05 and score(identity) == 0.0
    resmooth = _resmooth(analysis)
    assert np.mean(resmooth(broken) == identity) < 0.9  # the smoothing alone keeps the fold
    fixed, summary = flip_mirrored_parts(broken, mirror, analysis.edge_graph, orientation_of, smooth, resmooth, score)
    assert np.mean(fixed == identity) > 0.97
    assert summary["score_before"] == score(broken) and summary["score_after"] < 0.01
    assert summary["rounds"][0]["flipped"] is not None and summary["flipped"] > 0.8 * part.mean()
    assert summary["rounds"][-1]["flipped"] is None  # stopped when nothing scored better
    assert len(summary["rounds"]) <= PartFlipParams().max_rounds


def test_a_flip_is_taken_only_when_it_scores_better(shape):
    analysis, mirror = shape
    identity, broken, _ = _half_mirrored(analysis, mirror)
    orientation_of, smooth, _ = _tools(analysis)

    def flat(mapping):
        return 0.5

    same, summary = flip_mirrored_parts(broken, mirror, analysis.edge_graph, orientation_of, smooth, _keep, flat)
    assert np.array_equal(same, broken) and summary["flipped"] == 0.0
    assert summary["rounds"] == [{"parts": summary["rounds"][0]["parts"], "scores": [0.5], "flipped": None}]
    right, summary = flip_mirrored_parts(identity, mirror, analysis.edge_graph, orientation_of, smooth, _keep, flat)
    assert np.array_equal(right, identity) and summary["rounds"][0]["parts"] == []
    none, summary = flip_mirrored_parts(
        broken, mirror, analysis.edge_graph, orientation_of, smooth, _keep, flat, PartFlipParams(max_rounds=0)
    )
    assert np.array_equal(none, broken) and summary["rounds"] == []


def test_bad_input_is_refused(shape):
    analysis, mirror = shape
    orientation_of, smooth, score = _tools(analysis)
    bad = np.full(analysis.mesh.n_vertices, mirror.size)
    with pytest.raises(CorrespondenceError, match="mirror map"):
        flip_mirrored_parts(bad, mirror, analysis.edge_graph, orientation_of, smooth, _keep, score)
    with pytest.raises(CorrespondenceError, match="part flip"):
        PartFlipParams(stiffness=0.0)
