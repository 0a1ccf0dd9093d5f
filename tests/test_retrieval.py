"""SS-BoF, vocabularies and soft assignments on small synthetic inputs."""

from __future__ import annotations

import csv
import json
import re

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from sirf_viewer.engine.geometry.distances import point_distances
from sirf_viewer.engine.retrieval.ssbof import (
    RetrievalInputError,
    bag_of_features,
    l2_distance_matrix,
    learn_vocabulary,
    pooled_codes,
    soft_assignment,
    spatial_kernel,
    ss_bof,
)


def random_theta(rng, n_points, n_words):
    T = rng.random((n_points, n_words))
    return T / T.sum(axis=1, keepdims=True)


def random_distances(rng, n_points):
    X = rng.random((n_points, 3))
    return cdist(X, X)


def test_ss_bof_is_the_pair_sum():
    rng = np.random.default_rng(1)
    T, D = random_theta(rng, 7, 4), random_distances(rng, 7)
    F = np.zeros((4, 4))
    for i in range(7):
        for j in range(7):
            F += np.outer(T[i], T[j]) * np.exp(-(D[i, j] ** 2) / 0.3**2)
    F /= F.sum()
    vec = ss_bof(T, D, sigma=0.3, normalise="sum")
    rows, cols = np.triu_indices(4)
    assert np.allclose(vec[rows == cols], np.diag(F))
    assert np.allclose(vec[rows != cols], np.sqrt(2) * F[rows[rows != cols], cols[rows != cols]])
    assert np.linalg.norm(vec) == pytest.approx(np.linalg.norm(F))  # Frobenius norm kept
    assert np.linalg.norm(ss_bof(T, D, sigma=0.3)) == pytest.approx(1.0)


def test_ss_bof_ignores_point_order_and_count():
    rng = np.random.default_rng(2)
    T, D = random_theta(rng, 20, 5), random_distances(rng, 20)
    base = ss_bof(T, D, sigma=0.2)
    perm = rng.permutation(20)
    assert np.allclose(ss_bof(T[perm], D[np.ix_(perm, perm)], sigma=0.2), base)
    twice = np.r_[np.arange(20), np.arange(20)]  # every point sampled twice
    assert np.allclose(ss_bof(T[twice], D[np.ix_(twice, twice)], sigma=0.2), base)
    # a wide kernel forgets space: F -> outer product of the bag of features
    wide = ss_bof(T, D, sigma=1e6, normalise="sum")
    bof = bag_of_features(T)
    rows, cols = np.triu_indices(5)
    assert np.allclose(wide[rows == cols], bof**2)


def test_ss_bof_sees_spatial_arrangement():
    # same words, different layout: word 0 next to word 1 vs far from it
    T = np.eye(2)[[0, 1, 0, 1]]
    near = np.array([[0, 0.01, 1, 1], [0.01, 0, 1, 1], [1, 1, 0, 0.01], [1, 1, 0.01, 0]])
    T_far = np.eye(2)[[0, 0, 1, 1]]
    a, b = ss_bof(T, near, 0.1), ss_bof(T_far, near, 0.1)
    assert np.allclose(bag_of_features(T), bag_of_features(T_far))
    assert np.linalg.norm(a - b) > 0.5


def test_pooled_codes_are_shift_invariant_word_distributions():
    rng = np.random.default_rng(3)
    codes = rng.normal(size=(6, 2, 3, 10)) * (rng.random((6, 2, 3, 10)) < 0.3)
    codes[4] = 0.0  # a point with no active basis
    theta = pooled_codes(codes)
    assert theta.shape == (6, 6)
    assert np.allclose(theta.sum(axis=1), [1, 1, 1, 1, 0, 1])
    assert np.allclose(pooled_codes(np.roll(codes, 4, axis=3)), theta)
    assert (theta >= 0).all()
    # word index = dim * n_bases + basis
    one = np.zeros((1, 2, 3, 10))
    one[0, 1, 2, 5] = -2.0
    assert np.argmax(pooled_codes(one)[0]) == 1 * 3 + 2
    # invalid or NaN points get zero rows
    codes[1, 0, 0, 0] = np.nan
    theta = pooled_codes(codes, valid=np.array([True, True, False, True, True, True]))
    assert np.allclose(theta.sum(axis=1), [1, 0, 0, 1, 0, 1])
    with pytest.raises(RetrievalInputError):
        pooled_codes(codes[0])


def test_vocabulary_recovers_blobs_and_is_seeded():
    rng = np.random.default_rng(4)
    centres = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0]], float)
    X = np.concatenate([c + 0.3 * rng.normal(size=(50, 3)) for c in centres])
    X[0] = np.nan  # dropped
    vocab = learn_vocabulary(X, n_words=3, seed=7)
    again = learn_vocabulary(X, n_words=3, seed=7)
    assert np.array_equal(vocab.words, again.words)
    found = vocab.words * vocab.scale + vocab.mean
    assert cdist(centres, found).min(axis=1).max() < 0.5
    theta = soft_assignment(X, vocab)
    assert np.allclose(theta[1:].sum(axis=1), 1.0) and np.allclose(theta[0], 0.0)
    # each point's strongest word is its blob's word
    blob = np.repeat(np.arange(3), 50)
    word_of_blob = np.argmin(cdist(centres, found), axis=1)
    assert (np.argmax(theta[1:], axis=1) == word_of_blob[blob[1:]]).all()
    with pytest.raises(RetrievalInputError):
        soft_assignment(X[:, :2], vocab)
    with pytest.raises(RetrievalInputError):
        learn_vocabulary(X[:2], n_words=3)


def test_retrieval_separates_two_synthetic_classes():
    rng = np.random.default_rng(5)
    D = random_distances(rng, 30)
    vectors = []
    for shape in range(6):
        favour = shape % 2  # class 0 favours words 0-1, class 1 words 2-3
        T = random_theta(rng, 30, 4)
        T[:, 2 * favour : 2 * favour + 2] += 2.0
        vectors.append(ss_bof(T / T.sum(axis=1, keepdims=True), D, 0.3))
    dist = l2_distance_matrix(np.array(vectors))
    assert np.allclose(dist, cdist(vectors, vectors), atol=1e-7)
    same = np.equal.outer(np.arange(6) % 2, np.arange(6) % 2) & ~np.eye(6, dtype=bool)
    assert dist[same].max() < dist[~same & ~np.eye(6, dtype=bool)].min()


@pytest.mark.parametrize("method, tolerance", [("heat", 0.02), ("fmm", 0.02), ("dijkstra", 0.06)])
def test_point_distances_on_a_sphere(sphere_arrays, method, tolerance):
    from sirf_viewer.engine.geometry.geodesic import GeodesicSolver
    from sirf_viewer.engine.geometry.mesh import mesh_from_arrays

    mesh = mesh_from_arrays(*sphere_arrays)
    points = np.array([0, 5, 100, 2000])
    D = point_distances(GeodesicSolver(mesh), points, method=method) / np.pi
    V = mesh.vertices[points]
    exact = np.arccos(np.clip(V @ V.T, -1, 1)) / np.pi  # great circle / diameter
    assert np.allclose(D, D.T) and np.allclose(np.diag(D), 0, atol=1e-2)
    assert np.abs(D - exact).max() < tolerance
    with pytest.raises(ValueError, match="distance method"):
        point_distances(GeodesicSolver(mesh), points, method="euclid")


def test_kernel_rejects_bad_sigma():
    with pytest.raises(RetrievalInputError):
        spatial_kernel(np.zeros((2, 2)), 0.0)
    with pytest.raises(RetrievalInputError):
        ss_bof(np.ones((3, 2)), np.zeros((2, 2)))


def synthetic_cache(tmp_path, names, rng, n_points=40, n_words=16, with_sums=True):
    """A batch cache whose shapes favour words (and SI-HKS values) by class name."""
    from sirf_viewer.engine.retrieval.batch import (
        BatchParams,
        BatchSummary,
        MeshResult,
        write_manifest,
        write_npz_atomic,
    )

    cache = tmp_path / "cache"
    cache.mkdir()
    classes = sorted({re.sub(r"\d+\.off$", "", n) for n in names})
    results = []
    for k, name in enumerate(names):
        c = classes.index(re.sub(r"\d+\.off$", "", name))
        X = rng.random((n_points, 3))
        theta = rng.random((n_points, n_words)) * 0.2
        theta[:, c % n_words] += 1.0
        sihks = rng.normal(size=(n_points, 6)) * 0.1 + c
        entry = {
            "point_distances": cdist(X, X).astype(np.float16),
            "sihks": sihks,
            "code_words": (theta / theta.sum(axis=1, keepdims=True)).astype(np.float32),
        }
        if with_sums:  # unnormalised sums, positive and negative parts: a random mass per point
            mass = theta * rng.uniform(0.5, 2.0, size=(n_points, 1))
            entry["signed_code_sums"] = np.hstack([0.7 * mass, 0.3 * mass]).astype(np.float32)
            entry["ring_ok"] = np.ones(n_points, bool)
        write_npz_atomic(cache / f"h{k}.npz", entry)
        results.append(MeshResult(file=name, status="done", cache=f"h{k}.npz"))
    results.append(MeshResult(file="broken.off", status="failed", error="MeshError: bad"))
    write_manifest(cache, tmp_path, BatchParams(), BatchSummary(results))
    return cache


def test_cli_retrieve_writes_the_report(tmp_path, capsys):
    from sirf_viewer.cli import main

    names = [f"{c}{i}.off" for c in ("cat", "dog", "wolf") for i in range(4)]
    cache = synthetic_cache(tmp_path, names, np.random.default_rng(6))
    report = tmp_path / "report"
    assert main(["retrieve", str(cache), "-o", str(report), "--words", "5"]) == 0
    metrics = json.loads((report / "metrics.json").read_text())
    assert set(metrics) == {"sirf", "sihks"}
    for row in metrics.values():
        assert set(row) == {"NN", "FT", "ST", "E", "DCG"}
        assert all(0.0 <= v <= 100.0 for v in row.values())
    assert metrics["sirf"]["NN"] == 100.0 and metrics["sirf"]["FT"] == 100.0  # classes are well apart
    with open(report / "distances_sirf.csv") as handle:
        rows = list(csv.reader(handle))
    assert rows[0] == ["file"] + names and [r[0] for r in rows[1:]] == names
    D = np.array([[float(x) for x in r[1:]] for r in rows[1:]])
    assert np.allclose(D, D.T) and np.allclose(np.diag(D), 0.0)
    assert (report / "precision_recall.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    per_class = (report / "per_class.csv").read_text().splitlines()
    assert len(per_class) == 1 + 2 * 3
    assert "SI-RF" in (report / "table.md").read_text()
    assert "1 shape(s) failed" in capsys.readouterr().out


def test_cli_retrieve_with_a_labels_file_and_a_class_of_one(tmp_path):
    from sirf_viewer.cli import main

    names = [f"{c}{i}.off" for c in ("cat", "dog") for i in range(3)]
    cache = synthetic_cache(tmp_path, names, np.random.default_rng(7))
    labels = tmp_path / "labels.csv"
    # cat2 in a class of its own; dog2 not listed (left out)
    labels.write_text("file,class\ncat0.off,feline\ncat1.off,feline\ncat2.off,odd\ndog0.off,canine\ndog1,canine\n")
    report = tmp_path / "report"
    assert main(["retrieve", str(cache), "--labels", str(labels), "-o", str(report), "--words", "4"]) == 0
    with open(report / "distances_sihks.csv") as handle:
        header = next(csv.reader(handle))
    assert header[1:] == ["cat0.off", "cat1.off", "cat2.off", "dog0.off", "dog1.off"]
    rows = [r.split(",") for r in (report / "per_class.csv").read_text().splitlines()[1:]]
    odd = [r for r in rows if r[1] == "odd"]
    assert odd and odd[0][2] == "1" and odd[0][3] == "nan"


def test_class_labels_from_names():
    from sirf_viewer.engine.retrieval.ssbof import class_labels_from_names

    assert class_labels_from_names(["cat0.off", "cat10.off", "horse_3.ply", "7.off"]) == ["cat", "cat", "horse", "7"]
    assert class_labels_from_names(["dogs/a1.off", "cats/b.off"]) == ["dogs", "cats"]
    assert class_labels_from_names(["vtx/cat0.off", "vtx/dog2.off"]) == ["cat", "dog"]


def test_balance_dimensions_and_power():
    from sirf_viewer.engine.retrieval.ssbof import balance_dimensions

    rng = np.random.default_rng(8)
    theta = random_theta(rng, 5, 6)
    theta[2, :3] = 0.0  # dimension 0 silent at point 2
    balanced = balance_dimensions(theta, 2)
    blocks = balanced.reshape(5, 2, 3).sum(axis=2)
    assert np.allclose(blocks[[0, 1, 3, 4]], 0.5) and np.allclose(blocks[2], [0.0, 0.5])
    assert np.allclose(
        balanced.reshape(5, 2, 3)[0, 1] / balanced.reshape(5, 2, 3)[0, 1].sum(), theta[0, 3:] / theta[0, 3:].sum()
    )  # proportions inside a block kept
    with pytest.raises(RetrievalInputError):
        balance_dimensions(theta, 4)
    D = random_distances(rng, 5)
    plain, damped = ss_bof(theta, D, 0.3), ss_bof(theta, D, 0.3, power=0.5)
    assert np.linalg.norm(damped) == pytest.approx(1.0)
    F = ss_bof(theta, D, 0.3, normalise="sum")
    expected = np.sqrt(F)  # entries are >= 0
    rows, cols = np.triu_indices(6)
    diag = rows == cols
    assert np.allclose(damped[diag] / damped[diag].max(), expected[diag] / expected[diag].max())
    assert not np.allclose(plain, damped)


def test_vocabulary_projection_and_unstandardised_features():
    from sirf_viewer.engine.retrieval.ssbof import principal_axes

    rng = np.random.default_rng(9)
    # three blobs in a 2-D plane embedded in 20 dimensions, plus small isotropic noise
    plane = np.linalg.qr(rng.normal(size=(20, 2)))[0]
    centres = np.array([[0, 0], [8, 0], [0, 8]], float)
    blob = np.repeat(np.arange(3), 60)
    X = (centres[blob] + rng.normal(size=(180, 2))) @ plane.T + 0.05 * rng.normal(size=(180, 20)) + 3.0
    axes = principal_axes(X - X.mean(axis=0), 2)
    assert np.allclose(axes.T @ axes, np.eye(2), atol=1e-10)  # orthonormal
    assert np.allclose(np.linalg.svd(plane.T @ axes)[1], 1.0, atol=1e-2)  # spans the blobs' plane
    assert np.array_equal(axes, principal_axes(X - X.mean(axis=0), 2))  # deterministic signs
    vocab = learn_vocabulary(X, n_words=3, seed=1, standardise=False, n_components=2)
    assert vocab.projection.shape == (20, 2) and vocab.words.shape == (3, 2)
    assert np.allclose(vocab.scale, 1.0) and np.allclose(vocab.mean, X.mean(axis=0))
    theta = soft_assignment(X, vocab)
    assert np.allclose(theta.sum(axis=1), 1.0)
    strongest = np.argmax(theta, axis=1)
    assert all(len(set(strongest[blob == b])) == 1 for b in range(3))  # one word per blob
    assert len(set(strongest)) == 3
    with pytest.raises(RetrievalInputError, match="n_components"):
        learn_vocabulary(X, n_words=3, n_components=21)


def test_vocabulary_descriptors_separate_classes_and_skip_nan_points():
    from sirf_viewer.engine.retrieval.ssbof import vocabulary_descriptors

    rng = np.random.default_rng(10)
    features, distances = [], []
    for shape in range(6):
        X = rng.normal(size=(30, 12))
        X[:, shape % 2] += 6.0  # the two classes differ in where their features lie
        X[:3] = np.nan  # points without a feature (failed rings)
        features.append(X)
        distances.append(random_distances(rng, 30))
    vectors, vocab = vocabulary_descriptors(
        features, distances, n_words=4, sigma=0.5, seed=0, samples_per_shape=20, standardise=False, n_components=3
    )
    assert vectors.shape == (6, 4 * 5 // 2) and np.allclose(np.linalg.norm(vectors, axis=1), 1.0)
    assert vocab.projection.shape == (12, 3)
    again, _ = vocabulary_descriptors(
        features, distances, n_words=4, sigma=0.5, seed=0, samples_per_shape=20, standardise=False, n_components=3
    )
    assert np.array_equal(vectors, again)  # seeded
    dist = l2_distance_matrix(vectors)
    same = np.equal.outer(np.arange(6) % 2, np.arange(6) % 2) & ~np.eye(6, dtype=bool)
    assert dist[same].max() < dist[~same & ~np.eye(6, dtype=bool)].min()
    # a NaN point votes for no word: the shape's SS-BoF equals that of its finite points alone
    kept = [X[3:] for X in features]
    kept_d = [D[3:, 3:] for D in distances]
    theta_all = soft_assignment(features[0], vocab)
    assert np.allclose(theta_all[:3], 0.0)
    assert np.allclose(ss_bof(theta_all, distances[0], 0.1), ss_bof(soft_assignment(kept[0], vocab), kept_d[0], 0.1))


def test_code_sums_keep_the_mass_that_pooled_codes_normalise_away():
    from sirf_viewer.engine.retrieval.ssbof import code_sums

    rng = np.random.default_rng(11)
    codes = (rng.normal(size=(5, 2, 3, 10)) * (rng.random((5, 2, 3, 10)) < 0.4)).astype(np.float32)
    sums = code_sums(codes)
    assert sums.shape == (5, 6) and sums.dtype == np.float64 and (sums >= 0).all()
    assert np.allclose(sums, np.abs(codes.astype(np.float64)).sum(axis=3).reshape(5, 6), rtol=1e-6)
    assert np.allclose(code_sums(np.roll(codes, 3, axis=3)), sums, rtol=1e-6)  # shift invariant
    assert np.allclose(code_sums(3.0 * codes), 3.0 * sums, rtol=1e-6)  # mass kept ...
    assert np.allclose(pooled_codes(3.0 * codes), pooled_codes(codes))  # ... unlike pooled codes
    assert np.allclose(pooled_codes(codes), sums / sums.sum(axis=1, keepdims=True))


def test_dimension_weights_equalise_mean_mass_per_dimension():
    from sirf_viewer.engine.retrieval.ssbof import dimension_weights

    rng = np.random.default_rng(12)
    sums = [rng.random((8, 6)) * [1, 1, 1, 50, 50, 50] for _ in range(3)]  # dimension 1 is 50x louder
    valid = [np.ones(8, bool) for _ in range(3)]
    valid[0][0] = False
    sums[0][0] = 1e6  # an invalid point: ignored
    w = dimension_weights(sums, 2, valid)
    assert w.shape == (6,) and np.allclose(w[:3], w[0]) and np.allclose(w[3:], w[3])
    kept = np.concatenate([S[v] for S, v in zip(sums, valid)]) * w
    assert np.allclose(kept.reshape(-1, 2, 3).sum(axis=2).mean(axis=0), 0.5)
    with pytest.raises(RetrievalInputError):
        dimension_weights(sums, 4)


def test_sirf_mass_descriptors_see_code_mass():
    from sirf_viewer.engine.retrieval.ssbof import sirf_mass_descriptors, sirf_descriptors

    rng = np.random.default_rng(13)
    D = random_distances(rng, 20)
    base = rng.random((20, 6))
    loud = base.copy()
    loud[:10] *= 4.0  # same word proportions at every point, more code mass on half the points
    per_point = sirf_descriptors([base, loud], [D, D], n_dims=2)
    assert np.allclose(per_point[0], per_point[1])  # per-point normalisation cannot tell them apart
    vectors, w = sirf_mass_descriptors([base, loud], [D, D], n_dims=2)
    assert np.allclose(np.linalg.norm(vectors, axis=1), 1.0) and w.shape == (6,)
    assert np.linalg.norm(vectors[0] - vectors[1]) > 0.01
    # a global scale of all codes changes nothing (F is normalised per shape)
    again, _ = sirf_mass_descriptors([base * 7.0, loud], [D, D], n_dims=2, weights=w)
    assert np.allclose(again[0], vectors[0])
    # invalid points take no part
    valid = [np.arange(20) >= 5, np.ones(20, bool)]
    masked, _ = sirf_mass_descriptors([base, loud], [D, D], valid=valid, n_dims=2, weights=w)
    alone, _ = sirf_mass_descriptors([base[5:]], [D[5:, 5:]], n_dims=2, weights=w)
    assert np.allclose(masked[0], alone[0])


def test_cli_retrieve_sirf_word_choices(tmp_path, capsys):
    from sirf_viewer.cli import main

    names = [f"{c}{i}.off" for c in ("cat", "dog") for i in range(3)]
    cache = synthetic_cache(tmp_path, names, np.random.default_rng(14), with_sums=False)
    # an older cache without signed_code_sums: the default (signed) says what to do; pooled works
    assert main(["retrieve", str(cache), "-o", str(tmp_path / "r1"), "--words", "4"]) == 2
    assert "--sirf-words pooled" in capsys.readouterr().err
    assert main(["retrieve", str(cache), "-o", str(tmp_path / "r2"), "--words", "4", "--sirf-words", "pooled"]) == 0
    settings = json.loads((tmp_path / "r2" / "settings.json").read_text())
    assert settings["sirf_words"] == "pooled"
    assert json.loads((tmp_path / "r2" / "metrics.json").read_text())["sirf"]["NN"] == 100.0
    (tmp_path / "full").mkdir()
    cache = synthetic_cache(tmp_path / "full", names, np.random.default_rng(14))
    for words in ("signed", "mass"):
        out = tmp_path / f"r-{words}"
        assert main(["retrieve", str(cache), "-o", str(out), "--words", "4", "--sirf-words", words]) == 0
        assert json.loads((out / "metrics.json").read_text())["sirf"]["FT"] == 100.0


def test_signed_code_sums_split_the_absolute_sums_by_sign():
    from sirf_viewer.engine.retrieval.ssbof import code_sums, signed_code_sums

    rng = np.random.default_rng(15)
    codes = rng.normal(size=(4, 2, 3, 10)) * (rng.random((4, 2, 3, 10)) < 0.5)
    signed = signed_code_sums(codes)
    assert signed.shape == (4, 12) and (signed >= 0).all()
    assert np.allclose(signed[:, :6] + signed[:, 6:], code_sums(codes))
    assert np.allclose(signed_code_sums(-codes), np.hstack([signed[:, 6:], signed[:, :6]]))  # sign swaps halves
    assert np.allclose(signed_code_sums(np.roll(codes, 7, axis=3)), signed)  # shift invariant
    one = np.zeros((1, 2, 3, 10))
    one[0, 1, 0, 4] = -2.5  # a subtracted atom: word (dim 1, basis 0) in the negative half
    assert np.flatnonzero(signed_code_sums(one)[0]).tolist() == [6 + 1 * 3 + 0]


def test_fill_failed_points_takes_the_nearest_valid_point():
    from sirf_viewer.engine.retrieval.ssbof import fill_failed_points

    # points on a line at 0, 1, 2, 3.5, 10; points 1 and 3 failed (3 has a NaN row too)
    x = np.array([0.0, 1.0, 2.0, 3.5, 10.0])
    D = np.abs(x[:, None] - x[None, :])
    values = np.arange(10.0).reshape(5, 2)
    values[3] = np.nan
    valid = np.array([True, False, True, True, True])
    filled = fill_failed_points(values, D, valid)
    # point 1 is at distance 1 from both 0 and 2: the tie goes to the first (0); point 3's NaN row
    # makes it invalid, and its nearest valid point is 2 (1.5 away, against 6.5 for point 4)
    assert np.array_equal(filled, values[[0, 0, 2, 2, 4]])
    assert np.isnan(values[3]).all()  # the input is not modified
    assert np.array_equal(
        fill_failed_points(values[[0, 2, 4]], D[np.ix_([0, 2, 4], [0, 2, 4])], np.ones(3, bool)), values[[0, 2, 4]]
    )  # all valid: unchanged
    with pytest.raises(RetrievalInputError, match="no valid point"):
        fill_failed_points(values, D, np.zeros(5, bool))
    with pytest.raises(RetrievalInputError, match="do not match"):
        fill_failed_points(values, D[:4, :4], valid)


def test_fill_failed_points_inverse_distance_mean_of_the_k_nearest():
    from sirf_viewer.engine.retrieval.ssbof import fill_failed_points

    # points on a line at 0, 1, 3, 4, 10; point 1 failed: its 2 nearest valid points are 0 (1 away)
    # and 3 (2 away), weights 1/1 and 1/2 -> (2/3, 1/3)
    x = np.array([0.0, 1.0, 3.0, 4.0, 10.0])
    D = np.abs(x[:, None] - x[None, :])
    values = np.array([[0.0, 3.0], [99.0, 99.0], [6.0, 0.0], [9.0, 9.0], [30.0, 30.0]])
    valid = np.array([True, False, True, True, True])
    filled = fill_failed_points(values, D, valid, n_neighbours=2)
    assert np.allclose(filled[1], 2 / 3 * values[0] + 1 / 3 * values[2])
    assert np.array_equal(np.delete(filled, 1, axis=0), np.delete(values, 1, axis=0))  # valid rows kept
    # 3 neighbours add point 3 (3 away): weights 1, 1/2, 1/3
    w = np.array([1.0, 0.5, 1 / 3])
    assert np.allclose(fill_failed_points(values, D, valid, 3)[1], (w / w.sum()) @ values[[0, 2, 3]])
    # more neighbours than valid points: all of them; 1 neighbour: the nearest
    w = 1.0 / np.array([1.0, 2.0, 3.0, 9.0])
    assert np.allclose(fill_failed_points(values, D, valid, 50)[1], (w / w.sum()) @ values[[0, 2, 3, 4]])
    assert np.array_equal(fill_failed_points(values, D, valid, 1)[1], values[0])
    # a valid point at distance 0 (a duplicate) takes all the weight
    D0 = D.copy()
    D0[1, 2] = D0[2, 1] = 0.0
    assert np.allclose(fill_failed_points(values, D0, valid, 3)[1], values[2])
    with pytest.raises(RetrievalInputError, match="n_neighbours"):
        fill_failed_points(values, D, valid, 0)


def test_word_variation_weights_favour_words_whose_share_varies():
    from sirf_viewer.engine.retrieval.ssbof import word_variation_weights

    # 2 blocks of 3 words, 4 shapes; block 0: word 0 always half of the block, words 1 and 2 trade places
    block0 = np.array([[2.0, 1.0, 1.0], [2.0, 2.0, 0.0], [2.0, 0.0, 2.0], [2.0, 1.5, 0.5]])
    block1 = np.array([[1.0, 1.0, 1.0]] * 4) * np.array([[1.0], [5.0], [0.1], [3.0]])  # same shares, any mass
    M = np.hstack([block0 * np.array([[1.0], [10.0], [0.5], [2.0]]), block1])  # block masses do not matter
    w = word_variation_weights(M, 2, power=1.0)
    share = block0 / block0.sum(axis=1, keepdims=True)
    assert np.allclose(w[:3], share.std(axis=0) / share.mean(axis=0))
    assert w[0] == 0.0 and w[1] > 0 and w[2] > 0 and np.allclose(w[3:], 0.0)
    assert np.allclose(word_variation_weights(M, 2), w**2)  # default power 2
    assert np.allclose(word_variation_weights(M, 2, power=0.0), 1.0)
    unused = M.copy()
    unused[:, 4] = 0.0  # a word no shape uses: weight 0, no NaN
    assert word_variation_weights(unused, 2)[4] == 0.0 and np.isfinite(word_variation_weights(unused, 2)).all()
    with pytest.raises(RetrievalInputError, match="n_shapes >= 2"):
        word_variation_weights(M[:1], 2)
    with pytest.raises(RetrievalInputError, match="equal blocks"):
        word_variation_weights(M, 4)
    with pytest.raises(RetrievalInputError, match="non-negative"):
        word_variation_weights(-M, 2)


def test_sign_blocks_by_dimension_groups_each_dimension_words():
    from sirf_viewer.engine.retrieval.ssbof import sign_blocks_by_dimension

    n_dims, n_bases = 3, 2
    # column names 'sign dim basis' in the sign-major order of signed_code_sums
    names = [(s, d, b) for s in range(2) for d in range(n_dims) for b in range(n_bases)]
    S = np.array([[100 * s + 10 * d + b for s, d, b in names]], dtype=float)
    out = sign_blocks_by_dimension(S, n_dims)
    expected = [100 * s + 10 * d + b for d in range(n_dims) for s in range(2) for b in range(n_bases)]
    assert out[0].tolist() == expected
    with pytest.raises(RetrievalInputError):
        sign_blocks_by_dimension(np.ones((2, 10)), 3)


def test_block_ss_bof_is_the_concatenation_of_normalised_block_ss_bofs():
    from sirf_viewer.engine.retrieval.ssbof import block_ss_bof

    rng = np.random.default_rng(21)
    T, D = rng.random((30, 12)), random_distances(rng, 30)
    vec = block_ss_bof(T, D, 3, sigma=0.3, power=0.5)
    parts = [ss_bof(T[:, 4 * b : 4 * (b + 1)], D, 0.3, power=0.5) for b in range(3)]
    assert vec.shape == (3 * 10,)
    assert np.allclose(vec, np.concatenate(parts) / np.sqrt(3))
    assert np.isclose(np.linalg.norm(vec), 1.0)
    # each block is normalised on its own: scaling one block's words changes nothing
    scaled = T.copy()
    scaled[:, 4:8] *= 50.0
    assert np.allclose(block_ss_bof(scaled, D, 3, 0.3, 0.5), vec)
    # one block is the plain SS-BoF
    assert np.allclose(block_ss_bof(T, D, 1, 0.3, 0.5), ss_bof(T, D, 0.3, power=0.5))
    with pytest.raises(RetrievalInputError, match="equal blocks"):
        block_ss_bof(T, D, 5)


def test_sirf_block_descriptors_fill_failed_rings_and_keep_shift_and_order_invariance():
    from sirf_viewer.engine.retrieval.ssbof import sirf_block_descriptors, signed_code_sums

    rng = np.random.default_rng(22)
    n_points, n_dims, n_bases, n_shifts = 25, 2, 3, 8
    codes = rng.normal(size=(n_points, n_dims, n_bases, n_shifts)) * (
        rng.random((n_points, n_dims, n_bases, n_shifts)) < 0.3
    )
    D = random_distances(rng, n_points)
    S = signed_code_sums(codes)
    ok = np.ones(n_points, bool)
    ok[[3, 7]] = False
    broken = S.copy()
    broken[[3, 7]] = rng.random((2, S.shape[1])) * 100.0  # garbage where the rings failed
    one = dict(n_neighbours=1, word_weights="none")  # nearest valid point; one shape: no collection weights
    (vec,) = sirf_block_descriptors([broken], [D], [ok], sigma=0.3, n_dims=n_dims, **one)
    assert vec.shape == (2 * n_dims * n_bases * (n_bases + 1) // 2,)  # 2 n_dims blocks of n_bases words
    assert np.isclose(np.linalg.norm(vec), 1.0)
    (per_dim,) = sirf_block_descriptors([broken], [D], [ok], sigma=0.3, n_dims=n_dims, blocks="dimension", **one)
    assert per_dim.shape == (n_dims * (2 * n_bases) * (2 * n_bases + 1) // 2,)
    with pytest.raises(RetrievalInputError, match="unknown SI-RF blocks"):
        sirf_block_descriptors([broken], [D], [ok], blocks="atom", **one)
    with pytest.raises(RetrievalInputError, match="unknown SI-RF word weights"):
        sirf_block_descriptors([broken], [D], [ok], word_weights="idf")
    with pytest.raises(RetrievalInputError, match="n_shapes >= 2"):  # collection weights need a collection
        sirf_block_descriptors([broken], [D], [ok], sigma=0.3, n_dims=n_dims)
    # the failed points' garbage is ignored: they carry their nearest valid point's sums
    nearest = [min(np.flatnonzero(ok), key=lambda j: D[i, j]) for i in (3, 7)]
    repaired = S.copy()
    repaired[[3, 7]] = S[nearest]
    (clean,) = sirf_block_descriptors([repaired], [D], None, sigma=0.3, n_dims=n_dims, **one)
    assert np.allclose(vec, clean)
    # dropping them instead is a different descriptor (their points leave the histogram)
    (dropped,) = sirf_block_descriptors([broken], [D], [ok], sigma=0.3, n_dims=n_dims, fill_failed=False, **one)
    assert not np.allclose(dropped, vec)
    # ring start point (circular shift of the codes) and point order do not matter
    order = rng.permutation(n_points)
    shifted = signed_code_sums(np.roll(codes, 3, axis=3))
    for blocks in ("dimension-sign", "dimension"):
        (again,) = sirf_block_descriptors(
            [shifted[order]], [D[np.ix_(order, order)]], None, 0.3, n_dims=n_dims, blocks=blocks, **one
        )
        (plain,) = sirf_block_descriptors([S], [D], None, 0.3, n_dims=n_dims, blocks=blocks, **one)
        assert np.allclose(again, plain)


def test_sirf_block_descriptors_collection_word_weights_and_idw_fill():
    from sirf_viewer.engine.retrieval.ssbof import (
        block_ss_bof,
        fill_failed_points,
        sirf_block_descriptors,
        word_variation_weights,
    )

    rng = np.random.default_rng(24)
    n_dims, n_bases, n_points = 2, 3, 20
    sums = [rng.random((n_points, 2 * n_dims * n_bases)) * (rng.random((n_points, 1)) + 0.5) for _ in range(4)]
    dists = [random_distances(rng, n_points) for _ in range(4)]
    oks = [rng.random(n_points) > 0.2 for _ in range(4)]
    vecs = sirf_block_descriptors(sums, dists, oks, sigma=0.3, n_dims=n_dims)  # defaults: idw 5, variation^2
    filled = [fill_failed_points(S, D, ok, 5) for S, D, ok in zip(sums, dists, oks)]
    w = word_variation_weights(np.array([F.sum(axis=0) for F in filled]), 2 * n_dims, 2.0)
    expected = [block_ss_bof(F * w, D, 2 * n_dims, 0.3, 0.5) for F, D in zip(filled, dists)]
    assert np.allclose(vecs, expected)
    # given weights are used as they are (a query described with a reference collection's weights)
    assert np.allclose(
        sirf_block_descriptors(sums[:1], dists[:1], oks[:1], 0.3, n_dims=n_dims, weights=w), expected[:1]
    )
    # the weights change the descriptor, the fill too
    unweighted = sirf_block_descriptors(sums, dists, oks, 0.3, n_dims=n_dims, word_weights="none")
    assert np.allclose(unweighted, [block_ss_bof(F, D, 2 * n_dims, 0.3, 0.5) for F, D in zip(filled, dists)])
    assert not np.allclose(unweighted, vecs)
    nearest = sirf_block_descriptors(sums, dists, oks, 0.3, n_dims=n_dims, n_neighbours=1, word_weights="none")
    assert not np.allclose(nearest, unweighted)
    with pytest.raises(RetrievalInputError, match="word weights for"):
        sirf_block_descriptors(sums, dists, oks, 0.3, n_dims=n_dims, weights=w[:-1])


def test_cli_retrieve_block_and_failed_ring_choices(tmp_path):
    from sirf_viewer.cli import main
    from sirf_viewer.engine.retrieval.collection import RetrievalOptions, load_entries, shape_vectors

    def global_descriptors(paths, sigma, n_words, seed, **choices):
        return shape_vectors(load_entries(paths), RetrievalOptions(sigma=sigma, n_words=n_words, seed=seed, **choices))

    from sirf_viewer.engine.retrieval.ssbof import sirf_mass_descriptors

    names = [f"{c}{i}.off" for c in ("cat", "dog") for i in range(3)]
    cache = synthetic_cache(tmp_path, names, np.random.default_rng(23))
    out = tmp_path / "r-default"
    assert main(["retrieve", str(cache), "-o", str(out), "--words", "4"]) == 0
    settings = json.loads((out / "settings.json").read_text())
    assert (settings["sirf_blocks"], settings["failed_rings"]) == ("dimension-sign", "idw")
    assert (settings["fill_neighbours"], settings["sirf_word_weights"], settings["sirf_weight_power"]) == (
        5,
        "variation",
        2.0,
    )
    table = (out / "table.md").read_text()
    assert "one block per dimension and sign" in table and "word weights CV^2" in table
    paths = sorted(cache.glob("h*.npz"), key=lambda p: int(p.stem[1:]))
    # --sirf-blocks none --failed-rings drop is the previous default: one SS-BoF with dimension weights
    old = global_descriptors(paths, 0.1, 4, 0, sirf_blocks="none", failed_rings="drop")["sirf"]
    entries = [np.load(p) for p in paths]
    expected, _ = sirf_mass_descriptors(
        [e["signed_code_sums"] for e in entries],
        [e["point_distances"].astype(float) for e in entries],
        [e["ring_ok"] for e in entries],
        0.1,
        n_dims=16,
        power=0.5,
    )
    assert np.allclose(old, expected)
    for words in ("signed", "mass"):
        blocks = global_descriptors(paths, 0.1, 4, 0, sirf_words=words)["sirf"]
        assert blocks.shape[0] == len(names) and np.allclose(np.linalg.norm(blocks, axis=1), 1.0)
        assert not np.allclose(blocks[:, : old.shape[1]], old[:, : blocks.shape[1]])
    # the default is the engine's default: idw fill of 5, variation word weights squared
    from sirf_viewer.engine.retrieval.ssbof import sirf_block_descriptors

    default = global_descriptors(paths, 0.1, 4, 0)["sirf"]
    assert np.allclose(
        default,
        sirf_block_descriptors(
            [e["signed_code_sums"] for e in entries],
            [e["point_distances"].astype(float) for e in entries],
            [e["ring_ok"] for e in entries],
            0.1,
        ),
    )
    plain = global_descriptors(paths, 0.1, 4, 0, sirf_word_weights="none")["sirf"]
    assert not np.allclose(plain, default)
    for choice in (
        ["--sirf-blocks", "none"],
        ["--sirf-blocks", "dimension"],
        ["--failed-rings", "drop"],
        ["--sirf-words", "mass"],
        ["--failed-rings", "nearest"],
        ["--sirf-word-weights", "none"],
        ["--fill-neighbours", "3", "--sirf-weight-power", "1"],
    ):
        report = tmp_path / ("r" + "".join(choice))
        assert main(["retrieve", str(cache), "-o", str(report), "--words", "4", *choice]) == 0
        assert json.loads((report / "metrics.json").read_text())["sirf"]["FT"] == 100.0
    for bad in (["--fill-neighbours", "0"], ["--sirf-weight-power", "-1"]):
        assert main(["retrieve", str(cache), "-o", str(tmp_path / "bad"), "--words", "4", *bad]) == 2


def test_cli_retrieve_shows_progress(tmp_path, capsys, monkeypatch):
    from sirf_viewer.cli import main

    monkeypatch.setenv("SIRF_PROGRESS", "1")
    names = [f"{c}{i}.off" for c in ("cat", "dog") for i in range(3)]
    cache = synthetic_cache(tmp_path, names, np.random.default_rng(2))
    assert main(["retrieve", str(cache), "-o", str(tmp_path / "report"), "--words", "3"]) == 0
    err = capsys.readouterr().err
    assert "retrieve" in err and "shape vectors" in err, err
