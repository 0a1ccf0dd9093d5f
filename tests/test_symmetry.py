"""Side functions from a shape's mirror symmetry, their alignment and the raw matcher using them."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import icosphere
from sirf_viewer.engine.matching.correspondence import laplacian_eigenpairs, match_raw
from sirf_viewer.engine.matching.symmetry import SideParams, align_sides, match_raw_with_sides, odd_functions


@pytest.fixture(scope="module")
def ellipsoid():
    """An ellipsoid with three different axes (mirror-symmetric in x), its eigenpairs and x-mirror."""
    V, F = icosphere(3)
    V = V * np.array([1.6, 1.0, 0.7])
    evals, evecs, mass = laplacian_eigenpairs(V, F, k=24)
    reflected = V * np.array([-1.0, 1.0, 1.0])
    mirror = np.argmin(((reflected[:, None, :] - V[None, :, :]) ** 2).sum(-1), axis=1)
    assert np.allclose(V[mirror], reflected, atol=1e-9)  # the mesh is exactly symmetric
    return V, F, evals, evecs, mass, mirror


def test_odd_functions_change_sign_under_the_mirror(ellipsoid):
    V, F, evals, evecs, mass, mirror = ellipsoid
    points = np.arange(0, V.shape[0], 3)
    where = {int(p): i for i, p in enumerate(points)}
    points = np.array([p for p in points if int(mirror[p]) in where])
    local = np.searchsorted(points, mirror[points])
    side = odd_functions(evals, evecs, mass, points, local, n_functions=3, n_basis=20)
    assert side.shape == (V.shape[0], 3)
    rms = np.sqrt((mass[:, None] * side**2).sum(0) / mass.sum())
    assert np.allclose(rms, 1.0)
    assert np.abs(side[mirror] + side).max() < 1e-6 * np.abs(side).max()  # odd at every vertex
    # the smoothest odd function is the left-right coordinate: it grows with x
    assert abs(np.corrcoef(side[:, 0], V[:, 0])[0, 1]) > 0.95


def test_align_sides_recovers_order_and_sign():
    rng = np.random.default_rng(3)
    source = rng.normal(size=(300, 4))
    order, sign = np.array([2, 0, 3, 1]), np.array([-1.0, 1.0, -1.0, 1.0])
    target = np.empty_like(source)
    target[:, order] = source * sign  # column order[i] = sign[i] * source i
    target += 0.1 * rng.normal(size=target.shape)
    target[:, order[3]] = rng.normal(size=300)  # one function does not correspond
    align = align_sides(source, target, np.ones(300, bool))
    assert np.array_equal(align.order[:3], order[:3])
    assert np.array_equal(align.sign[:3], sign[:3])
    assert np.all(align.weight[:3] == 1.0) and align.weight[3] < 0.5


def test_match_raw_with_sides_tells_mirror_pairs_apart():
    """Points in mirror pairs with nearly equal features: plain nearest neighbours often pick the
    mirror point; with the side functions (order and sign differing on the target) nearly all are right."""
    rng = np.random.default_rng(0)
    n_pairs, dim = 200, 12
    base = rng.normal(size=(n_pairs, dim))
    features = np.vstack([base, base + 0.03 * rng.normal(size=base.shape)])  # mirror pairs look alike
    half = rng.uniform(0.5, 1.5, size=(n_pairs, 2)) * rng.choice([-1, 1], size=(n_pairs, 2))
    side = np.vstack([half, -half])  # odd under the pairing
    perm = rng.permutation(2 * n_pairs)  # target point k is source perm[k]
    tgt_features = features[perm] + 0.05 * rng.normal(size=features.shape)
    tgt_side = np.c_[side[perm, 1], -side[perm, 0]]  # swapped, one sign flipped
    truth = np.argsort(perm)
    plain = match_raw(features.astype(np.float32), tgt_features.astype(np.float32))
    matched, align = match_raw_with_sides(
        features.astype(np.float32), tgt_features.astype(np.float32), side, tgt_side, SideParams(weight=1.2)
    )
    assert 0.55 < np.mean(plain == truth) < 0.9
    assert np.mean(matched == truth) > 0.95
    assert np.array_equal(align.order, [1, 0]) and np.array_equal(align.sign, [-1.0, 1.0])


def test_without_side_functions_it_is_the_plain_nearest_neighbour():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(50, 6)).astype(np.float32), rng.normal(size=(40, 6)).astype(np.float32)
    matched, align = match_raw_with_sides(a, b, np.zeros((50, 0)), np.zeros((40, 0)))
    assert align is None and np.array_equal(matched, match_raw(a, b))


def test_raw_sirf_with_side_functions_on_the_demo_pair():
    """The demo quadrupeds (A symmetric, B posed): side functions remove most left/right swaps
    of raw SI-RF matching (measured 0.913 -> 0.993 of 300 points near the truth).

    With the tracer-free ring start ray (issue 16) this fell to 0.923 and was a strict xfail;
    with a 12-iteration coding (``sisc.CODING_VERSION`` 3, not kept) it was 0.867 -> 0.997 again: the
    side-function alignment on 300 points is sensitive to small changes of the features. With
    the start ray as potpourri3d's tracer traced it (docs/reliability.md): 0.877 -> 0.997 with
    15 iterations, 0.870 -> 0.997 with 12."""
    from pathlib import Path

    from sirf_viewer.engine.api.shape import ShapeAnalysis
    from sirf_viewer.engine.coding.dictionary_file import load_dictionary
    from sirf_viewer.engine.matching.pipeline import MatchOptions, match_shapes

    assets = Path(__file__).resolve().parents[1] / "sirf_viewer" / "assets"
    A, B = (ShapeAnalysis.from_file(assets / name) for name in ("demo_a.off", "demo_b.off"))
    truth = np.loadtxt(assets / "demo_map.txt", dtype=np.int64)
    gt = np.full(A.mesh.n_vertices, -1)
    gt[A.mesh.original_to_clean()[truth[:, 0]]] = B.mesh.original_to_clean()[truth[:, 1]]
    dictionary = load_dictionary(assets / "default_dictionary.npz")
    scale = np.ptp(B.mesh.vertices, axis=0).max()

    def near_truth(n_functions):
        result = match_shapes(
            A,
            B,
            MatchOptions(method="raw", n_samples=300, sides=SideParams(n_functions=n_functions)),
            dictionary=dictionary,
        )
        known = gt[result.source_vertices] >= 0
        error = np.linalg.norm(
            B.mesh.vertices[result.target_vertices] - B.mesh.vertices[gt[result.source_vertices]], axis=1
        )[known]
        return np.mean(error < 0.1 * scale)

    plain, with_sides = near_truth(0), near_truth(6)
    assert with_sides > 0.96
    assert with_sides > plain + 0.03


def test_synchronise_sides_makes_a_partly_mirrored_map_agree_on_one_side():
    """On the demo pair (A symmetric about z, B posed), matches right on the front half and
    mirrored on the back half come back to one side for (nearly) every point, and a map that
    already agrees is left alone."""
    from pathlib import Path

    from scipy.spatial import cKDTree

    from sirf_viewer.engine.api.shape import ShapeAnalysis
    from sirf_viewer.engine.matching.pipeline import feature_points
    from sirf_viewer.engine.matching.symmetry import synchronise_sides

    assets = Path(__file__).resolve().parents[1] / "sirf_viewer" / "assets"
    A, B = (ShapeAnalysis.from_file(assets / name) for name in ("demo_a.off", "demo_b.off"))
    truth = np.loadtxt(assets / "demo_map.txt", dtype=np.int64)
    gt = np.full(A.mesh.n_vertices, -1)
    gt[A.mesh.original_to_clean()[truth[:, 0]]] = B.mesh.original_to_clean()[truth[:, 1]]
    V = A.mesh.vertices
    sym_a = cKDTree(V).query(V * [1.0, 1.0, -1.0] + [0.0, 0.0, 2.0 * V[:, 2].mean()])[1]
    src, tgt = feature_points(A, 200), feature_points(B, 200)
    rows = cKDTree(B.mesh.vertices[tgt])
    right = rows.query(B.mesh.vertices[gt[src]])[1]
    mirrored = rows.query(B.mesh.vertices[gt[sym_a[src]]])[1]
    d_src, d_tgt = A.point_distances(src), B.point_distances(tgt)
    differ = right != mirrored
    assert differ.mean() > 0.5
    back = V[src, 0] < np.median(V[src, 0])
    partial = np.where(back, mirrored, right)
    other = np.where(back, right, mirrored)
    assert 0.3 < np.mean(partial[differ] == right[differ]) < 0.7  # half right, half mirrored
    keep = synchronise_sides(partial, other, d_src, d_tgt)
    chosen = np.where(keep, partial, other)
    on_one_side = max(np.mean(chosen[differ] == right[differ]), np.mean(chosen[differ] == mirrored[differ]))
    assert on_one_side > 0.95
    assert synchronise_sides(right, mirrored, d_src, d_tgt)[differ].mean() > 0.95
