"""The matching pipeline's orchestration helpers (the end-to-end path is tested through `sirf match`)."""

from __future__ import annotations

import functools
import threading

import numpy as np
import pytest

from sirf_viewer.engine.matching.pipeline import MatchError, _both_shapes, normalise_descriptor, normalise_method
from sirf_viewer.engine.progress import Cancelled


class _Shape:
    def __init__(self, value: float) -> None:
        self.value = value


def test_both_shapes_runs_in_two_threads_and_reports_the_mean_fraction():
    seen_threads: set[str] = set()
    reports: list[tuple[str, float]] = []
    barrier = threading.Barrier(2, timeout=5)

    def compute(shape, points, progress):
        seen_threads.add(threading.current_thread().name)
        barrier.wait()  # both run at the same time, or this times out
        for fraction in (0.5, 1.0):
            progress("descriptors", fraction)
        return points * shape.value

    a, b = _both_shapes(
        compute,
        (_Shape(2.0), np.arange(3.0)),
        (_Shape(3.0), np.ones(2)),
        lambda stage, fraction: reports.append((stage, fraction)),
    )
    np.testing.assert_array_equal(a, [0.0, 2.0, 4.0])
    np.testing.assert_array_equal(b, [3.0, 3.0])
    assert len(seen_threads) == 2
    fractions = [f for _, f in reports]
    assert max(fractions) == 1.0 and all(0.0 <= f <= 1.0 for f in fractions)
    assert fractions[-1] == 1.0 and min(fractions) == 0.25  # the first report: one shape half done


def test_both_shapes_passes_on_a_cancel_from_either_thread():
    def compute(shape, points, progress):
        if shape.value < 0:
            raise Cancelled("stop")
        return points

    with pytest.raises(Cancelled):
        _both_shapes(compute, (_Shape(1.0), np.zeros(1)), (_Shape(-1.0), np.zeros(1)), None)


def test_names_are_normalised_and_unknown_ones_refused():
    assert normalise_descriptor("SI-RF") == "sirf" and normalise_descriptor("SI_HKS") == "sihks"
    assert normalise_method(" Refined ") == "refined"
    with pytest.raises(MatchError, match="unknown descriptor"):
        normalise_descriptor("wks")
    with pytest.raises(MatchError, match="unknown method"):
        normalise_method("icp")


@functools.lru_cache(maxsize=1)
def _demo_mirror_case():
    """The demo pair (A symmetric about z, B posed) on 150 points each: the pair, the target's
    self-symmetry, the right and the mirrored rows of every source point, and the truth."""
    from pathlib import Path

    from scipy.spatial import cKDTree

    from sirf_viewer.engine.api.shape import ShapeAnalysis
    from sirf_viewer.engine.matching.correspondence import SpectralParams, turning_sense
    from sirf_viewer.engine.coding.dictionary_file import load_dictionary
    from sirf_viewer.engine.features.descriptors import AGD_COLUMN
    from sirf_viewer.engine.matching.pipeline import MatchedPoints, feature_points, sirf_features_at
    from sirf_viewer.engine.matching.symmetry import self_symmetry

    assets = Path(__file__).resolve().parents[1] / "sirf_viewer" / "assets"
    A, B = (ShapeAnalysis.from_file(assets / name) for name in ("demo_a.off", "demo_b.off"))
    truth = np.loadtxt(assets / "demo_map.txt", dtype=np.int64)  # file ids: A vertex -> B vertex
    gt = np.full(A.mesh.n_vertices, -1)
    gt[A.mesh.original_to_clean()[truth[:, 0]]] = B.mesh.original_to_clean()[truth[:, 1]]
    V = A.mesh.vertices
    reflected = V * [1.0, 1.0, -1.0] + [0.0, 0.0, 2.0 * V[:, 2].mean()]
    sym_a = cKDTree(V).query(reflected)[1]  # A's mirror symmetry
    src, tgt = feature_points(A, 150), feature_points(B, 150)
    dictionary = load_dictionary(assets / "default_dictionary.npz")
    f_tgt = np.array(sirf_features_at(B, tgt, dictionary))
    failed = ~np.isfinite(f_tgt).all(axis=1)  # failed rings: column means
    f_tgt[failed] = np.nanmean(f_tgt[~failed], axis=0)
    d_src, d_tgt = A.point_distances(src), B.point_distances(tgt)
    turn_src = turning_sense(V, A.mesh.faces, A.vertex_descriptors()[:, AGD_COLUMN], src)
    turn_tgt = turning_sense(B.mesh.vertices, B.mesh.faces, B.vertex_descriptors()[:, AGD_COLUMN], tgt)
    rows = cKDTree(B.mesh.vertices[tgt])
    right = rows.query(B.mesh.vertices[gt[src]])[1]
    mirrored = rows.query(B.mesh.vertices[gt[sym_a[src]]])[1]
    sym = self_symmetry(f_tgt, 21, d_tgt, turn_tgt, SpectralParams(n_candidates=10, sigma=0.05))
    pair = MatchedPoints(A, B, src, tgt, d_src, d_tgt, turn_src, turn_tgt)
    return pair, sym, right, mirrored, gt, sym_a


def _near_truth(pair, gt, rows_found):
    """Fraction of the source points whose found target point is within 0.1 of B's size of the truth."""
    B, src, tgt = pair.target, pair.source_points, pair.target_points
    error = np.linalg.norm(B.mesh.vertices[tgt[rows_found]] - B.mesh.vertices[gt[src]], axis=1)
    return np.mean(error < 0.1 * np.ptp(B.mesh.vertices, axis=0).max())


@pytest.mark.slow
def test_mirror_test_undoes_a_whole_shape_mirror_match():
    """Matches sent to the mirror image of the truth (demo quadruped, A is symmetric about z)
    come back to the right side; right matches stay."""
    from sirf_viewer.engine.matching.pipeline import mirror_test

    pair, sym, right, mirrored, gt, _ = _demo_mirror_case()
    assert np.mean(right != mirrored) > 0.5

    def near_truth(rows_found):
        return _near_truth(pair, gt, rows_found)

    assert near_truth(mirrored) < 0.5
    assert near_truth(mirror_test(pair, mirrored, sym, synchronise=False)) > 0.7  # B is posed: its symmetry is rough
    assert near_truth(mirror_test(pair, right, sym, synchronise=False)) > 0.8
    # with reference matches (right on most points) the vote decides, either way round
    reference = right.copy()
    reference[::4] = mirrored[::4]
    # (the side synchronisation may move a few points where B's rough symmetry disagrees)
    from_mirrored = mirror_test(pair, mirrored, sym, reference=reference)
    from_right = mirror_test(pair, right, sym, reference=reference)
    assert np.mean(from_mirrored == sym[mirrored]) > 0.9 and near_truth(from_mirrored) > 0.75
    assert np.mean(from_right == right) > 0.9 and near_truth(from_right) > 0.8


def test_mean_orientation_is_positive_for_the_truth_and_negative_for_its_mirror_image():
    from sirf_viewer.engine.matching.map_quality import mean_orientation

    pair, _, _, _, gt, sym_a = _demo_mirror_case()
    A, B = pair.source, pair.target
    assert mean_orientation(A, B, gt) > 0.8
    assert mean_orientation(A, B, gt[sym_a]) < -0.5


@pytest.mark.slow
def test_oriented_refinement_keeps_the_orientation_either_way_round(monkeypatch):
    """Treated as shapes of different classes, a seed mirrored as a whole is refined together
    with its mirror image, and the refined map that keeps the orientation wins; a right seed
    keeps its own map. As the near-isometric pair it is, the seed's sides stand."""
    import sirf_viewer.engine.matching.pipeline as pipeline

    pair, sym, right, mirrored, gt, _ = _demo_mirror_case()
    src = pair.source_points
    _, as_is, as_is_seed = pipeline.oriented_refinement(pair, mirrored, None, sym)
    assert as_is["orientation"]["near_isometric"] is True and as_is["orientation"]["seed_distortion"] < 0.12
    assert "mirrored" not in as_is["orientation"] and np.array_equal(as_is_seed, mirrored)
    monkeypatch.setattr(pipeline, "NEAR_ISOMETRIC_DISTORTION", 0.0)
    oriented_refinement = pipeline.oriented_refinement
    dense, quality, seed = oriented_refinement(pair, mirrored, None, sym)
    assert quality["orientation"]["mirrored"] is True and np.array_equal(seed, sym[mirrored])
    assert quality["orientation"]["orientation"] > quality["orientation"]["other_orientation"]
    B = pair.target
    size = np.ptp(B.mesh.vertices, axis=0).max()
    assert np.mean(np.linalg.norm(B.mesh.vertices[dense[src]] - B.mesh.vertices[gt[src]], axis=1) < 0.1 * size) > 0.8
    dense_right, quality_right, seed_right = oriented_refinement(pair, right, None, sym)
    assert quality_right["orientation"].get("mirrored", False) is False and np.array_equal(seed_right, right)
    assert (
        np.mean(np.linalg.norm(B.mesh.vertices[dense_right[src]] - B.mesh.vertices[gt[src]], axis=1) < 0.1 * size) > 0.8
    )


def test_the_mirror_image_is_kept_only_on_clear_evidence():
    """The measured cases of docs/nonisometric.md (sections 11 and 13): the seven dev pairs whose
    seed is mirrored as a whole switch; the TOSCA pairs whose two refined maps read near zero
    (victoria10/12 -> victoria21) and a right TOSCA map that reads higher keep the seed's map."""
    from sirf_viewer.engine.matching.pipeline import keeps_mirror_image

    repaired = [(0.332, 0.412), (0.338, 0.411), (-0.366, 0.329), (0.214, 0.431), (0.246, 0.383), (0.176, 0.348)]
    repaired.append((-0.001, 0.332))
    assert all(keeps_mirror_image(seed, mirror) for seed, mirror in repaired)
    no_evidence = [(-0.045, 0.122), (0.003, 0.009), (0.374, 0.278), (0.30, 0.33)]
    assert not any(keeps_mirror_image(seed, mirror) for seed, mirror in no_evidence)


def _evaluated(dataset_dir, source, target):
    """``sirf eval``'s record of one SI-RF refined match of the dataset at ``dataset_dir``."""
    from sirf_viewer.engine.api.shape import ShapeAnalysis
    from sirf_viewer.engine.coding.dictionary_file import load_dictionary
    from sirf_viewer.engine.data.datasets import TOSCADataset
    from sirf_viewer.engine.matching.dataset_eval import ShapeCache, evaluate_pair
    from sirf_viewer.engine.matching.pipeline import MatchOptions
    from pathlib import Path

    ds = TOSCADataset.open(dataset_dir)
    dictionary = load_dictionary(
        Path(__file__).resolve().parents[1] / "sirf_viewer" / "assets" / "default_dictionary.npz"
    )
    cache = ShapeCache(ds, ShapeAnalysis.from_file, 0)
    (record,) = evaluate_pair(ds, cache, source, target, [("sirf", "refined")], MatchOptions(), dictionary)
    return record


def test_an_unoriented_refined_map_gives_way_to_the_seed(monkeypatch):
    """Between shapes that are not near-isometric, a refined map that reads below
    UNORIENTED_ORIENTATION is replaced by the seed's own dense extension; as the near-isometric
    pair it is, the demo keeps its refined map."""
    import sirf_viewer.engine.matching.pipeline as pipeline
    from sirf_viewer.engine.matching.correspondence import nearest_points

    pair, sym, right, mirrored, gt, _ = _demo_mirror_case()
    refined, quality, _ = pipeline.oriented_refinement(pair, right, None, sym)
    assert quality["orientation"]["unoriented"] is False
    extension = pair.target_points[right][nearest_points(pair.source.edge_graph, pair.source_points)]
    assert not np.array_equal(refined, extension)
    monkeypatch.setattr(pipeline, "NEAR_ISOMETRIC_DISTORTION", 0.0)
    monkeypatch.setattr(pipeline, "UNORIENTED_ORIENTATION", 1.5)  # every map reads below
    dense, quality, seed = pipeline.oriented_refinement(pair, right, None, sym)
    assert quality["orientation"]["unoriented"] is True and quality["kept"] == "seed"
    assert np.array_equal(dense, pair.target_points[seed][nearest_points(pair.source.edge_graph, pair.source_points)])


def test_mirrored_parts_run_after_a_smoothing_that_ran(monkeypatch):
    """checked_part_flips follows the smoothing only where the smoothing ran (shapes not
    near-isometric, a refined map kept); its summary is reported, and the map it returns is the
    smoothed map unless a flip scored lower."""
    import sirf_viewer.engine.matching.pipeline as pipeline
    from sirf_viewer.engine.matching.mirrored_parts import PartFlipParams
    from sirf_viewer.engine.matching.smoothing import SmoothParams

    pair, sym, right, _, _, _ = _demo_mirror_case()
    smooth, parts = SmoothParams(), PartFlipParams()
    _, quality, _ = pipeline.oriented_refinement(pair, right, None, sym, smooth_params=smooth, part_params=parts)
    assert quality["smoothing"]["ran"] is False and "mirrored_parts" not in quality  # near-isometric
    monkeypatch.setattr(pipeline, "NEAR_ISOMETRIC_DISTORTION", 0.0)
    smoothed, quality, _ = pipeline.oriented_refinement(pair, right, None, sym, smooth_params=smooth)
    assert quality["smoothing"]["ran"] is True and "mirrored_parts" not in quality
    dense, quality, _ = pipeline.oriented_refinement(pair, right, None, sym, smooth_params=smooth, part_params=parts)
    summary = quality["mirrored_parts"]
    assert summary["score_before"] == pytest.approx(
        quality["smoothing"]["score_after" if quality["smoothing"]["kept"] else "score_before"]
    )
    assert summary["score_after"] <= summary["score_before"]
    if summary["flipped"] == 0.0:
        assert np.array_equal(dense, smoothed)
    else:
        assert summary["score_after"] < summary["score_before"] - parts.margin


def test_a_kept_seed_gives_way_only_to_a_clearly_better_finished_candidate(monkeypatch):
    """When the seed is kept between shapes that are not near-isometric, every refined candidate
    is smoothed, has its mirrored parts flipped back and is compared with the seed again; it
    replaces the seed only when clearly oriented and lower by more than RIVAL_MARGIN."""
    import sirf_viewer.engine.matching.pipeline as pipeline
    from sirf_viewer.engine.matching.correspondence import nearest_points
    from sirf_viewer.engine.matching.mirrored_parts import PartFlipParams
    from sirf_viewer.engine.matching.smoothing import SmoothParams

    pair, sym, right, _, _, _ = _demo_mirror_case()
    monkeypatch.setattr(pipeline, "NEAR_ISOMETRIC_DISTORTION", 0.0)
    monkeypatch.setattr(pipeline, "UNORIENTED_ORIENTATION", 1.5)  # the refined map gives way to the seed

    def run():
        return pipeline.oriented_refinement(
            pair, right, None, sym, smooth_params=SmoothParams(), part_params=PartFlipParams()
        )

    monkeypatch.setattr(pipeline, "RIVAL_MARGIN", 1.0)  # no candidate can win
    dense, quality, seed = run()
    rivals = quality["seed_rivals"]
    assert quality["kept"] == "seed" and rivals["kept"] == "seed"
    assert set(rivals["scores"]) == set(rivals["orientations"]) >= {"zoomout", "zoomout-all"}
    extension = pair.target_points[seed][nearest_points(pair.source.edge_graph, pair.source_points)]
    assert np.array_equal(dense, extension)
    assert quality["smoothing"] == {"ran": False, "skipped": "seed kept"} and "mirrored_parts" not in quality
    monkeypatch.setattr(pipeline, "RIVAL_MARGIN", -1.0)  # any clearly oriented candidate wins
    dense, quality, _ = run()
    rivals = quality["seed_rivals"]
    oriented = {n for n, o in rivals["orientations"].items() if o >= pipeline.MIRROR_MIN_ORIENTATION}
    assert oriented, "the demo's refined maps keep the orientation"
    best = min(oriented, key=lambda n: (rivals["scores"][n], n))
    assert quality["kept"] == rivals["kept"] == best and not np.array_equal(dense, extension)
    assert quality["smoothing"]["ran"] is True
    # every smoothed map reads below the patched UNORIENTED_ORIENTATION: scored without part flips
    assert "mirrored_parts" not in quality
    assert quality["smoothing"]["score_after"] == pytest.approx(rivals["scores"][best])


@pytest.mark.slow
def test_a_part_mapped_to_its_mirror_image_is_flipped_back(tosca_dir):
    """gorilla_01 -> woman_04: the smoothed map is right but for parts on the mirror side
    (0.912 within 0.15, 1.000 with mirror matches forgiven); flipping them back lowers the gross
    distortion and puts them right (0.991 / 0.040)."""
    dev = tosca_dir.parent / "tosca_nonisometric_dev"
    if not (dev / "vtx_5k").is_dir():
        pytest.skip("../shared/data/tosca_nonisometric_dev is absent")
    record = _evaluated(dev, "8_gorilla_01", "8_woman_04")
    parts = record["quality"]["mirrored_parts"]
    assert parts["flipped"] > 0.05 and parts["score_after"] < parts["score_before"] - 0.02
    assert record["within"] > 0.98 and record["mean_error"] < 0.045


@pytest.mark.slow
def test_a_weak_seed_is_not_made_worse_across_classes(tosca_dir):
    """gorilla_01 -> woman_07: the checked refinement's best candidate from a weak seed (0.62)
    keeps no orientation (0.34 within 0.15); the seed's dense extension is kept."""
    dev = tosca_dir.parent / "tosca_nonisometric_dev"
    if not (dev / "vtx_5k").is_dir():
        pytest.skip("../shared/data/tosca_nonisometric_dev is absent")
    record = _evaluated(dev, "8_gorilla_01", "8_woman_07")
    assert record["quality"]["orientation"]["unoriented"] is True
    assert record["within"] > 0.6
    assert record["quality"]["smoothing"] == {"ran": False, "skipped": "seed kept"}
    assert "mirrored_parts" not in record["quality"]
    # no finished candidate keeps the orientation clearly (0.10-0.15), so none replaces the seed
    rivals = record["quality"]["seed_rivals"]
    assert rivals["kept"] == "seed" and max(rivals["orientations"].values()) < 0.25


@pytest.mark.slow
def test_a_kept_seed_gives_way_to_a_finished_candidate_across_classes(tosca_dir):
    """gorilla_02 -> woman_09: the check keeps the seed (0.795 within 0.15) over the unfinished
    candidates; finished (smoothed, mirrored parts flipped back), the reoriented candidate is far
    less distorted (0.043 against the seed's 0.137) and right (0.890 / 0.072)."""
    dev = tosca_dir.parent / "tosca_nonisometric_dev"
    if not (dev / "vtx_5k").is_dir():
        pytest.skip("../shared/data/tosca_nonisometric_dev is absent")
    record = _evaluated(dev, "8_gorilla_02", "8_woman_09")
    rivals = record["quality"]["seed_rivals"]
    assert rivals["kept"] != "seed" and record["quality"]["kept"] == rivals["kept"]
    assert rivals["scores"][rivals["kept"]] < rivals["seed_score"] - 0.03
    assert record["quality"]["mirrored_parts"]["flipped"] > 0.1  # finished: parts flipped back
    assert record["within"] > 0.85 and record["mean_error"] < 0.09


@pytest.mark.slow
def test_a_near_isometric_pair_keeps_its_sides(tosca_dir):
    """michael19 -> michael5: the seed's refined map reads reversed (-0.53: limbs reflected in
    place) and its mirror image's +0.45, but the mirror image swaps the limbs (0.19 within
    0.15). Between near-isometric shapes the seed's sides stand."""
    record = _evaluated(tosca_dir, "michael19", "michael5")
    orientation = record["quality"]["orientation"]
    assert orientation["near_isometric"] is True and "mirrored" not in orientation
    assert orientation["orientation"] < 0 and record["within"] > 0.9
    assert record["quality"]["smoothing"] == {"ran": False, "skipped": "near-isometric"}


@pytest.mark.slow
def test_a_gorilla_seed_mirrored_as_a_whole_is_repaired(tosca_dir):
    """gorilla_02 -> man_04 (TOSCA non-isometric dev set): the seed is mirrored (0.28 within
    0.15); its mirror image's refined map keeps the orientation and is kept, and the smoothing
    puts back the patches ZoomOut misplaced (0.962 / 0.065 before it, 0.986 / 0.047 after)."""
    dev = tosca_dir.parent / "tosca_nonisometric_dev"
    if not (dev / "vtx_5k").is_dir():
        pytest.skip("../shared/data/tosca_nonisometric_dev is absent")
    record = _evaluated(dev, "8_gorilla_02", "8_man_04")
    orientation = record["quality"]["orientation"]
    assert orientation["near_isometric"] is False and orientation["mirrored"] is True
    smoothing = record["quality"]["smoothing"]
    assert smoothing["kept"] is True and smoothing["score_after"] < smoothing["score_before"]
    assert record["quality"]["mirrored_parts"]["flipped"] == 0.0  # no part scored better flipped
    assert record["within"] > 0.97 and record["mean_error"] < 0.055


def test_result_cache_keys_change_with_the_engine_version(monkeypatch):
    import sirf_viewer.engine.matching.pipeline as pipeline
    from sirf_viewer.gui.cache import cache_key

    before = cache_key("hash-a", "hash-b", ("sirf", "refined"))
    assert cache_key("hash-a", "hash-b", ("sirf", "refined")) == before
    monkeypatch.setattr(pipeline, "PIPELINE_VERSION", pipeline.PIPELINE_VERSION + 1)
    assert cache_key("hash-a", "hash-b", ("sirf", "refined")) != before


def test_coding_in_blocks_gives_the_same_features():
    from pathlib import Path

    from sirf_viewer.engine.coding.dictionary_file import load_dictionary
    from sirf_viewer.engine.matching.pipeline import coded_sirf_features
    from sirf_viewer.engine.coding.sirf import RECOMMENDED

    dictionary = load_dictionary(
        Path(__file__).resolve().parents[1] / "sirf_viewer" / "assets" / "default_dictionary.npz"
    )
    rng = np.random.default_rng(2)
    t = np.linspace(0, 2 * np.pi, dictionary.n_samples, endpoint=False)
    rings = np.sin(
        t[None, None, :, None] * rng.integers(1, 4, (9, 1, 1, 8)) + rng.random((9, 4, 1, 8)) * 6
    ) + 0.1 * rng.standard_normal((9, 4, dictionary.n_samples, 8))
    reports = []
    whole = coded_sirf_features(dictionary, rings, RECOMMENDED, None, chunk=64)
    blocks = coded_sirf_features(dictionary, rings, RECOMMENDED, lambda s, f: reports.append(f), chunk=4)
    np.testing.assert_allclose(blocks, whole, rtol=1e-4, atol=1e-5)  # float32 sums in another order
    assert reports == sorted(reports) and reports[-1] == 1.0


def test_memo_keeps_the_last_keys_and_shares_read_only_arrays():
    from conftest import icosphere

    from sirf_viewer.engine.api.shape import ShapeAnalysis
    from sirf_viewer.engine.geometry.mesh import mesh_from_arrays

    shape = ShapeAnalysis(mesh_from_arrays(*icosphere(1)))
    calls = []

    def compute(value):
        calls.append(value)
        return np.full(3, float(value))

    first = shape.memo("test", 1, lambda: compute(1))
    assert shape.memo("test", 1, lambda: compute(1)) is first and calls == [1]
    with pytest.raises(ValueError):
        first[0] = 5.0  # shared: read-only
    shape.memo("test", 2, lambda: compute(2))
    shape.memo("test", 3, lambda: compute(3))  # keep=2: key 1 goes
    shape.memo("other", 1, lambda: compute(10))  # another kind has its own table
    shape.memo("test", 1, lambda: compute(1))
    assert calls == [1, 2, 3, 10, 1]


@pytest.mark.slow
def test_methods_of_one_pair_code_each_shape_once_and_match_as_fresh_shapes():
    from pathlib import Path

    import sirf_viewer.engine.matching.pipeline as pipeline
    from sirf_viewer.engine.api.shape import ShapeAnalysis
    from sirf_viewer.engine.coding.dictionary_file import load_dictionary

    assets = Path(__file__).resolve().parents[1] / "sirf_viewer" / "assets"
    dictionary = load_dictionary(assets / "default_dictionary.npz")

    def shapes():
        return [ShapeAnalysis.from_file(assets / name) for name in ("demo_a.off", "demo_b.off")]

    coded = []
    original = pipeline._sirf_features

    def counting(analysis, *args):
        coded.append(analysis)
        return original(analysis, *args)

    pipeline._sirf_features = counting
    try:
        A, B = shapes()
        raw = pipeline.match_shapes(A, B, pipeline.MatchOptions(method="raw", n_samples=120), dictionary=dictionary)
        spectral = pipeline.match_shapes(
            A, B, pipeline.MatchOptions(method="spectral", n_samples=120), dictionary=dictionary
        )
        assert len(coded) == 2  # once per shape, for both methods
        fresh = pipeline.match_shapes(
            *shapes(), pipeline.MatchOptions(method="spectral", n_samples=120), dictionary=dictionary
        )
    finally:
        pipeline._sirf_features = original
    assert len(coded) == 4
    assert np.array_equal(spectral.target_vertices, fresh.target_vertices)
    assert raw.source_vertices.size == 120


def test_a_partly_mirrored_raw_map_comes_back_to_one_side():
    """Raw matches right on 60% of the demo points and mirrored on the rest are made one-sided
    under the target's (estimated) self-symmetry; the map most points keep is the right one and
    keeps the orientation clearly (not in doubt); its mirror image does not."""
    from sirf_viewer.engine.matching.pipeline import raw_candidates

    pair, sym, right, mirrored, gt, _ = _demo_mirror_case()
    x = pair.source.mesh.vertices[pair.source_points, 0]
    partial = np.where(x < np.quantile(x, 0.4), mirrored, right)
    assert _near_truth(pair, gt, partial) < 0.8  # measured 0.753
    candidates = raw_candidates(pair, partial, sym)
    assert _near_truth(pair, gt, candidates.majority) > 0.88  # measured 0.913
    assert _near_truth(pair, gt, candidates.minority) < 0.5
    assert 0.5 <= candidates.kept_share < 0.9
    assert candidates.consistency[0] - candidates.consistency[1] > 0.05 and not candidates.in_doubt


def test_raw_sides_in_doubt_follow_the_reference():
    """agreeing_side keeps the map that agrees with the reference matches, either way round, and
    prefers the one-sided map on a tie."""
    from sirf_viewer.engine.matching.raw_sides import SideCandidates, agreeing_side

    pair, _, right, mirrored, _, _ = _demo_mirror_case()
    reference = right.copy()
    reference[::3] = mirrored[::3]  # a reference right on two thirds of the points
    candidates = SideCandidates(mirrored, mirrored, right, mirrored, 0.6, (0.01, 0.02))
    assert candidates.in_doubt
    kept, shares = agreeing_side(candidates, reference, pair.target_dist)
    assert kept == "one-sided" and shares["one-sided"] > shares["one-sided, mirrored"] + 0.1  # measured 0.767 / 0.600
    kept, shares = agreeing_side(
        SideCandidates(mirrored, right, mirrored, mirrored, 0.6, (0.01, 0.02)), reference, pair.target_dist
    )
    assert kept == "as matched, mirrored" and shares["as matched, mirrored"] > shares["as matched"] + 0.1
    kept, _ = agreeing_side(SideCandidates(right, right, right, right, 0.6, (0.0, 0.0)), reference, pair.target_dist)
    assert kept == "one-sided"


@pytest.mark.slow
def test_raw_matches_report_their_sides_and_consult_the_refinement_when_in_doubt(monkeypatch):
    """`method="raw"` on the demo pair: the one-sided map keeps its orientation clearly and is
    kept; with the margin forced up the side is in doubt, the oriented refinement's seed is asked
    and agrees with the same map."""
    from pathlib import Path

    import sirf_viewer.engine.matching.pipeline as pipeline
    import sirf_viewer.engine.matching.raw_sides as raw_sides
    from sirf_viewer.engine.api.shape import ShapeAnalysis
    from sirf_viewer.engine.coding.dictionary_file import load_dictionary

    assets = Path(__file__).resolve().parents[1] / "sirf_viewer" / "assets"
    A, B = (ShapeAnalysis.from_file(assets / name) for name in ("demo_a.off", "demo_b.off"))
    dictionary = load_dictionary(assets / "default_dictionary.npz")
    truth = np.loadtxt(assets / "demo_map.txt", dtype=np.int64)
    gt = np.full(A.mesh.n_vertices, -1)
    gt[A.mesh.original_to_clean()[truth[:, 0]]] = B.mesh.original_to_clean()[truth[:, 1]]
    options = pipeline.MatchOptions(method="raw", n_samples=300)
    size = np.ptp(B.mesh.vertices, axis=0).max()

    def near_truth(result):
        error = B.mesh.vertices[result.target_vertices] - B.mesh.vertices[gt[result.source_vertices]]
        return np.mean(np.linalg.norm(error, axis=1) < 0.1 * size)

    clear = pipeline.match_shapes(A, B, options, dictionary=dictionary)
    sides = clear.quality["raw_sides"]
    assert sides["in_doubt"] is False and sides["kept"] == "one-sided" and "reference_agreement" not in sides
    assert sides["consistency"][0] > sides["consistency"][1] + 0.05
    assert near_truth(clear) > 0.8
    monkeypatch.setattr(raw_sides, "RAW_SIDE_MARGIN", 10.0)
    asked = pipeline.match_shapes(A, B, options, dictionary=dictionary)
    sides = asked.quality["raw_sides"]
    assert sides["in_doubt"] is True and sides["kept"] == "one-sided"
    agreement = sides["reference_agreement"]
    assert agreement["one-sided"] > agreement["one-sided, mirrored"] + 0.3
    assert np.array_equal(asked.target_vertices, clear.target_vertices)
