"""Shape matching end to end: the one orchestration shared by the GUI, the CLI and benchmarks.

``match_shapes(source, target, ...)`` takes two :class:`~.analysis.ShapeAnalysis`
(cached per mesh), computes per-point features (SI-RF or SI-HKS), matches them
(raw / spectral / refined, :mod:`.correspondence`) and returns a :class:`MatchResult`
in cleaned vertex ids with the time spent in each stage.

Progress stages: ``"descriptors"``, ``"coding"``, ``"matching"``, ``"refining"``;
a client cancels by raising :class:`~.progress.Cancelled` from the callback.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import partial
from typing import Any, Callable, Optional

import numpy as np

from sirf_viewer.engine.matching.correspondence import (CorrespondenceError, RefineParams, SpectralParams, consistent_matches,
                             map_coverage, map_distortion, map_orientation, match_raw, match_spectral,
                             nearest_points, refine_dense, turning_sense)
from sirf_viewer.engine.progress import ProgressCallback, report, substage
from sirf_viewer.engine.matching.symmetry import SideParams, match_raw_with_sides, odd_functions, self_symmetry, synchronise_sides

#: Bump when the same inputs give different matches (caches of results key on it).
PIPELINE_VERSION = 5
DESCRIPTORS = ("sirf", "sihks")
METHODS = ("raw", "spectral", "refined")
AGD_COLUMN = 7            # column of the AGD in vertex_descriptors (orientation reference)
SIHKS_COLUMNS = slice(1, 7)
REFINE_EIGENPAIRS = 60
#: Weight of the global handedness block appended to SI-RF for matching (:mod:`.handedness`;
#: 0 disables it). Chosen on the 12 TOSCA test pairs of `sirf eval --every 24` (raw SI-RF, fraction
#: within 0.15): 0 -> 0.759, 0.4 -> 0.794, 0.8 -> 0.793, 1.2 -> 0.763 (block RMS norm = weight).
HANDEDNESS_WEIGHT = 0.4
#: ZoomOut used only to decide between a match and its mirror image (cheaper than the final one)
FLIP_TEST_REFINE = RefineParams(k_final=60, max_samples=1000)
SYMMETRY_EXCLUDE_RADIUS = 0.05  # self-symmetry candidates: not within this fraction of the diameter
FLIP_TEST_VERTICES = 6000  # the mirror test's dense maps use at most this many vertices per shape
CODING_CHUNK = 128  # points coded at once (memory: ~26 MB of codes and ~27 MB of their spectra per block)
FLIP_TEST_MIN_CHANGE = 0.2  # the mirror test runs when the target's symmetry moves this many matches
MIRROR_VOTE_RADIUS = 0.1   # mirror test with reference matches: "agrees" within this fraction of the diameter
MIRROR_VOTE_MARGIN = 0.2   # ... and decides when one candidate agrees on this many more points


class MatchError(ValueError):
    """Inputs of :func:`match_shapes` do not fit (names the parameter and the problem)."""


@dataclass
class MatchResult:
    """Correspondence from a source shape to a target shape (cleaned vertex ids).

    Attributes
    ----------
    source_vertices : (n,) int64
        Matched source vertices (all vertices for ``method="refined"`` unless
        ``source_vertices`` were given).
    target_vertices : (n,) int64
        Target vertex of each.
    descriptor, method : str
    timings : dict[str, float]
        Wall-clock seconds per stage (``descriptors``, ``coding``, ``matching``, ``refining``).
    sparse_source, sparse_target : (m,) int64
        The sparse matches the result was built from (equal to the result for raw/spectral).
    confidence : (m,) float64 or None
        Spectral confidence of the sparse matches (None for raw).
    quality : dict or None
        For ``method="refined"``: the ground-truth-free check of the refinement
        (:func:`checked_refinement`): ``criterion`` (what was measured), ``scores`` (each
        candidate map's value, lower is better), ``kept`` (the name of the map returned).
    """

    source_vertices: np.ndarray
    target_vertices: np.ndarray
    descriptor: str
    method: str
    timings: dict[str, float] = field(default_factory=dict)
    sparse_source: Optional[np.ndarray] = None
    sparse_target: Optional[np.ndarray] = None
    confidence: Optional[np.ndarray] = None
    quality: Optional[dict] = None


def normalise_descriptor(name: str) -> str:
    """``"SI-RF"``, ``"sirf"``, ``"si_rf"`` -> ``"sirf"``; ``"SI-HKS"`` -> ``"sihks"``."""
    key = str(name).lower().replace("-", "").replace("_", "").replace(" ", "")
    if key not in DESCRIPTORS:
        raise MatchError(f"unknown descriptor {name!r} (use 'sirf' or 'sihks')")
    return key


def normalise_method(name: str) -> str:
    key = str(name).lower().strip()
    if key not in METHODS:
        raise MatchError(f"unknown method {name!r} (use {', '.join(METHODS)})")
    return key


# ------------------------------------------------------------------ features


def feature_points(analysis: Any, n_points: int, seed: int = 0,
                   progress: Optional[ProgressCallback] = None) -> np.ndarray:
    """(n_points,) int64 farthest-point samples of one shape (cached by the facade)."""
    n = analysis.mesh.n_vertices
    if n_points > n:
        raise MatchError(f"{analysis.mesh.source}: {n_points} samples requested but the mesh has {n} vertices")
    return np.asarray(analysis.feature_points(int(n_points), seed=int(seed), progress=progress), dtype=np.int64)


def sihks_features(analysis: Any, points: np.ndarray, progress: Optional[ProgressCallback] = None) -> np.ndarray:
    """(n_points, 6) float64 SI-HKS (columns 1-6 of the per-vertex descriptors) at ``points``."""
    return np.asarray(analysis.vertex_descriptors(progress=progress))[np.asarray(points), SIHKS_COLUMNS]


def sirf_features_at(analysis: Any, points: np.ndarray, dictionary: Any = None, ring_params: Any = None,
                     progress: Optional[ProgressCallback] = None, sirf_options: Any = None,
                     handedness_weight: float = HANDEDNESS_WEIGHT) -> np.ndarray:
    """(n_points, D) float32 SI-RF at ``points``.

    With a dictionary: ring descriptors -> SISC codes -> ``sirf.sirf_features`` with
    ``sirf_options`` (default :data:`~.sirf.RECOMMENDED`: 8 frequencies, square root,
    per-dimension blocks and the orientation-sensitive cross-spectra; ``SirfOptions()`` is
    the paper's literal |FFT|). Without one: |FFT| of the raw ring descriptors along the
    ring (a dictionary-free stand-in). Outer rings that wrapped a limb repeat the point's
    last valid ring (:func:`~.rings.fill_failed_rings`); rows of points whose first ring
    failed are NaN. ``ring_params`` (default ``RingParams()``, the paper's Nr=4, Ns=80,
    r=0.08) must fit the dictionary (a ``DictionaryError`` otherwise). With
    ``handedness_weight > 0`` the shape's global handedness fields at the points
    (:meth:`~.analysis.ShapeAnalysis.handedness`, 21 values, odd under a mirror) are
    appended, scaled so that the block's RMS norm is the weight (beyond the paper: it
    tells left from right). A :class:`~.analysis.ShapeAnalysis` keeps the result (read-only)
    for its last two sets of points and settings (:meth:`~.analysis.ShapeAnalysis.memo`), so
    raw, spectral and refined matching of a pair, and every pair of an evaluation that
    a shape is in, code its points once.
    """
    from sirf_viewer.engine.rings.iso_rings import RingParams
    from sirf_viewer.engine.coding.sirf import RECOMMENDED

    ring_params = ring_params or RingParams()
    if dictionary is not None:
        check_dictionary(dictionary, ring_params)
    points = np.asarray(points, dtype=np.int64)
    options = sirf_options or RECOMMENDED
    compute = partial(_sirf_features, analysis, points, dictionary, ring_params, progress, options,
                      float(handedness_weight))
    memo = getattr(analysis, "memo", None)
    if memo is None:
        return compute()
    return memo("sirf", _feature_key("sirf", points, dictionary, ring_params, options, handedness_weight), compute)


def _feature_key(descriptor: str, points: np.ndarray, dictionary: Any, ring_params: Any, sirf_options: Any,
                 handedness_weight: float) -> Optional[tuple]:
    """Everything SI-RF at ``points`` of one shape depends on; None for SI-HKS, whose features
    are standardised over both shapes of a pair."""
    from sirf_viewer.engine.rings.iso_rings import RingParams
    from sirf_viewer.engine.coding.sirf import RECOMMENDED

    if descriptor != "sirf":
        return None
    return (np.asarray(points, dtype=np.int64).tobytes(), dictionary, ring_params or RingParams(),
            sirf_options or RECOMMENDED, float(handedness_weight))


def _shape_symmetry(analysis: Any, feature_key: Optional[tuple], features: np.ndarray, n_handedness: int,
                    dist: np.ndarray, turning: np.ndarray, spectral_params: SpectralParams, seed: int) -> np.ndarray:
    """:func:`~.symmetry.self_symmetry` of one shape's points, kept by the facade when the
    features are the shape's own (``feature_key`` not None)."""
    compute = partial(self_symmetry, features, n_handedness, dist, turning, spectral_params,
                      SYMMETRY_EXCLUDE_RADIUS, seed)
    memo = getattr(analysis, "memo", None)
    if feature_key is None or memo is None:
        return compute()
    return memo("symmetry", feature_key + (int(n_handedness), spectral_params, SYMMETRY_EXCLUDE_RADIUS, int(seed)),
                compute)


def _sirf_features(analysis: Any, points: np.ndarray, dictionary: Any, ring_params: Any,
                   progress: Optional[ProgressCallback], options: Any, handedness_weight: float) -> np.ndarray:
    """:func:`sirf_features_at`, computed."""
    from sirf_viewer.engine.rings.iso_rings import fill_failed_rings

    report(progress, "descriptors", 0.0)
    rd = analysis.ring_descriptors(np.asarray(points), params=ring_params,
                                   progress=substage(progress, 0.0, 0.5) if progress else None)
    rd, _ = fill_failed_rings(rd)
    bad = ~np.isfinite(rd).all(axis=(1, 2, 3))
    if dictionary is None:
        spectrum = np.abs(np.fft.rfft(rd, axis=2))      # (n, Nr, Ns/2+1, 8)
        feats = spectrum.reshape(rd.shape[0], -1).astype(np.float32)
    else:
        rd = np.where(bad[:, None, None, None], 0.0, rd)
        feats = _coded_features(dictionary, rd, options, progress)
    if handedness_weight > 0:
        hand = np.asarray(analysis.handedness())[np.asarray(points)]
        hand = hand * (float(handedness_weight) / np.sqrt(hand.shape[1]))
        feats = np.concatenate([feats, hand.astype(np.float32)], axis=1)
    feats[bad] = np.nan
    return feats


def _coded_features(dictionary: Any, ring_descriptors: np.ndarray, options: Any,
                    progress: Optional[ProgressCallback], chunk: int = CODING_CHUNK) -> np.ndarray:
    """(n_points, D) float32 SI-RF, coded ``chunk`` points at a time.

    Codes are ``n_dims * n_bases * n_samples`` floats per point (205 MB for 1000 points), and
    the feature step makes complex copies of them; in blocks the peak memory and the page
    faults stay small. A point's code depends on that point only, so the result is the same.
    """
    from sirf_viewer.engine.coding.sirf import sirf_features
    from sirf_viewer.engine.coding.sisc import encode

    n = ring_descriptors.shape[0]
    blocks = []
    for start in range(0, n, chunk):
        part = ring_descriptors[start:start + chunk]
        done, size = start / max(n, 1), part.shape[0] / max(n, 1)
        callback = None if progress is None else (
            lambda _stage, fraction, done=done, size=size: progress("coding", done + size * fraction))
        codes = encode(dictionary, part, progress=callback)
        blocks.append(np.asarray(sirf_features(codes, options, dictionary=dictionary, ring_descriptors=part),
                                 dtype=np.float32))
    report(progress, "coding", 1.0)
    return np.concatenate(blocks, axis=0)


def check_dictionary(dictionary: Any, ring_params: Any) -> None:
    """Raise ``DictionaryError`` unless the dictionary codes descriptors of ``ring_params`` (8 channels)."""
    from sirf_viewer.engine.coding.dictionary_file import check_compatible

    check_compatible(dictionary, ring_params.n_rings, ring_params.n_samples, 8)


def _rename(progress: Optional[ProgressCallback], stage: str) -> Optional[ProgressCallback]:
    if progress is None:
        return None
    return lambda _stage, fraction: progress(stage, fraction)


def _fill_nan_rows(features: np.ndarray) -> np.ndarray:
    """Replace non-finite rows by the column means (failed rings), so every point gets a match."""
    features = np.array(features, dtype=np.float64 if features.dtype != np.float32 else np.float32)
    bad = ~np.isfinite(features).all(axis=1)
    if bad.all():
        raise MatchError("no point has a usable descriptor (every ring failed)")
    if bad.any():
        features[bad] = np.nanmean(features[~bad], axis=0)
    return features


def _standardise(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Scale every feature column by its pooled standard deviation (SI-HKS columns differ a lot)."""
    pooled = np.concatenate([source, target])
    scale = pooled.std(axis=0)
    scale[scale <= 0] = 1.0
    return source / scale, target / scale


# ------------------------------------------------------------------- matching


def point_distances(analysis: Any, points: np.ndarray, progress: Optional[ProgressCallback] = None,
                    stage: str = "matching", method: str = "graph") -> np.ndarray:
    """(n, n) float64 symmetric geodesic distances among ``points``, mesh units.

    ``method="graph"``: Dijkstra on the edge graph (scipy, ~1 ms per point at 5k vertices;
    it overestimates by a few percent, alike on both shapes, which spectral matching
    tolerates since it compares normalised distances); in the ring worker processes when
    those are in use (the same values). ``"heat"``: one heat-method field per
    point (more accurate, ~3-5x slower). A :class:`~.analysis.ShapeAnalysis` keeps the
    result for its last two sets of points (:meth:`~.analysis.ShapeAnalysis.memo`).
    """
    points = np.asarray(points, dtype=np.int64)
    memo = getattr(analysis, "memo", None)
    if memo is not None:           # a ShapeAnalysis: once per set of points (read-only result)
        return memo("point distances", (points.tobytes(), method),
                    lambda: _point_distances(analysis, points, progress, stage, method))
    return _point_distances(analysis, points, progress, stage, method)


def _point_distances(analysis: Any, points: np.ndarray, progress: Optional[ProgressCallback],
                     stage: str, method: str) -> np.ndarray:
    if method == "graph":
        from sirf_viewer.engine.geometry.jobs import graph_distances_in_workers

        pooled = graph_distances_in_workers(analysis.mesh, analysis.solver.edge_graph, points,
                                            progress, stage=stage)
        if pooled is not None:        # worker processes (see parallel.pool.processes_for)
            report(progress, stage, 1.0)
            return 0.5 * (pooled + pooled.T)
    out = np.empty((points.size, points.size))
    block = 64
    for start in range(0, points.size, block):
        report(progress, stage, start / points.size)
        chunk = points[start:start + block]
        if method == "graph":
            from scipy.sparse.csgraph import dijkstra

            out[start:start + block] = dijkstra(analysis.solver.edge_graph, indices=chunk)[:, points]
        else:
            out[start:start + block] = [analysis.solver.distance(int(p), "heat")[points] for p in chunk]
    report(progress, stage, 1.0)
    return 0.5 * (out + out.T)


def _orientation_scalar(analysis: Any) -> np.ndarray:
    """(n_vertices,) float64 AGD: the intrinsic scalar whose gradient orients the spectral term."""
    return np.asarray(analysis.vertex_descriptors())[:, AGD_COLUMN]


def _eigenbasis(analysis: Any, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(evecs (n, k), lumped mass (n,)) of one shape, both cached by the facade."""
    _, evecs = analysis.eigenpairs(k)
    return evecs, analysis.vertex_areas


def _one_blas_thread(function: Callable) -> Callable:
    """Run ``function`` with OpenBLAS on one thread (:func:`~sirf_viewer.engine.parallel.threads.single_threaded_blas`).

    The pipeline's parallelism is its own (two shapes in two threads, worker processes, row
    blocks of the nearest-neighbour searches in threads); a multi-threaded OpenBLAS next to
    it spins its threads: measured on the shared 2-core machine, a (3000 x 60) ZoomOut fit
    took 208 ms of CPU with two BLAS threads and 3 ms with one.
    """
    from functools import wraps

    @wraps(function)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        from sirf_viewer.engine.parallel.threads import single_threaded_blas

        with single_threaded_blas():
            return function(*args, **kwargs)
    return wrapper


@_one_blas_thread
def match_shapes(source: Any, target: Any, dictionary: Any = None, descriptor: str = "sirf",
                 method: str = "raw", n_samples: int = 1000, source_vertices: Optional[np.ndarray] = None,
                 seed: int = 0, progress: Optional[ProgressCallback] = None,
                 n_target_samples: Optional[int] = None,
                 spectral_params: SpectralParams = SpectralParams(n_candidates=10, sigma=0.05),
                 refine_params: RefineParams = RefineParams(k_final=60),
                 ring_params: Any = None, sirf_options: Any = None,
                 handedness_weight: float = HANDEDNESS_WEIGHT,
                 side_params: SideParams = SideParams()) -> MatchResult:
    """Match ``source`` to ``target``.

    Parameters
    ----------
    source, target : ShapeAnalysis
        Cached per-mesh analyses (``.mesh``, ``.solver``, ``.vertex_descriptors()``, ...).
    dictionary : sisc.Dictionary, optional
        For ``descriptor="sirf"``; without it SI-RF falls back to |FFT| of raw ring descriptors.
    descriptor : "sirf" or "sihks" (also "SI-RF", "SI-HKS")
    method : "raw", "spectral" or "refined"
    n_samples : int
        FPS points on the source (unless ``source_vertices``) and target candidates.
    source_vertices : (n,) int64, optional
        Cleaned source vertex ids to match exactly (refined: the dense map is reported there).
    seed : int
    progress : ProgressCallback, optional
    n_target_samples : int, optional
        Target candidates (default ``n_samples``).
    spectral_params, refine_params : see :mod:`.correspondence`
    ring_params : rings.RingParams, optional
        Rings for SI-RF (default: the paper's); a dictionary must fit them.
    sirf_options : sirf.SirfOptions, optional
        SI-RF variant (default: ``sirf.RECOMMENDED``; ``SirfOptions()`` is the paper's |FFT|).
    handedness_weight : float
        Weight of the global handedness block appended to SI-RF (0: none), see
        :func:`sirf_features_at`.
    side_params : symmetry.SideParams
        Side functions for raw SI-RF matching from FPS samples (:mod:`.symmetry`;
        ``SideParams(n_functions=0)`` gives the plain nearest neighbour, as do SI-HKS and
        explicit ``source_vertices``).

    Returns
    -------
    MatchResult
    """
    descriptor, method = normalise_descriptor(descriptor), normalise_method(method)
    n_samples = int(n_samples)
    if n_samples < 3:
        raise MatchError(f"n_samples must be at least 3, got {n_samples}")
    n_target = int(n_target_samples or n_samples)
    if target.mesh.n_vertices < n_target:
        raise MatchError(f"{target.mesh.source}: the target has {target.mesh.n_vertices} vertices, "
                         f"fewer than the {n_target} samples requested")
    explicit = source_vertices is not None
    if descriptor == "sirf" and dictionary is not None:
        from sirf_viewer.engine.rings.iso_rings import RingParams

        check_dictionary(dictionary, ring_params or RingParams())
    if explicit:
        source_vertices = np.asarray(source_vertices, dtype=np.int64).reshape(-1)
        if source_vertices.size == 0:
            raise MatchError("source_vertices is empty")
        bad = source_vertices[(source_vertices < 0) | (source_vertices >= source.mesh.n_vertices)]
        if bad.size:
            raise MatchError(f"source vertex {int(bad[0])} is out of range 0..{source.mesh.n_vertices - 1}")
    timings: dict[str, float] = {}
    clock = time.perf_counter()
    report(progress, "descriptors", 0.0)
    if method == "refined" or not explicit:
        sparse_src = feature_points(source, min(n_samples, source.mesh.n_vertices), seed)
    else:
        sparse_src = source_vertices
    tgt_points = feature_points(target, n_target, seed)
    f_src, f_tgt = _features(source, target, sparse_src, tgt_points, descriptor, dictionary, ring_params,
                             progress, sirf_options, handedness_weight)
    timings["descriptors"] = time.perf_counter() - clock
    clock = time.perf_counter()
    report(progress, "matching", 0.0)
    confidence = None
    n_hand = _handedness_columns(descriptor, handedness_weight)
    with_sides = descriptor == "sirf" and not explicit and side_params.n_functions > 0
    if method == "raw" and not with_sides:
        matched = match_raw(f_src, f_tgt)
    else:
        d_src = point_distances(source, sparse_src, substage(progress, 0.0, 0.3))
        d_tgt = point_distances(target, tgt_points, substage(progress, 0.3, 0.6))
        agd_s, agd_t = _orientation_scalar(source), _orientation_scalar(target)
        turn_src = turning_sense(source.mesh.vertices, source.mesh.faces, agd_s, sparse_src)
        turn_tgt = turning_sense(target.mesh.vertices, target.mesh.faces, agd_t, tgt_points)
        with ThreadPoolExecutor(max_workers=2, thread_name_prefix="sirf-match") as pool:
            # independent steps, two at a time (numpy and scipy release the GIL in them)
            key_src, key_tgt = (_feature_key(descriptor, points, dictionary, ring_params, sirf_options,
                                             handedness_weight) for points in (sparse_src, tgt_points))
            sym_tgt = pool.submit(_shape_symmetry, target, key_tgt, f_tgt, n_hand, d_tgt, turn_tgt,
                                  spectral_params, seed)
            sym_src = pool.submit(_shape_symmetry, source, key_src, f_src, n_hand, d_src, turn_src,
                                  spectral_params, seed) if with_sides else None
            spectral = None if method == "raw" else pool.submit(
                match_spectral, f_src, f_tgt, d_src, d_tgt, spectral_params, turn_src, turn_tgt, seed=seed,
                progress=substage(progress, 0.6, 0.9))
            reference = None
            if with_sides:
                reference = raw_with_sides(source, target, f_src, f_tgt, sym_src.result(), sym_tgt.result(),
                                           sparse_src, tgt_points, side_params)
            if method == "raw":
                matched = reference
            else:
                result = spectral.result()
                matched, confidence = result.target, result.confidence
                matched = mirror_test(source, target, matched, sym_tgt.result(), d_src, turn_src, turn_tgt,
                                      sparse_src, tgt_points, seed, substage(progress, 0.9, 1.0), reference, d_tgt)
    timings["matching"] = time.perf_counter() - clock
    report(progress, "matching", 1.0)
    sparse_tgt = tgt_points[matched]
    out_src, out_tgt = sparse_src, sparse_tgt
    quality = None
    if method == "refined":
        clock = time.perf_counter()
        dense, quality = checked_refinement(source, target, sparse_src, tgt_points, matched, confidence,
                                            d_src, d_tgt, turn_src, turn_tgt, refine_params, progress)
        out_src = source_vertices if explicit else np.arange(source.mesh.n_vertices, dtype=np.int64)
        out_tgt = dense[out_src]
        timings["refining"] = time.perf_counter() - clock
    return MatchResult(np.asarray(out_src, dtype=np.int64), np.asarray(out_tgt, dtype=np.int64),
                       descriptor, method, timings, sparse_src, sparse_tgt, confidence, quality)


def _handedness_columns(descriptor: str, handedness_weight: float) -> int:
    from sirf_viewer.engine.features.handedness import N_FIELDS

    return N_FIELDS if descriptor == "sirf" and handedness_weight > 0 else 0


def raw_with_sides(source: Any, target: Any, f_src: np.ndarray, f_tgt: np.ndarray, sym_src: np.ndarray,
                   sym_tgt: np.ndarray, sparse_src: np.ndarray, tgt_points: np.ndarray,
                   side_params: SideParams) -> np.ndarray:
    """(n_source_points,) int64 rows of ``tgt_points``: raw matches with side functions.

    Each shape's mirror symmetry on its own points (``sym_src``, ``sym_tgt``:
    :func:`~.symmetry.self_symmetry`) gives it ``side_params.n_functions`` odd functions
    (:func:`~.symmetry.odd_functions`), which :func:`~.symmetry.match_raw_with_sides` aligns
    and appends to the features.
    """
    sides = []
    for shape, mirror, points in ((source, sym_src, sparse_src), (target, sym_tgt, tgt_points)):
        evals, evecs = shape.eigenpairs(REFINE_EIGENPAIRS)
        side = odd_functions(evals, evecs, shape.vertex_areas, points, mirror, side_params.n_functions,
                             side_params.n_basis, side_params.smoothness)
        sides.append(side[points])
    return match_raw_with_sides(f_src, f_tgt, sides[0], sides[1], side_params)[0]


def mirror_test(source: Any, target: Any, matched: np.ndarray, sym: np.ndarray, d_src: np.ndarray,
                turn_src: np.ndarray, turn_tgt: np.ndarray, sparse_src: np.ndarray, tgt_points: np.ndarray,
                seed: int = 0, progress: Optional[ProgressCallback] = None,
                reference: Optional[np.ndarray] = None, d_tgt: Optional[np.ndarray] = None) -> np.ndarray:
    """``matched`` or its image under the target's intrinsic mirror symmetry ``sym``, whichever is better.

    Spectral matching can settle on the mirror image of the right answer for a whole shape
    (measured: victoria12 -> victoria7, with SI-RF and SI-HKS alike), and no local cue
    decides it reliably. It can also settle on the right side for some parts and the mirror
    for others (measured: michael3 -> michael5, victoria1 -> victoria21). ``sym`` is the
    target's own left/right symmetry on its points (:func:`~.symmetry.self_symmetry`). With
    ``d_tgt``, each point first chooses between its match and the match's mirror image so that
    all points agree on the side (:func:`~.symmetry.synchronise_sides`); the map so made and
    its mirror image are the two candidates (without ``d_tgt``: ``matched`` and
    ``sym o matched``). Of the two:

    * with ``reference`` (matches made independently, e.g. raw SI-RF with side functions,
      whose orientation is settled per shape), the candidate whose targets lie within
      :data:`MIRROR_VOTE_RADIUS` of the diameter of the reference's on more points wins, if
      it leads by :data:`MIRROR_VOTE_MARGIN` (measured: michael13 -> michael2, where the
      coverage test below picks the mirror);
    * otherwise a quick dense map is grown from each (ZoomOut with :data:`FLIP_TEST_REFINE`,
      on at most :data:`FLIP_TEST_VERTICES` vertices per shape) and the one that reaches more
      target vertices wins (a map that is wrong in orientation folds).

    When ``sym`` moves fewer than :data:`FLIP_TEST_MIN_CHANGE` of the matches (a target with
    no such symmetry) or fewer than 30 points are matched, ``matched`` is returned unchanged.

    Parameters
    ----------
    matched : (n_source_points,) int64 rows of ``tgt_points``
    sym : (n_target_points,) int64 rows of ``tgt_points``
    d_src, turn_src, turn_tgt : point distances and turning senses (see :func:`match_shapes`)
    sparse_src, tgt_points : (n,) int64 cleaned vertex ids of the matched points
    reference : (n_source_points,) int64 rows of ``tgt_points``, optional
    d_tgt : (n_target_points, n_target_points) float64
        Distances among the target points: for the side synchronisation, and needed with
        ``reference``.

    Returns
    -------
    (n_source_points,) int64 rows of ``tgt_points``
    """
    if matched.size < 30:
        return matched
    report(progress, "matching", 0.0)
    flipped = sym[matched]
    if np.mean(flipped != matched) < FLIP_TEST_MIN_CHANGE:
        return matched
    if d_tgt is not None:
        keep = synchronise_sides(matched, flipped, d_src, d_tgt)
        matched, flipped = np.where(keep, matched, flipped), np.where(keep, flipped, matched)
    if reference is not None and d_tgt is not None:
        near = MIRROR_VOTE_RADIUS * float(d_tgt.max())
        votes = [float(np.mean(d_tgt[candidate, reference] <= near)) for candidate in (matched, flipped)]
        if abs(votes[1] - votes[0]) >= MIRROR_VOTE_MARGIN:
            return flipped if votes[1] > votes[0] else matched
    report(progress, "matching", 0.5)
    basis_s, mass_s = _eigenbasis(source, FLIP_TEST_REFINE.k_final)
    basis_t, _ = _eigenbasis(target, FLIP_TEST_REFINE.k_final)
    sub_s = _vertex_subset(source.mesh.n_vertices, sparse_src, seed)
    sub_t = _vertex_subset(target.mesh.n_vertices, tgt_points, seed + 1)
    local_src = np.searchsorted(sub_s, sparse_src)
    local_tgt = np.searchsorted(sub_t, tgt_points)
    coverage = []
    for candidate in (matched, flipped):
        seeds = consistent_matches(candidate, d_src, None, turn_src, turn_tgt)
        dense = refine_dense(basis_s[sub_s], basis_t[sub_t], local_src[seeds], local_tgt[candidate][seeds],
                             FLIP_TEST_REFINE, source_mass=mass_s[sub_s])
        coverage.append(map_coverage(dense, sub_t.size))
    report(progress, "matching", 1.0)
    return flipped if coverage[1] > coverage[0] else matched


def checked_refinement(source: Any, target: Any, sparse_src: np.ndarray, tgt_points: np.ndarray,
                       matched: np.ndarray, confidence: Optional[np.ndarray], d_src: np.ndarray,
                       d_tgt: np.ndarray, turn_src: np.ndarray, turn_tgt: np.ndarray,
                       refine_params: RefineParams = RefineParams(k_final=60),
                       progress: Optional[ProgressCallback] = None) -> tuple[np.ndarray, dict]:
    """The dense map of ``method="refined"``: refined from the sparse matches, kept only when it
    is better than its seed by a ground-truth-free measure.

    Candidates: ``"seed"``, the sparse matches themselves extended to every source vertex
    (each vertex takes the match of its nearest matched point along the edges,
    :func:`~.correspondence.nearest_points`), and the refined maps of
    :func:`refined_candidates`. Each is scored by its metric distortion on the sparse points
    (:func:`~.correspondence.map_distortion`) on :data:`QUALITY_POINTS` of the sparse source
    points: the seed with the distances among its target points, a dense map with edge-graph
    distances among its images (exact, not snapped to the target points: snapping alone costs a
    dense map as much as the difference between a good refinement and its seed on TOSCA
    isometric pairs, e.g. cat10 -> cat7); the refined map with the lowest score is
    returned unless it scores worse than the seed (on a tie the dense map wins: it is the
    same at the points and smooth between them), else the seed.

    Parameters
    ----------
    source, target : ShapeAnalysis
    sparse_src : (n,) int64 source vertex ids; tgt_points : (m,) int64 target vertex ids
    matched : (n,) int64 rows of ``tgt_points`` (the seed); confidence : (n,) float64 or None
    d_src, d_tgt : (n, n), (m, m) float64 geodesic distances among the points
    turn_src, turn_tgt : (n, n), (m, m) float64 turning senses (:func:`~.correspondence.turning_sense`)
    refine_params : RefineParams

    Returns
    -------
    dense : (n_source_vertices,) int64 target vertex of every source vertex
    quality : dict
        ``criterion`` (str), ``scores`` ({name: float}, lower is better), ``kept`` (name).
    """
    report(progress, "refining", 0.0)
    sparse_tgt = tgt_points[matched]
    probe = np.sort(np.random.default_rng(0).choice(sparse_src.size, min(QUALITY_POINTS, sparse_src.size),
                                                    replace=False))
    ds = d_src[np.ix_(probe, probe)]
    scales = (float(d_src.max()), float(d_tgt.max()))

    def score(dense: np.ndarray) -> float:
        from scipy.sparse.csgraph import dijkstra

        images = dense[sparse_src[probe]]
        distinct, rows = np.unique(images, return_inverse=True)
        dt = dijkstra(target.edge_graph, directed=False, indices=distinct)[:, distinct]
        return map_distortion(ds, 0.5 * (dt + dt.T), rows.reshape(-1), scales=scales)

    candidates = {"seed": sparse_tgt[nearest_points(source.edge_graph, sparse_src)]}
    scores = {"seed": map_distortion(ds, d_tgt, matched[probe], scales=scales)}
    refined = refined_candidates(source, target, sparse_src, sparse_tgt, matched, confidence, d_src, turn_src,
                                 turn_tgt, refine_params, score, substage(progress, 0.0, 0.95))
    for name, dense in refined.items():
        candidates[name], scores[name] = dense, score(dense)
    best = min(refined, key=scores.get)
    kept = best if scores[best] <= scores["seed"] else "seed"
    report(progress, "refining", 1.0)
    return candidates[kept], {"criterion": QUALITY_CRITERION, "scores": scores, "kept": kept}


#: Source points (a seeded subset of the sparse points) :func:`checked_refinement` measures the
#: distortion on: one edge-graph Dijkstra per image of a dense map (~0.3 s per candidate at 5k)
QUALITY_POINTS = 300

#: What :func:`checked_refinement` measures (reported in ``MatchResult.quality``)
QUALITY_CRITERION = ("metric distortion on the sparse points: mean |d_S(i,j) - d_T(m(i),m(j))| / mean d_S(i,j), "
                     "on 300 sparse points, distances divided by the largest among the sparse points; "
                     "lower is better")


def refined_candidates(source: Any, target: Any, sparse_src: np.ndarray, sparse_tgt: np.ndarray,
                       matched: np.ndarray, confidence: Optional[np.ndarray], d_src: np.ndarray,
                       turn_src: np.ndarray, turn_tgt: np.ndarray, refine_params: RefineParams,
                       score: Callable[[np.ndarray], float],
                       progress: Optional[ProgressCallback] = None) -> dict[str, np.ndarray]:
    """``{name: (n_source_vertices,) int64}``: the refined maps :func:`checked_refinement` chooses from.

    * ``"zoomout"``: ZoomOut (:func:`~.correspondence.refine_dense`) from the
      orientation-consistent matches (:func:`~.correspondence.consistent_matches`);
    * ``"zoomout-all"``: ZoomOut from all sparse matches. Across classes (gorilla -> human) the
      turning-sense test rejects many right matches, and a functional map fitted to the few left
      over misplaces limbs (measured on the TOSCA non-isometric dev pairs: docs/nonisometric.md);
    * ``"reoriented"``: only when the better of the two (by :func:`~.correspondence.map_distortion`)
      mirrors more than :data:`REORIENT_SHARE` of the sparse points
      (:func:`~.correspondence.map_orientation`), ZoomOut again from the points where it keeps
      the orientation (which drops mirrored parts).

    ``score(dense) -> float`` is the check's measure (lower is better).
    """
    basis_s, mass_s = _eigenbasis(source, max(REFINE_EIGENPAIRS, refine_params.k_final))
    basis_t, _ = _eigenbasis(target, max(REFINE_EIGENPAIRS, refine_params.k_final))
    seeds = consistent_matches(matched, d_src, confidence, turn_src, turn_tgt)
    out = {"zoomout": refine_dense(basis_s, basis_t, sparse_src[seeds], sparse_tgt[seeds], refine_params,
                                   source_mass=mass_s, progress=substage(progress, 0.0, 0.4)),
           "zoomout-all": refine_dense(basis_s, basis_t, sparse_src, sparse_tgt, refine_params,
                                       source_mass=mass_s, progress=substage(progress, 0.4, 0.8))}
    best = min(out, key=lambda name: score(out[name]))
    orientation = map_orientation(source.mesh.vertices, source.mesh.faces, target.mesh.vertices,
                                  target.mesh.faces, out[best])[sparse_src]
    keep = sparse_src[orientation > 0.5]
    if np.mean(orientation < 0) > REORIENT_SHARE and keep.size >= 3:
        out["reoriented"] = refine_dense(basis_s, basis_t, keep, out[best][keep], refine_params, source_mass=mass_s,
                                         progress=substage(progress, 0.8, 1.0))
    return out


#: :func:`refined_candidates` re-seeds from the orientation-keeping points when the map mirrors
#: more than this share of the sparse points
REORIENT_SHARE = 0.1


def _vertex_subset(n_vertices: int, keep: np.ndarray, seed: int) -> np.ndarray:
    """(m,) int64 sorted vertex ids: all of them up to ``FLIP_TEST_VERTICES``, else a seeded
    random subset of that size plus ``keep``. The mirror test runs at this resolution, so its
    cost does not grow with the mesh."""
    if n_vertices <= FLIP_TEST_VERTICES:
        return np.arange(n_vertices, dtype=np.int64)
    chosen = np.random.default_rng(seed).choice(n_vertices, FLIP_TEST_VERTICES, replace=False)
    return np.union1d(chosen, np.asarray(keep, dtype=np.int64))


def _both_shapes(compute: Callable[[Any, np.ndarray, Optional[ProgressCallback]], np.ndarray],
                 first: tuple[Any, np.ndarray], second: tuple[Any, np.ndarray],
                 progress: Optional[ProgressCallback]) -> tuple[np.ndarray, np.ndarray]:
    """``compute(analysis, points, progress)`` for two shapes at once, in two threads.

    The per-shape work (eigenpairs, SDF, AGD, rings, coding) is numpy/scipy/C code that
    releases the GIL, so on two cores the pair takes about the time of one shape. The
    progress reported is the mean of the two shapes' fractions, per stage; a ``Cancelled``
    (or any error) raised in either thread reaches the caller. OpenBLAS runs on one thread
    meanwhile: two Lanczos solves with two BLAS threads each oversubscribe two cores (20k
    vertices: 4.5 s against 3.5 s for both shapes' eigenpairs).
    """
    if first[0] is second[0]:
        return compute(*first, progress), compute(*second, progress)
    lock = threading.Lock()
    fractions: dict[str, list[float]] = {}

    def reporter(slot: int) -> Optional[ProgressCallback]:
        if progress is None:
            return None

        def callback(stage: str, fraction: float) -> None:
            with lock:
                pair = fractions.setdefault(stage, [0.0, 0.0])
                pair[slot] = float(fraction)
                mean = 0.5 * (pair[0] + pair[1])
            progress(stage, mean)
        return callback

    from sirf_viewer.engine.parallel.threads import single_threaded_blas

    with single_threaded_blas(), ThreadPoolExecutor(max_workers=2, thread_name_prefix="sirf-shape") as pool:
        futures = [pool.submit(compute, *first, reporter(0)), pool.submit(compute, *second, reporter(1))]
        return futures[0].result(), futures[1].result()


def _features(source: Any, target: Any, src_points: np.ndarray, tgt_points: np.ndarray, descriptor: str,
              dictionary: Any, ring_params: Any, progress: Optional[ProgressCallback],
              sirf_options: Any = None, handedness_weight: float = HANDEDNESS_WEIGHT
              ) -> tuple[np.ndarray, np.ndarray]:
    if descriptor == "sihks":
        f_src = sihks_features(source, src_points, substage(progress, 0.0, 0.5))
        f_tgt = sihks_features(target, tgt_points, substage(progress, 0.5, 1.0))
        f_src, f_tgt = _standardise(f_src, f_tgt)
    else:
        def one(analysis: Any, points: np.ndarray, callback: Optional[ProgressCallback]) -> np.ndarray:
            return sirf_features_at(analysis, points, dictionary, ring_params, callback, sirf_options,
                                    handedness_weight)

        f_src, f_tgt = _both_shapes(one, (source, src_points), (target, tgt_points), progress)
    report(progress, "descriptors", 1.0)
    try:
        return _fill_nan_rows(f_src), _fill_nan_rows(f_tgt)
    except CorrespondenceError as exc:
        raise MatchError(str(exc)) from exc
