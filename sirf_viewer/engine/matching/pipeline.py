"""Shape matching end to end (paper section 4.1): the one orchestration of the GUI, the CLI and benchmarks.

``match_shapes(source, target, MatchOptions(...), dictionary=...)`` takes two per-shape facades
(:class:`MatchShape`, e.g. :class:`~sirf_viewer.engine.api.shape.ShapeAnalysis`, cached per mesh),
computes per-point features (SI-RF or SI-HKS), matches them (raw / spectral / refined,
:mod:`.correspondence`) and returns a :class:`MatchResult` in cleaned vertex ids with the time
spent in each stage.

Progress stages: ``"descriptors"``, ``"coding"``, ``"matching"``, ``"refining"``;
a client cancels by raising :class:`~.progress.Cancelled` from the callback.
"""

from __future__ import annotations

import contextlib
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from functools import wraps
from typing import Callable, Hashable, Optional, Protocol, TypeVar

import numpy as np
import scipy.sparse as sp

from sirf_viewer.engine.coding.dictionary_file import check_compatible
from sirf_viewer.engine.coding.sirf import RECOMMENDED, SirfOptions, sirf_features
from sirf_viewer.engine.coding.sisc import CODING_CHUNK, Dictionary, encode_chunks
from sirf_viewer.engine.features.descriptors import AGD_COLUMN, SIHKS_COLUMNS
from sirf_viewer.engine.features.handedness import N_FIELDS
from sirf_viewer.engine.geometry.geodesic import GeodesicSolver
from sirf_viewer.engine.geometry.mesh import Mesh
from sirf_viewer.engine.geometry.proxy import Proxy, decimates_in_workers, lift_dense_map
from sirf_viewer.engine.matching.sizes import MAX_VERTICES, MIN_PROXY_VERTICES, PROXY_VERTICES
from sirf_viewer.engine.rings.iso_rings import RingParams, fill_failed_rings
from sirf_viewer.engine.matching.correspondence import (
    RefineParams,
    SpectralParams,
    consistent_matches,
    map_coverage,
    map_orientation,
    match_raw,
    orientation_consistency,
    match_spectral,
    nearest_points,
    refine_dense,
    turning_sense,
)
from sirf_viewer.engine.progress import ProgressCallback, report, substage
from sirf_viewer.engine.parallel.threads import single_threaded_blas
from sirf_viewer.engine.matching.raw_sides import SideCandidates, agreeing_side, synchronised_candidates
from sirf_viewer.engine.matching.map_quality import (
    QUALITY_CRITERION,
    SEED_MARGIN,
    MapMeasure,
    choose_map,
    local_orientation,
    mean_orientation,
)
from sirf_viewer.engine.matching.mirrored_parts import PartFlipParams, flip_mirrored_parts, symmetry_map
from sirf_viewer.engine.matching.smoothing import SmoothParams, smoothed_map, smoothing_filter
from sirf_viewer.engine.matching.symmetry import (
    SideParams,
    match_raw_with_sides,
    odd_functions,
    self_symmetry,
    synchronise_sides,
)

T = TypeVar("T")

#: Bump when the same inputs give different matches (caches of results key on it).
PIPELINE_VERSION = 16
DESCRIPTORS = ("sirf", "sihks")
METHODS = ("raw", "spectral", "refined")
REFINE_EIGENPAIRS = 60
#: Weight of the global handedness block appended to SI-RF for matching (:mod:`.handedness`;
#: 0 disables it). Chosen on the 12 TOSCA test pairs of `sirf eval --every 24` (raw SI-RF, fraction
#: within 0.15): 0 -> 0.759, 0.4 -> 0.794, 0.8 -> 0.793, 1.2 -> 0.763 (block RMS norm = weight).
HANDEDNESS_WEIGHT = 0.4
#: ZoomOut used only to decide between a match and its mirror image (cheaper than the final one)
FLIP_TEST_REFINE = RefineParams(k_final=60, max_samples=1000)
SYMMETRY_EXCLUDE_RADIUS = 0.05  # self-symmetry candidates: not within this fraction of the diameter
FLIP_TEST_VERTICES = 6000  # the mirror test's dense maps use at most this many vertices per shape
FLIP_TEST_MIN_CHANGE = 0.2  # the mirror test runs when the target's symmetry moves this many matches
MIRROR_VOTE_RADIUS = 0.1  # mirror test with reference matches: "agrees" within this fraction of the diameter
MIRROR_VOTE_MARGIN = 0.2  # ... and decides when one candidate agrees on this many more points


class MatchError(ValueError):
    """Inputs of :func:`match_shapes` do not fit (names the parameter and the problem)."""


class MatchShape(Protocol):
    """What matching asks of one shape: the per-shape facade (:class:`~sirf_viewer.engine.api.shape.ShapeAnalysis`).

    Every method is cached by the facade; ``memo`` keeps results that depend on more than the
    mesh (SI-RF at a set of points, the distances among them, the self-symmetry).
    """

    mesh: Mesh
    solver: GeodesicSolver

    @property
    def vertex_areas(self) -> np.ndarray: ...
    def laplacian(self) -> tuple[sp.csr_matrix, sp.csr_matrix]: ...
    @property
    def edge_graph(self) -> sp.csr_matrix: ...
    def feature_points(
        self, n_points: int, seed: int = 0, progress: Optional[ProgressCallback] = None
    ) -> np.ndarray: ...
    def vertex_descriptors(self, progress: Optional[ProgressCallback] = None) -> np.ndarray: ...
    def ring_descriptors(
        self,
        centers: np.ndarray,
        params: Optional[RingParams] = None,
        start_angle: float = 0.0,
        progress: Optional[ProgressCallback] = None,
    ) -> np.ndarray: ...
    def handedness(self, progress: Optional[ProgressCallback] = None) -> np.ndarray: ...
    def eigenpairs(
        self, k: int = 100, progress: Optional[ProgressCallback] = None
    ) -> tuple[np.ndarray, np.ndarray]: ...
    def point_distances(
        self, points: np.ndarray, progress: Optional[ProgressCallback] = None, stage: str = "matching"
    ) -> np.ndarray: ...
    def memo(self, kind: str, key: Hashable, compute: Callable[[], T], keep: int = 2) -> T: ...
    def proxy(self, n_vertices: int) -> tuple["MatchShape", Proxy]: ...
    def memo_from_prefix(
        self, kind: str, key: tuple, compute: Callable[[], np.ndarray], take: Callable[[np.ndarray, int], np.ndarray]
    ) -> np.ndarray: ...


@dataclass(frozen=True, kw_only=True)
class MatchOptions:
    """Everything a match depends on besides the two shapes, the dictionary and explicit source vertices.

    Attributes
    ----------
    descriptor : "sirf" or "sihks"
        Also "SI-RF", "SI-HKS" (normalised on construction).
    method : "raw", "spectral" or "refined"
    n_samples : int
        FPS points on the source (unless explicit source vertices) and target candidates, >= 3.
    n_target_samples : int, optional
        Target candidates (default ``n_samples``).
    seed : int
        Seed of every random choice.
    spectral, refine : SpectralParams, RefineParams
        See :mod:`.correspondence`.
    smooth : SmoothParams, optional
        ``method="refined"``: the Dirichlet-smoothed ZoomOut after the refinement
        (:mod:`.smoothing`, checked by :func:`checked_smoothing`); None: not run.
    mirrored_parts : PartFlipParams, optional
        ``method="refined"``, after a smoothing that ran: parts of the map that went to their
        mirror image are flipped back where that scores better (:mod:`.mirrored_parts`,
        :func:`checked_part_flips`), and a seed the check kept between shapes that are not
        near-isometric is compared again with the refined candidates so finished
        (:func:`finished_rival`); None: neither runs.
    rings : RingParams
        Rings for SI-RF (default: the paper's Nr=4, Ns=80, r=0.08); a dictionary must fit them.
    sirf : SirfOptions
        SI-RF variant (default ``sirf.RECOMMENDED``; ``SirfOptions()`` is the paper's |FFT|).
    handedness_weight : float
        Weight of the global handedness block appended to SI-RF (0: none), see :func:`sirf_features_at`.
    sides : SideParams
        Side functions for raw SI-RF matching from FPS samples (:mod:`.symmetry`;
        ``SideParams(n_functions=0)`` gives the plain nearest neighbour, as do SI-HKS and explicit
        source vertices).
    refine_samples : int, optional
        ``method="refined"``: FPS points of each shape whose sparse matches seed the dense map
        (default :data:`REFINE_SAMPLES`; at most ``n_samples``), see :func:`sample_counts`.
    max_vertices : int, optional
        A shape with more vertices is matched on a copy decimated to ``proxy_vertices``
        (:func:`~sirf_viewer.engine.geometry.proxy.decimated_proxy`), and the result is reported
        on its own vertices (default :data:`MAX_VERTICES`; None: every shape as it is).
    proxy_vertices : int
        Vertices of that copy (default :data:`PROXY_VERTICES`; at most ``max_vertices``).
    """

    descriptor: str = "sirf"
    method: str = "raw"
    n_samples: int = 1000
    n_target_samples: Optional[int] = None
    seed: int = 0
    spectral: SpectralParams = SpectralParams(n_candidates=10, sigma=0.05)
    refine: RefineParams = RefineParams(k_final=60)
    smooth: Optional[SmoothParams] = SmoothParams()
    mirrored_parts: Optional[PartFlipParams] = PartFlipParams()
    rings: RingParams = RingParams()
    sirf: SirfOptions = RECOMMENDED
    handedness_weight: float = HANDEDNESS_WEIGHT
    sides: SideParams = SideParams()
    refine_samples: Optional[int] = None
    max_vertices: Optional[int] = MAX_VERTICES
    proxy_vertices: int = PROXY_VERTICES

    def __post_init__(self) -> None:
        object.__setattr__(self, "descriptor", normalise_descriptor(self.descriptor))
        object.__setattr__(self, "method", normalise_method(self.method))
        if int(self.n_samples) != self.n_samples or self.n_samples < 3:
            raise MatchError(f"n_samples must be an integer of at least 3, got {self.n_samples}")
        if int(self.proxy_vertices) != self.proxy_vertices or self.proxy_vertices < MIN_PROXY_VERTICES:
            raise MatchError(
                f"proxy_vertices must be an integer of at least {MIN_PROXY_VERTICES}, got {self.proxy_vertices}"
            )
        if self.max_vertices is not None and (
            int(self.max_vertices) != self.max_vertices or self.max_vertices < self.proxy_vertices
        ):
            raise MatchError(
                f"max_vertices must be an integer of at least proxy_vertices ({self.proxy_vertices}) "
                f"or None, got {self.max_vertices}"
            )

    def sample_counts(self) -> tuple[int, int]:
        """``(source points, target points)`` sampled by FPS (:func:`sample_counts`)."""
        return sample_counts(self.method, self.n_samples, self.n_target_samples, self.refine_samples)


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
        For ``method="raw"`` with side functions: ``{"raw_sides": ...}``, how the matches were
        made one-sided (:func:`raw_sides_quality`).
    matched_on : tuple of (int, int) or None
        Vertex counts of the decimated copies the shapes were matched on
        (``MatchOptions.max_vertices``), None when both were matched as they are. Every vertex
        id above is one of the shapes' own.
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
    matched_on: Optional[tuple[int, int]] = None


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


def feature_points(
    analysis: MatchShape, n_points: int, seed: int = 0, progress: Optional[ProgressCallback] = None
) -> np.ndarray:
    """(n_points,) int64 farthest-point samples of one shape (cached by the facade)."""
    n = analysis.mesh.n_vertices
    if n_points > n:
        raise MatchError(f"{analysis.mesh.source}: {n_points} samples requested but the mesh has {n} vertices")
    return np.asarray(analysis.feature_points(int(n_points), seed=int(seed), progress=progress), dtype=np.int64)


def sihks_features(analysis: MatchShape, points: np.ndarray, progress: Optional[ProgressCallback] = None) -> np.ndarray:
    """(n_points, 6) float64 SI-HKS (columns 1-6 of the per-vertex descriptors) at ``points``."""
    return np.asarray(analysis.vertex_descriptors(progress=progress))[np.asarray(points), SIHKS_COLUMNS]


def sirf_features_at(
    analysis: MatchShape,
    points: np.ndarray,
    dictionary: Optional[Dictionary] = None,
    ring_params: Optional[RingParams] = None,
    progress: Optional[ProgressCallback] = None,
    sirf_options: Optional[SirfOptions] = None,
    handedness_weight: float = HANDEDNESS_WEIGHT,
) -> np.ndarray:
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
    ring_params = ring_params or RingParams()
    if dictionary is not None:
        check_dictionary(dictionary, ring_params)
    points = np.asarray(points, dtype=np.int64)
    options = sirf_options or RECOMMENDED
    key = _feature_key("sirf", points, dictionary, ring_params, options, handedness_weight)
    return analysis.memo_from_prefix(
        "sirf",
        key,
        lambda: _sirf_features(analysis, points, dictionary, ring_params, progress, options, float(handedness_weight)),
        lambda rows, n: rows[:n],
    )


def _feature_key(
    descriptor: str,
    points: np.ndarray,
    dictionary: Optional[Dictionary],
    ring_params: Optional[RingParams],
    sirf_options: Optional[SirfOptions],
    handedness_weight: float,
) -> Optional[tuple]:
    """Everything SI-RF at ``points`` of one shape depends on; None for SI-HKS, whose features
    are standardised over both shapes of a pair."""
    if descriptor != "sirf":
        return None
    return (
        np.asarray(points, dtype=np.int64).tobytes(),
        dictionary,
        ring_params or RingParams(),
        sirf_options or RECOMMENDED,
        float(handedness_weight),
    )


def _shape_symmetry(
    analysis: MatchShape,
    feature_key: Optional[tuple],
    features: np.ndarray,
    n_handedness: int,
    dist: np.ndarray,
    turning: np.ndarray,
    spectral_params: SpectralParams,
    seed: int,
) -> np.ndarray:
    """:func:`~.symmetry.self_symmetry` of one shape's points, kept by the facade when the
    features are the shape's own (``feature_key`` not None)."""

    def compute() -> np.ndarray:
        return self_symmetry(features, n_handedness, dist, turning, spectral_params, SYMMETRY_EXCLUDE_RADIUS, seed)

    if feature_key is None:
        return compute()
    return analysis.memo(
        "symmetry", feature_key + (int(n_handedness), spectral_params, SYMMETRY_EXCLUDE_RADIUS, int(seed)), compute
    )


def _sirf_features(
    analysis: MatchShape,
    points: np.ndarray,
    dictionary: Optional[Dictionary],
    ring_params: RingParams,
    progress: Optional[ProgressCallback],
    options: SirfOptions,
    handedness_weight: float,
) -> np.ndarray:
    """:func:`sirf_features_at`, computed."""
    report(progress, "descriptors", 0.0)
    rd = analysis.ring_descriptors(
        np.asarray(points), params=ring_params, progress=substage(progress, 0.0, 0.5) if progress else None
    )
    rd, _ = fill_failed_rings(rd)
    bad = ~np.isfinite(rd).all(axis=(1, 2, 3))
    if dictionary is None:
        spectrum = np.abs(np.fft.rfft(rd, axis=2))  # (n, Nr, Ns/2+1, 8)
        feats = spectrum.reshape(rd.shape[0], -1).astype(np.float32)
    else:
        rd = np.where(bad[:, None, None, None], 0.0, rd)
        feats = coded_sirf_features(dictionary, rd, options, progress)
    if handedness_weight > 0:
        hand = np.asarray(analysis.handedness())[np.asarray(points)]
        hand = hand * (float(handedness_weight) / np.sqrt(hand.shape[1]))
        feats = np.concatenate([feats, hand.astype(np.float32)], axis=1)
    feats[bad] = np.nan
    return feats


def coded_sirf_features(
    dictionary: Dictionary,
    ring_descriptors: np.ndarray,
    options: SirfOptions,
    progress: Optional[ProgressCallback] = None,
    chunk: int = CODING_CHUNK,
) -> np.ndarray:
    """(n_points, D) float32 SI-RF of ring descriptors ``(n_points, n_rings, n_samples, 8)``.

    Coded ``chunk`` points at a time (:func:`~sirf_viewer.engine.coding.sisc.encode_chunks`: the
    codes of 1000 points are 205 MB, and the feature step makes complex copies of them); a point's
    code depends on that point only, so the result does not depend on ``chunk``. Stage ``"coding"``.
    """
    blocks = [
        np.asarray(
            sirf_features(codes, options, dictionary=dictionary, ring_descriptors=ring_descriptors[part]),
            dtype=np.float32,
        )
        for part, codes in encode_chunks(dictionary, ring_descriptors, chunk, progress=progress)
    ]
    report(progress, "coding", 1.0)
    return np.concatenate(blocks, axis=0)


def check_dictionary(dictionary: Dictionary, ring_params: RingParams) -> None:
    """Raise ``DictionaryError`` unless the dictionary codes descriptors of ``ring_params`` (8 channels)."""
    check_compatible(dictionary, ring_params.n_rings, ring_params.n_samples, 8)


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


def _orientation_scalar(analysis: MatchShape) -> np.ndarray:
    """(n_vertices,) float64 AGD: the intrinsic scalar whose gradient orients the spectral term."""
    return np.asarray(analysis.vertex_descriptors())[:, AGD_COLUMN]


def _eigenbasis(analysis: MatchShape, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(evecs (n, k), lumped mass (n,)) of one shape, both cached by the facade."""
    _, evecs = analysis.eigenpairs(k)
    return evecs, analysis.vertex_areas


@dataclass(frozen=True, eq=False)
class MatchedPoints:
    """The points of a pair being matched, with what the mirror test and the refinement measure on them.

    Attributes
    ----------
    source, target : MatchShape
    source_points : (n,) int64
        Cleaned source vertex ids of the matched points.
    target_points : (m,) int64
        Cleaned target vertex ids of the candidates (matches are rows of this array).
    source_dist : (n, n) float64
    target_dist : (m, m) float64
        Geodesic distances among the points, mesh units.
    source_turn : (n,) float64
    target_turn : (m,) float64
        Turning senses at the points (:func:`~.correspondence.turning_sense`).
    """

    source: MatchShape
    target: MatchShape
    source_points: np.ndarray
    target_points: np.ndarray
    source_dist: np.ndarray
    target_dist: np.ndarray
    source_turn: np.ndarray
    target_turn: np.ndarray


#: FPS points of each shape that seed a refined map (at most ``n_samples``). Fewer is cheaper
#: (rings and coding scale with it) but the seeds themselves get worse. With the PIPELINE_VERSION 7
#: check, refined (within 0.15 / mean error) on 13 TOSCA isometric pairs (every 24th test pair +
#: michael13 -> michael2): 0.995 / 0.017 from 1000 points, 0.988 / 0.021 from 500 (horse14 ->
#: horse7 0.898), 0.993 / 0.020 from 350; on 14 gorilla -> human pairs 0.859 / 0.110, 0.831 /
#: 0.126 and 0.739 / 0.150 (350 points broke three seeds as a whole, e.g. gorilla_01 -> man_05
#: 0.848 -> 0.258). So the default stays 1000; ``refine_samples`` trades accuracy for time
#: (docs/speed.md, docs/nonisometric.md section 8).
REFINE_SAMPLES = 1000


def sample_counts(
    method: str, n_samples: int, n_target_samples: Optional[int] = None, refine_samples: Optional[int] = None
) -> tuple[int, int]:
    """``(source points, target points)`` that :func:`match_shapes` samples by FPS.

    ``n_samples`` and ``n_target_samples`` (default ``n_samples``) for raw and spectral
    matching; for ``"refined"`` both at most ``refine_samples`` (default :data:`REFINE_SAMPLES`)
    unless ``n_target_samples`` is given.
    """
    n_source = int(n_samples)
    n_target = int(n_target_samples or n_samples)
    if normalise_method(method) == "refined":
        cap = max(3, int(refine_samples or REFINE_SAMPLES))
        n_source = min(n_source, cap)
        if not n_target_samples:
            n_target = min(n_target, cap)
    return n_source, n_target


def _one_blas_thread(function: Callable) -> Callable:
    """Run ``function`` with OpenBLAS on one thread (:func:`~sirf_viewer.engine.parallel.threads.single_threaded_blas`).

    The pipeline's parallelism is its own (two shapes in two threads, worker processes, row
    blocks of the nearest-neighbour searches in threads); a multi-threaded OpenBLAS next to
    it spins its threads: measured on the shared 2-core machine, a (3000 x 60) ZoomOut fit
    took 208 ms of CPU with two BLAS threads and 3 ms with one.
    """

    @wraps(function)
    def wrapper(*args: object, **kwargs: object) -> MatchResult:
        with single_threaded_blas():
            return function(*args, **kwargs)

    return wrapper


@_one_blas_thread
def match_shapes(
    source: MatchShape,
    target: MatchShape,
    options: MatchOptions = MatchOptions(),
    *,
    dictionary: Optional[Dictionary] = None,
    source_vertices: Optional[np.ndarray] = None,
    progress: Optional[ProgressCallback] = None,
) -> MatchResult:
    """Match ``source`` to ``target``.

    Parameters
    ----------
    source, target : MatchShape
        Cached per-mesh facades (:class:`~sirf_viewer.engine.api.shape.ShapeAnalysis`).
    options : MatchOptions
        Descriptor, method, samples, seed and the parameters of every step.
    dictionary : Dictionary, optional
        For ``descriptor="sirf"``; without it SI-RF falls back to |FFT| of raw ring descriptors.
        It must fit ``options.rings``.
    source_vertices : (n,) int64, optional
        Cleaned source vertex ids to match exactly (refined: the dense map is reported there).
    progress : ProgressCallback, optional
        Stages ``"descriptors"``, ``"coding"``, ``"matching"``, ``"refining"``; raise ``Cancelled`` to stop.

    Returns
    -------
    MatchResult
    """
    if matched_on_copy(source, options) or matched_on_copy(target, options):
        return _match_on_proxies(source, target, options, dictionary, source_vertices, progress)
    return _match_as_given(source, target, options, dictionary, source_vertices, progress)


def matched_on_copy(shape: MatchShape, options: MatchOptions) -> bool:
    """True when :func:`match_shapes` matches ``shape`` on a decimated copy (more than
    ``options.max_vertices`` vertices)."""
    return options.max_vertices is not None and shape.mesh.n_vertices > options.max_vertices


def matching_shape(shape: MatchShape, options: MatchOptions) -> tuple[MatchShape, Optional[Proxy]]:
    """The shape :func:`match_shapes` computes on: ``shape`` itself, or its copy decimated to
    ``options.proxy_vertices`` (``shape.proxy``) when :func:`matched_on_copy`; and the proxy (or None)."""
    if not matched_on_copy(shape, options):
        return shape, None
    return shape.proxy(int(options.proxy_vertices))


def matching_shapes(
    source: MatchShape, target: MatchShape, options: MatchOptions
) -> tuple[tuple[MatchShape, Optional[Proxy]], tuple[MatchShape, Optional[Proxy]]]:
    """:func:`matching_shape` of both shapes: the two decimations at once when they run in worker
    processes, else one after the other in this thread (pymeshlab only in the main thread or a
    worker, see ``proxy._PYMESHLAB_LOCK``)."""
    if not decimates_in_workers():
        return matching_shape(source, options), matching_shape(target, options)
    with two_threads("sirf-proxy") as pool:
        jobs = [pool.submit(matching_shape, shape, options) for shape in (source, target)]
        return jobs[0].result(), jobs[1].result()


def _match_on_proxies(
    source: MatchShape,
    target: MatchShape,
    options: MatchOptions,
    dictionary: Optional[Dictionary],
    source_vertices: Optional[np.ndarray],
    progress: Optional[ProgressCallback],
) -> MatchResult:
    """:func:`match_shapes` on the shapes' decimated copies, reported on the shapes' own vertices.

    Matched proxy vertices are vertices of the full meshes (the decimation moves none). Raw and
    spectral matching of explicit source vertices match their edge-nearest proxy vertices; a
    refined dense map is lifted from the copies' dense map
    (:func:`~sirf_viewer.engine.geometry.proxy.lift_dense_map`).
    """
    clock = time.perf_counter()
    report(progress, "proxy", 0.0)
    if source_vertices is not None:
        source_vertices = _checked_source_vertices(source, source_vertices)
    (coarse_src, proxy_src), (coarse_tgt, proxy_tgt) = matching_shapes(source, target, options)
    report(progress, "proxy", 1.0)
    elapsed = time.perf_counter() - clock
    to_src, from_src = _vertex_maps(source, proxy_src)
    to_tgt, _ = _vertex_maps(target, proxy_tgt)
    explicit = source_vertices is not None
    # refined: the copy's dense map of every vertex (explicit vertices only pick from the lifted map)
    coarse_vertices = from_src[source_vertices] if explicit and options.method != "refined" else None
    result = _match_as_given(coarse_src, coarse_tgt, options, dictionary, coarse_vertices, progress)
    if result.method == "refined":
        dense = np.full(coarse_src.mesh.n_vertices, -1, dtype=np.int64)
        dense[result.source_vertices] = result.target_vertices
        out_src = source_vertices if explicit else np.arange(source.mesh.n_vertices, dtype=np.int64)
        out_tgt = _full_dense_map(source, proxy_src, target, proxy_tgt, dense)[out_src]
    elif explicit:
        out_src, out_tgt = source_vertices, to_tgt[result.target_vertices]
    else:
        out_src, out_tgt = to_src[result.source_vertices], to_tgt[result.target_vertices]
    result.timings["proxy"] = elapsed
    return replace(
        result,
        source_vertices=np.asarray(out_src, dtype=np.int64),
        target_vertices=np.asarray(out_tgt, dtype=np.int64),
        sparse_source=to_src[result.sparse_source],
        sparse_target=to_tgt[result.sparse_target],
        matched_on=(coarse_src.mesh.n_vertices, coarse_tgt.mesh.n_vertices),
    )


def _full_dense_map(
    source: MatchShape, proxy_src: Optional[Proxy], target: MatchShape, proxy_tgt: Optional[Proxy], dense: np.ndarray
) -> np.ndarray:
    """(n_source_vertices,) int64 full target vertex of every full source vertex, from the copies'
    dense map (:func:`~sirf_viewer.engine.geometry.proxy.lift_dense_map`)."""
    if proxy_src is None:
        return dense if proxy_tgt is None else proxy_tgt.full_ids[dense]
    if proxy_tgt is None:
        identity = np.arange(target.mesh.n_vertices, dtype=np.int64)
        proxy_tgt = Proxy(target.mesh, identity, identity)
    return lift_dense_map(source.mesh, proxy_src, target.mesh, proxy_tgt, dense)


def _vertex_maps(shape: MatchShape, proxy: Optional[Proxy]) -> tuple[np.ndarray, np.ndarray]:
    """``(matched vertex -> own vertex, own vertex -> matched vertex)`` int64 arrays."""
    if proxy is None:
        identity = np.arange(shape.mesh.n_vertices, dtype=np.int64)
        return identity, identity
    return proxy.full_ids, proxy.nearest


def _checked_source_vertices(source: MatchShape, source_vertices: np.ndarray) -> np.ndarray:
    source_vertices = np.asarray(source_vertices, dtype=np.int64).reshape(-1)
    if source_vertices.size == 0:
        raise MatchError("source_vertices is empty")
    bad = source_vertices[(source_vertices < 0) | (source_vertices >= source.mesh.n_vertices)]
    if bad.size:
        raise MatchError(f"source vertex {int(bad[0])} is out of range 0..{source.mesh.n_vertices - 1}")
    return source_vertices


def _match_as_given(
    source: MatchShape,
    target: MatchShape,
    options: MatchOptions,
    dictionary: Optional[Dictionary],
    source_vertices: Optional[np.ndarray],
    progress: Optional[ProgressCallback],
) -> MatchResult:
    """:func:`match_shapes` on the two shapes as they are."""
    descriptor, method, seed = options.descriptor, options.method, options.seed
    n_samples, n_target = sample_counts(method, options.n_samples, options.n_target_samples, options.refine_samples)
    ring_params, sirf_options, handedness_weight = options.rings, options.sirf, options.handedness_weight
    spectral_params, refine_params, side_params = options.spectral, options.refine, options.sides
    if target.mesh.n_vertices < n_target:
        raise MatchError(
            f"{target.mesh.source}: the target has {target.mesh.n_vertices} vertices, "
            f"fewer than the {n_target} samples requested"
        )
    explicit = source_vertices is not None
    if descriptor == "sirf" and dictionary is not None:
        check_dictionary(dictionary, ring_params)
    if explicit:
        source_vertices = _checked_source_vertices(source, source_vertices)
    timings: dict[str, float] = {}
    clock = time.perf_counter()
    report(progress, "descriptors", 0.0)
    if method == "refined" or not explicit:
        sparse_src = feature_points(source, min(n_samples, source.mesh.n_vertices), seed)
    else:
        sparse_src = source_vertices
    tgt_points = feature_points(target, n_target, seed)
    f_src, f_tgt = _features(
        source,
        target,
        sparse_src,
        tgt_points,
        descriptor,
        dictionary,
        ring_params,
        progress,
        sirf_options,
        handedness_weight,
    )
    timings["descriptors"] = time.perf_counter() - clock
    clock = time.perf_counter()
    report(progress, "matching", 0.0)
    confidence = None
    candidates, quality = None, None  # raw with side functions: its one-sided maps and their report
    n_hand = _handedness_columns(descriptor, handedness_weight)
    with_sides = descriptor == "sirf" and not explicit and side_params.n_functions > 0
    if method == "raw" and not with_sides:
        matched = match_raw(f_src, f_tgt)
    else:
        d_src = source.point_distances(sparse_src, substage(progress, 0.0, 0.3))
        d_tgt = target.point_distances(tgt_points, substage(progress, 0.3, 0.6))
        agd_s, agd_t = _orientation_scalar(source), _orientation_scalar(target)
        turn_src = turning_sense(source.mesh.vertices, source.mesh.faces, agd_s, sparse_src)
        turn_tgt = turning_sense(target.mesh.vertices, target.mesh.faces, agd_t, tgt_points)
        pair = MatchedPoints(source, target, sparse_src, tgt_points, d_src, d_tgt, turn_src, turn_tgt)
        with two_threads("sirf-match") as pool:
            # independent steps, two at a time (numpy and scipy release the GIL in them)
            key_src, key_tgt = (
                _feature_key(descriptor, points, dictionary, ring_params, sirf_options, handedness_weight)
                for points in (sparse_src, tgt_points)
            )
            sym_tgt = pool.submit(
                _shape_symmetry, target, key_tgt, f_tgt, n_hand, d_tgt, turn_tgt, spectral_params, seed
            )
            sym_src = (
                pool.submit(_shape_symmetry, source, key_src, f_src, n_hand, d_src, turn_src, spectral_params, seed)
                if with_sides
                else None
            )
            spectral = (
                None
                if method == "raw"
                else pool.submit(
                    match_spectral,
                    f_src,
                    f_tgt,
                    d_src,
                    d_tgt,
                    spectral_params,
                    turn_src,
                    turn_tgt,
                    seed=seed,
                    progress=substage(progress, 0.6, 0.9),
                )
            )
            reference = None
            if with_sides:
                reference = raw_with_sides(
                    source,
                    target,
                    f_src,
                    f_tgt,
                    sym_src.result(),
                    sym_tgt.result(),
                    sparse_src,
                    tgt_points,
                    side_params,
                )
            if method == "raw":
                candidates = raw_candidates(pair, reference, sym_tgt.result())
                matched, quality = candidates.majority, raw_sides_quality(candidates)
            else:
                result = spectral.result()
                matched, confidence = result.target, result.confidence
                matched = mirror_test(
                    pair,
                    matched,
                    sym_tgt.result(),
                    seed=seed,
                    progress=substage(progress, 0.9, 1.0),
                    reference=reference,
                )
    if candidates is not None and candidates.in_doubt:
        report(progress, "refining", 0.0)
        oriented = _oriented_seed(pair, f_src, f_tgt, sym_tgt.result(), reference, options, progress)
        kept, shares = agreeing_side(candidates, oriented, pair.target_dist)
        matched = candidates.maps()[kept]
        quality["raw_sides"].update(reference_agreement=shares, kept=kept)
    timings["matching"] = time.perf_counter() - clock
    report(progress, "matching", 1.0)
    sparse_tgt = tgt_points[matched]
    out_src, out_tgt = sparse_src, sparse_tgt
    if method == "refined":
        clock = time.perf_counter()
        dense, quality, matched = oriented_refinement(
            pair,
            matched,
            confidence,
            sym_tgt.result(),
            refine_params,
            progress,
            options.smooth,
            options.mirrored_parts,
        )
        sparse_tgt = tgt_points[matched]
        out_src = source_vertices if explicit else np.arange(source.mesh.n_vertices, dtype=np.int64)
        out_tgt = dense[out_src]
        timings["refining"] = time.perf_counter() - clock
    return MatchResult(
        np.asarray(out_src, dtype=np.int64),
        np.asarray(out_tgt, dtype=np.int64),
        descriptor,
        method,
        timings,
        sparse_src,
        sparse_tgt,
        confidence,
        quality,
    )


def raw_candidates(pair: MatchedPoints, raw: np.ndarray, sym: np.ndarray) -> SideCandidates:
    """:func:`~.raw_sides.synchronised_candidates` of the raw matches ``raw`` (rows of
    ``pair.target_points``) under the target's mirror symmetry ``sym``."""
    return synchronised_candidates(raw, sym, pair.source_dist, pair.target_dist, pair.source_turn, pair.target_turn)


def raw_sides_quality(candidates: SideCandidates) -> dict:
    """``MatchResult.quality`` of a raw match with side functions: ``{"raw_sides": {...}}`` with
    ``kept_share`` (points whose raw match the one-sided map keeps), ``consistency`` (mean
    orientation consistency of the majority and of the minority map), ``in_doubt`` (bool) and
    ``kept`` (the name of the map returned, :meth:`~.raw_sides.SideCandidates.maps`); when in doubt
    also ``reference_agreement`` (each map's share of points agreeing with the oriented
    refinement's seed)."""
    return {
        "raw_sides": {
            "kept_share": candidates.kept_share,
            "consistency": candidates.consistency,
            "in_doubt": candidates.in_doubt,
            "kept": "one-sided",
        }
    }


def _oriented_seed(
    pair: MatchedPoints,
    f_src: np.ndarray,
    f_tgt: np.ndarray,
    sym: np.ndarray,
    reference: np.ndarray,
    options: MatchOptions,
    progress: Optional[ProgressCallback],
) -> np.ndarray:
    """(n,) int64 rows of ``pair.target_points``: the seed :func:`oriented_refinement` keeps, as the
    refined method computes it (spectral matching, :func:`mirror_test` against ``reference``,
    then the dense orientation decision)."""
    result = match_spectral(
        f_src,
        f_tgt,
        pair.source_dist,
        pair.target_dist,
        options.spectral,
        pair.source_turn,
        pair.target_turn,
        seed=options.seed,
        progress=substage(progress, 0.0, 0.3),
    )
    matched = mirror_test(pair, result.target, sym, seed=options.seed, reference=reference)
    _, _, kept = oriented_refinement(
        pair, matched, result.confidence, sym, options.refine, substage(progress, 0.3, 1.0)
    )
    return kept


def _handedness_columns(descriptor: str, handedness_weight: float) -> int:
    return N_FIELDS if descriptor == "sirf" and handedness_weight > 0 else 0


def raw_with_sides(
    source: MatchShape,
    target: MatchShape,
    f_src: np.ndarray,
    f_tgt: np.ndarray,
    sym_src: np.ndarray,
    sym_tgt: np.ndarray,
    sparse_src: np.ndarray,
    tgt_points: np.ndarray,
    side_params: SideParams,
) -> np.ndarray:
    """(n_source_points,) int64 rows of ``tgt_points``: raw matches with side functions.

    Each shape's mirror symmetry on its own points (``sym_src``, ``sym_tgt``:
    :func:`~.symmetry.self_symmetry`) gives it ``side_params.n_functions`` odd functions
    (:func:`~.symmetry.odd_functions`), which :func:`~.symmetry.match_raw_with_sides` aligns
    and appends to the features.
    """
    sides = []
    for shape, mirror, points in ((source, sym_src, sparse_src), (target, sym_tgt, tgt_points)):
        evals, evecs = shape.eigenpairs(REFINE_EIGENPAIRS)
        side = odd_functions(
            evals,
            evecs,
            shape.vertex_areas,
            points,
            mirror,
            side_params.n_functions,
            side_params.n_basis,
            side_params.smoothness,
        )
        sides.append(side[points])
    return match_raw_with_sides(f_src, f_tgt, sides[0], sides[1], side_params)[0]


def mirror_test(
    pair: MatchedPoints,
    matched: np.ndarray,
    sym: np.ndarray,
    *,
    seed: int = 0,
    progress: Optional[ProgressCallback] = None,
    reference: Optional[np.ndarray] = None,
    synchronise: bool = True,
) -> np.ndarray:
    """``matched`` or its image under the target's intrinsic mirror symmetry ``sym``, whichever is better.

    Spectral matching can settle on the mirror image of the right answer for a whole shape
    (measured: victoria12 -> victoria7, with SI-RF and SI-HKS alike), and no local cue
    decides it reliably. It can also settle on the right side for some parts and the mirror
    for others (measured: michael3 -> michael5, victoria1 -> victoria21). ``sym`` is the
    target's own left/right symmetry on its points (:func:`~.symmetry.self_symmetry`). With
    ``synchronise``, each point first chooses between its match and the match's mirror image so that
    all points agree on the side (:func:`~.symmetry.synchronise_sides`); the map so made and
    its mirror image are the two candidates (otherwise: ``matched`` and ``sym o matched``). Of the two:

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
    pair : MatchedPoints
        The points, their distances and turning senses.
    matched : (n_source_points,) int64 rows of ``pair.target_points``
    sym : (n_target_points,) int64 rows of ``pair.target_points``
    seed : int
        Seeds the vertex subsets of the quick dense maps.
    reference : (n_source_points,) int64 rows of ``pair.target_points``, optional
    synchronise : bool
        Synchronise the sides first (:func:`~.symmetry.synchronise_sides`).

    Returns
    -------
    (n_source_points,) int64 rows of ``pair.target_points``
    """
    source, target, d_src, d_tgt = pair.source, pair.target, pair.source_dist, pair.target_dist
    turn_src, turn_tgt, sparse_src, tgt_points = (
        pair.source_turn,
        pair.target_turn,
        pair.source_points,
        pair.target_points,
    )
    if matched.size < 30:
        return matched
    report(progress, "matching", 0.0)
    flipped = sym[matched]
    if np.mean(flipped != matched) < FLIP_TEST_MIN_CHANGE:
        return matched
    if synchronise:
        keep = synchronise_sides(matched, flipped, d_src, d_tgt)
        matched, flipped = np.where(keep, matched, flipped), np.where(keep, flipped, matched)
    if reference is not None:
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
        dense = refine_dense(
            basis_s[sub_s],
            basis_t[sub_t],
            local_src[seeds],
            local_tgt[candidate][seeds],
            FLIP_TEST_REFINE,
            source_mass=mass_s[sub_s],
        )
        coverage.append(map_coverage(dense, sub_t.size))
    report(progress, "matching", 1.0)
    return flipped if coverage[1] > coverage[0] else matched


def checked_refinement(
    source: MatchShape,
    target: MatchShape,
    sparse_src: np.ndarray,
    tgt_points: np.ndarray,
    matched: np.ndarray,
    confidence: Optional[np.ndarray],
    d_src: np.ndarray,
    d_tgt: np.ndarray,
    turn_src: np.ndarray,
    turn_tgt: np.ndarray,
    refine_params: RefineParams = MatchOptions().refine,
    progress: Optional[ProgressCallback] = None,
    measure: Optional[MapMeasure] = None,
    candidates_out: Optional[dict] = None,
) -> tuple[np.ndarray, dict]:
    """The dense map of ``method="refined"``: refined from the sparse matches, kept unless a
    ground-truth-free measure says it is grossly wrong where its seed is not.

    Candidates: ``"seed"``, the sparse matches themselves extended to every source vertex
    (each vertex takes the match of its nearest matched point along the edges,
    :func:`~.correspondence.nearest_points`), and the refined maps of
    :func:`refined_candidates`. Each is scored by the share of point pairs whose distance it
    changes grossly (:func:`~.correspondence.gross_distortion`, by more than
    :data:`GROSS_THRESHOLD` of the sparse points' largest distance; ties broken at
    :data:`FINE_THRESHOLD`) among :data:`QUALITY_POINTS` random source vertices (seeded;
    edge-graph distances among them and among each map's images): a map is judged where it is
    used, everywhere, so the seed's piecewise-constant extension is judged with its gaps. Plain
    ``"zoomout"`` (the refinement of the isometric case) is kept unless another refined map
    scores lower, and the seed only when it scores lower by more than :data:`SEED_MARGIN`
    (:func:`choose_map`).

    The mean distortion (:func:`~.correspondence.map_distortion`) is reported too, but not used:
    on TOSCA isometric pairs it ranks the seed (the spectral matching's own optimum at the sparse
    points, piecewise constant between them) below ZoomOut maps that are better everywhere by the
    ground truth (docs/nonisometric.md).

    Parameters
    ----------
    source, target : MatchShape
    sparse_src : (n,) int64 source vertex ids; tgt_points : (m,) int64 target vertex ids
    matched : (n,) int64 rows of ``tgt_points`` (the seed); confidence : (n,) float64 or None
    d_src, d_tgt : (n, n), (m, m) float64 geodesic distances among the points
    turn_src, turn_tgt : (n, n), (m, m) float64 turning senses (:func:`~.correspondence.turning_sense`)
    refine_params : RefineParams
    measure : MapMeasure, optional
        The measure of this pair (made here when not given; :func:`oriented_refinement` shares
        one between a seed and its mirror image, so the probe distances are computed once).
    candidates_out : dict, optional
        Filled with every candidate map, ``{name: (n_source_vertices,) int64}``.

    Returns
    -------
    dense : (n_source_vertices,) int64 target vertex of every source vertex
    quality : dict
        ``criterion`` (str), ``scores`` ({name: float}, lower is better), ``kept`` (name),
        ``fine_scores`` ({name: float}, the tie-breaking shares), ``mean_distortion``
        ({name: float}, for information).
    """
    report(progress, "refining", 0.0)
    sparse_tgt = tgt_points[matched]
    if measure is None:
        measure = MapMeasure(source, target, (float(d_src.max()), float(d_tgt.max())))

    def score(dense: np.ndarray) -> tuple[float, float]:
        return measure(dense)[:2]

    candidates = {"seed": seed_extension(source, sparse_src, sparse_tgt)}
    refined = refined_candidates(
        source,
        target,
        sparse_src,
        sparse_tgt,
        matched,
        confidence,
        d_src,
        turn_src,
        turn_tgt,
        refine_params,
        score,
        substage(progress, 0.0, 0.95),
    )
    candidates.update(refined)
    if candidates_out is not None:
        candidates_out.update(candidates)
    scores, fine, distortion = ({name: measure(dense)[i] for name, dense in candidates.items()} for i in range(3))
    kept = choose_map(scores, fine)
    report(progress, "refining", 1.0)
    quality = {
        "criterion": QUALITY_CRITERION,
        "scores": scores,
        "kept": kept,
        "fine_scores": fine,
        "mean_distortion": distortion,
    }
    return candidates[kept], quality


def seed_extension(source: MatchShape, sparse_src: np.ndarray, sparse_tgt: np.ndarray) -> np.ndarray:
    """(n_source_vertices,) int64 target vertex of every source vertex: the match
    ``sparse_tgt`` (n,) int64 of its nearest (along the edges) source point ``sparse_src``
    (n,) int64. The seed's own piecewise-constant dense map."""
    return np.asarray(sparse_tgt, dtype=np.int64)[nearest_points(source.edge_graph, sparse_src)]


def oriented_refinement(
    pair: MatchedPoints,
    matched: np.ndarray,
    confidence: Optional[np.ndarray],
    sym: np.ndarray,
    refine_params: RefineParams = MatchOptions().refine,
    progress: Optional[ProgressCallback] = None,
    smooth_params: Optional[SmoothParams] = None,
    part_params: Optional[PartFlipParams] = None,
) -> tuple[np.ndarray, dict, np.ndarray]:
    """The refined map of ``matched`` or of its mirror image, whichever keeps the orientation.

    Both shapes' outward normals fix an orientation, and a right map keeps it; its mirror image
    (left and right swapped) reverses it. Between shapes of different classes (gorilla ->
    human) neither the descriptors nor :func:`mirror_test` decide left from right reliably
    (docs/nonisometric.md, section 10). The seed's mirror image under the target's
    self-symmetry ``sym`` is a second candidate. When the seed's mean orientation consistency
    (:func:`~.correspondence.orientation_consistency` of its sparse matches) does not lead the
    mirror image's by :data:`ORIENTATION_MARGIN`, and the seed's refined map
    (:func:`checked_refinement`) distorts distances by :data:`NEAR_ISOMETRIC_DISTORTION` or more
    on average (shapes of different classes), the mirror image is refined too, and its dense
    map replaces the seed's only when its area-weighted mean orientation
    (:func:`mean_orientation`) is clearly positive and clearly higher
    (:func:`keeps_mirror_image`). Between near-isometric shapes the descriptors' side decision
    stands: there a refined map can read reversed without being mirrored (its limbs reflected
    in place; michael19 -> michael5, docs/nonisometric.md section 13). Between shapes that are
    not near-isometric, a kept refined map that reads below :data:`UNORIENTED_ORIENTATION` is
    replaced by the seed's own dense extension (section 14). With ``smooth_params``, a kept
    refined map then goes through :func:`checked_smoothing` (section 17) and, with
    ``part_params`` when the smoothing ran, :func:`checked_part_flips` (section 18); a kept seed
    between shapes that are not near-isometric is compared again with the finished candidates
    (:func:`finished_rival`, section 19).

    Parameters
    ----------
    pair : MatchedPoints
    matched : (n,) int64 rows of ``pair.target_points`` (the seed); confidence : (n,) float64 or None
    sym : (m,) int64 rows of ``pair.target_points``: the target's mirror symmetry on its points
    refine_params : RefineParams
    smooth_params : SmoothParams, optional
    part_params : PartFlipParams, optional

    Returns
    -------
    dense : (n_source_vertices,) int64
    quality : dict
        :func:`checked_refinement`'s, with ``"orientation"``: ``seed_consistency`` and
        ``mirror_consistency`` (of the seed and of its mirror image), ``orientation`` of the
        kept refined map (before the fallback to :func:`seed_extension`), ``seed_distortion``
        (mean distortion of the seed's refined map), ``near_isometric`` (bool: below
        :data:`NEAR_ISOMETRIC_DISTORTION`), ``unoriented`` (bool: the refined map read below
        :data:`UNORIENTED_ORIENTATION` and the seed's dense extension was kept; ``kept`` then
        says ``"seed"``) and, when the mirror image was refined too, ``other_orientation`` (of
        the map not kept) and ``mirrored`` (bool: the mirror image's map was kept); with
        ``smooth_params``, ``"smoothing"`` (:func:`checked_smoothing`); when
        :func:`checked_part_flips` ran, ``"mirrored_parts"``; when the seed was kept between
        shapes that are not near-isometric (with ``part_params``), ``"seed_rivals"``
        (:func:`finished_rival`; ``kept`` then names the candidate that replaced the seed, if one did).
    matched : (n,) int64 the seed of the kept map
    """
    flipped = np.asarray(sym, dtype=np.int64)[matched]
    consistency, flipped_consistency = (
        float(np.mean(orientation_consistency(pair.source_turn, pair.target_turn, seed, pair.source_dist)))
        for seed in (matched, flipped)
    )
    doubt = (
        consistency - flipped_consistency < ORIENTATION_MARGIN and np.mean(flipped != matched) >= FLIP_TEST_MIN_CHANGE
    )
    scales = (float(pair.source_dist.max()), float(pair.target_dist.max()))
    measure = MapMeasure(pair.source, pair.target, scales)

    def refine(seed: np.ndarray, part: Optional[ProgressCallback]) -> tuple[np.ndarray, dict, np.ndarray, float, dict]:
        candidates: dict[str, np.ndarray] = {}
        dense, quality = checked_refinement(
            pair.source,
            pair.target,
            pair.source_points,
            pair.target_points,
            seed,
            confidence,
            pair.source_dist,
            pair.target_dist,
            pair.source_turn,
            pair.target_turn,
            refine_params,
            part,
            measure,
            candidates,
        )
        return dense, quality, seed, mean_orientation(pair.source, pair.target, dense), candidates

    span = 1.0 if smooth_params is None else SMOOTHING_START
    refined = {"seed": refine(matched, substage(progress, 0.0, span * (0.5 if doubt else 1.0)))}
    seed_quality = refined["seed"][1]
    distortion = float(seed_quality["mean_distortion"][seed_quality["kept"]])
    near_isometric = distortion < NEAR_ISOMETRIC_DISTORTION
    if doubt and not near_isometric:
        refined["mirror"] = refine(flipped, substage(progress, 0.5 * span, span))
    mirrored = "mirror" in refined and keeps_mirror_image(refined["seed"][3], refined["mirror"][3])
    kept = "mirror" if mirrored else "seed"
    dense, quality, seed, orientation, candidates = refined[kept]
    unoriented = not near_isometric and quality["kept"] != "seed" and orientation < UNORIENTED_ORIENTATION
    if unoriented:
        dense = seed_extension(pair.source, pair.source_points, pair.target_points[seed])
        quality["kept"] = "seed"
    quality["orientation"] = {
        "seed_consistency": consistency,
        "mirror_consistency": flipped_consistency,
        "orientation": orientation,
        "seed_distortion": distortion,
        "near_isometric": near_isometric,
        "unoriented": unoriented,
    }
    if "mirror" in refined:
        quality["orientation"].update(
            other_orientation=refined["mirror" if kept == "seed" else "seed"][3], mirrored=kept == "mirror"
        )
    if smooth_params is None:
        return dense, quality, seed
    # the target's self-symmetry on every vertex, for the part flips (which run only across classes)
    mirror = None
    if part_params is not None and not near_isometric:
        mirror = symmetry_map(pair.target.edge_graph, pair.target_points, sym)
    if quality["kept"] == "seed" and mirror is not None:
        rival, quality["seed_rivals"] = finished_rival(
            pair, dense, candidates, mirror, measure, smooth_params, part_params, substage(progress, span, 1.0)
        )
        if rival is not None:
            quality["kept"] = quality["seed_rivals"]["kept"]
            quality["smoothing"] = rival[1]
            if rival[2] is not None:
                quality["mirrored_parts"] = rival[2]
            return rival[0], quality, seed
    parts_start = 1.0 if part_params is None else PARTS_START
    dense, quality["smoothing"] = checked_smoothing(
        pair, dense, quality["kept"], near_isometric, measure, smooth_params, substage(progress, span, parts_start)
    )
    if mirror is not None and quality["smoothing"]["ran"]:
        dense, quality["mirrored_parts"] = checked_part_flips(
            pair, dense, mirror, measure, smooth_params, part_params, substage(progress, parts_start, 1.0)
        )
    return dense, quality, seed


#: :func:`oriented_refinement` with smoothing: the share of its progress before the smoothing
SMOOTHING_START = 0.9

#: ... and before :func:`checked_part_flips`
PARTS_START = 0.93


def checked_part_flips(
    pair: MatchedPoints,
    dense: np.ndarray,
    mirror: np.ndarray,
    measure: "MapMeasure",
    smooth_params: SmoothParams,
    params: PartFlipParams,
    progress: Optional[ProgressCallback] = None,
) -> tuple[np.ndarray, dict]:
    """A smoothed map with its mirrored parts flipped back (:func:`~.mirrored_parts.flip_mirrored_parts`).

    Run after :func:`checked_smoothing` ran (shapes that are not near-isometric, a refined map
    kept). ``mirror`` (n_target_vertices,) int64 is the target's self-symmetry on every vertex
    (:func:`~.mirrored_parts.symmetry_map`); each flipped map is smoothed again with
    ``smooth_params`` and judged by the refinement check's gross-distortion share
    (``measure``). Returns the map and the summary of :func:`~.mirrored_parts.flip_mirrored_parts`.
    """
    source = pair.source
    return flip_mirrored_parts(
        dense,
        mirror,
        source.edge_graph,
        lambda mapping: local_orientation(source, pair.target, mapping),
        smoothing_filter(source.laplacian()[0], source.vertex_areas, params.stiffness),
        lambda mapping, part: _smoothed(pair, mapping, smooth_params, part),
        lambda mapping: measure(mapping)[0],
        params,
        progress,
    )


def checked_smoothing(
    pair: MatchedPoints,
    dense: np.ndarray,
    kept: str,
    near_isometric: bool,
    measure: "MapMeasure",
    params: SmoothParams,
    progress: Optional[ProgressCallback] = None,
) -> tuple[np.ndarray, dict]:
    """A refined map after :func:`~.smoothing.smoothed_map`, unless that distorts it more.

    Only between shapes that are not near-isometric (``near_isometric``: the seed's refined map
    distorts distances by less than :data:`NEAR_ISOMETRIC_DISTORTION`, see
    :func:`oriented_refinement`): there ZoomOut misplaces patches of limbs, which the smoothing
    puts back; between near-isometric shapes the refined map is already right and the smoothing
    only moved it (TOSCA: mean error 0.0127 -> 0.0130 on 12 pairs, docs/nonisometric.md section
    17). The smoothed map replaces ``dense`` unless its gross-distortion share (``measure``, the
    criterion of :func:`checked_refinement`) is higher by more than :data:`SEED_MARGIN`. The
    seed's piecewise-constant extension (``kept == "seed"``: the refinement was judged worse
    than its seed) is left as it is: smoothing it would make it a refined map that nothing
    compared with the seed (on one dev pair it fell 0.02 below).

    Returns
    -------
    dense : (n_source_vertices,) int64
    summary : dict
        ``ran`` (bool), ``skipped`` (why it did not run: ``"near-isometric"`` or ``"seed kept"``)
        or, when it ran, ``score_before``, ``score_after`` (gross shares, lower is better) and
        ``kept`` (bool: the smoothed map was kept).
    """
    if near_isometric or kept == "seed":
        report(progress, "smoothing", 1.0)
        return dense, {"ran": False, "skipped": "near-isometric" if near_isometric else "seed kept"}
    smoothed = _smoothed(pair, dense, params, progress)
    before, after = measure(dense)[0], measure(smoothed)[0]
    keep = bool(after <= before + SEED_MARGIN)
    summary = {"ran": True, "score_before": before, "score_after": after, "kept": keep}
    return (smoothed if keep else dense), summary


def _smoothed(
    pair: MatchedPoints, dense: np.ndarray, params: SmoothParams, progress: Optional[ProgressCallback] = None
) -> np.ndarray:
    """:func:`~.smoothing.smoothed_map` of a dense map of ``pair``, with the shapes' cached bases."""
    source, target = pair.source, pair.target
    basis_s, mass_s = _eigenbasis(source, max(REFINE_EIGENPAIRS, params.k))
    basis_t, mass_t = _eigenbasis(target, max(REFINE_EIGENPAIRS, params.k))
    laplacians = (source.laplacian()[0], target.laplacian()[0])
    return smoothed_map(basis_s, basis_t, *laplacians, mass_s, mass_t, target.mesh.vertices, dense, params, progress)


#: A refined candidate, finished, replaces a seed the check kept only when its gross-distortion
#: share is lower by more than this (~1350 of the 44850 probe pairs). The smoothing alone lowers
#: the share of a map it does not make better by up to ~0.02 (gorilla_02 -> woman_05: 0.136 ->
#: 0.115, ground-truth mean error 0.154 -> 0.151; docs/nonisometric.md, section 19)
RIVAL_MARGIN = 0.03


def finished_rival(
    pair: MatchedPoints,
    seed_dense: np.ndarray,
    candidates: dict[str, np.ndarray],
    mirror: np.ndarray,
    measure: "MapMeasure",
    smooth_params: SmoothParams,
    part_params: PartFlipParams,
    progress: Optional[ProgressCallback] = None,
) -> tuple[Optional[tuple[np.ndarray, dict, dict]], dict]:
    """A refined candidate, smoothed and with its mirrored parts flipped back, that clearly beats
    the seed the check kept; None when none does.

    Between shapes that are not near-isometric a kept refined map is finished by
    :func:`checked_smoothing` and :func:`checked_part_flips`, but :func:`checked_refinement`
    compares the seed with the candidates before that. So when it (or the orientation fallback
    of :func:`oriented_refinement`) keeps the seed, every refined candidate is finished the same
    way and compared again. The best finished candidate by the gross-distortion share replaces
    the seed's dense extension ``seed_dense`` only when it keeps the orientation clearly
    (:func:`mean_orientation` at least :data:`MIRROR_MIN_ORIENTATION`) and scores lower than the
    seed by more than :data:`RIVAL_MARGIN` (docs/nonisometric.md, section 19). A smoothed
    candidate that keeps no orientation (below :data:`UNORIENTED_ORIENTATION`, the fallback's
    test) is not put through the part flips: it is scored as it is (gorilla_01 -> woman_07: 17 s
    of flips for candidates that stayed at 0.10-0.15).

    Returns
    -------
    rival : (dense (n_source_vertices,) int64, smoothing summary, part-flip summary or None) or None
    summary : dict
        ``seed_score``, ``scores`` and ``orientations`` of the finished candidates, ``kept`` (a
        candidate's name or ``"seed"``).
    """
    names = [name for name in candidates if name != "seed"]
    finished, scores, orientations = {}, {}, {}
    for k, name in enumerate(names):
        part = substage(progress, k / len(names), (k + 1) / len(names))
        smoothed = _smoothed(pair, candidates[name], smooth_params, substage(part, 0.0, 0.3))
        flipped, parts = smoothed, None
        orientations[name] = mean_orientation(pair.source, pair.target, smoothed)
        if orientations[name] >= UNORIENTED_ORIENTATION:
            flipped, parts = checked_part_flips(
                pair, smoothed, mirror, measure, smooth_params, part_params, substage(part, 0.3, 1.0)
            )
            orientations[name] = mean_orientation(pair.source, pair.target, flipped)
        smoothing = {
            "ran": True,
            "score_before": measure(candidates[name])[0],
            "score_after": measure(smoothed)[0],
            "kept": True,
        }
        finished[name] = (flipped, smoothing, parts)
        scores[name] = float(measure(flipped)[0])
    report(progress, "smoothing", 1.0)
    seed_score = float(measure(seed_dense)[0])
    eligible = [name for name in names if orientations[name] >= MIRROR_MIN_ORIENTATION]
    best = min(eligible, key=lambda name: (scores[name], name)) if eligible else None
    take = best is not None and scores[best] < seed_score - RIVAL_MARGIN
    summary = {
        "seed_score": seed_score,
        "scores": scores,
        "orientations": orientations,
        "kept": best if take else "seed",
    }
    return (finished[best] if take else None), summary


#: :func:`oriented_refinement` also refines the seed's mirror image unless the seed's mean
#: orientation consistency leads the mirror image's by this much. Measured (docs/nonisometric.md,
#: section 10): right seeds lead by 0.02-0.25, mirrored ones trail by 0.02-0.09; the sparse
#: measure is too weak to decide alone (victoria12 -> victoria7: +0.026), the dense maps'
#: orientation is not
ORIENTATION_MARGIN = 0.05


#: :func:`oriented_refinement` considers the mirror image only when the seed's refined map
#: distorts distances (:func:`~.correspondence.map_distortion`) by at least this much on average.
#: Measured (docs/nonisometric.md, section 13): TOSCA ground truth 0.08-0.10 and refined maps
#: 0.065-0.080 (0.133 for a map that kept its piecewise-constant seed); the dev gorilla ->
#: human pairs' 0.155-0.252
NEAR_ISOMETRIC_DISTORTION = 0.12

#: :func:`oriented_refinement`: between shapes that are not near-isometric, a refined map whose
#: mean orientation is below this keeps no orientation (mirrored and right parts mixed, or
#: folded), and the seed's own dense extension is kept instead. Measured on the 38 dev pairs
#: (docs/nonisometric.md, section 14): right maps read 0.23-0.45; gorilla_01 -> woman_07's
#: refined map, 0.34 within 0.15 from a 0.62 seed, reads 0.076
UNORIENTED_ORIENTATION = 0.15

#: :func:`keeps_mirror_image`: the mirror image's map must read at least this mean orientation.
#: Measured (docs/nonisometric.md, sections 10 and 13): the ground truth of TOSCA pairs reads
#: 0.61-0.69, the kept right maps of the dev pairs 0.23-0.43; maps that carry no orientation
#: (a locally reflected or piecewise-constant map, victoria10/12 -> victoria21) read -0.05-0.12
MIRROR_MIN_ORIENTATION = 0.25

#: :func:`keeps_mirror_image`: and at least this much more than the seed's map (the seven dev
#: pairs it repairs gain 0.07-0.70; victoria10 -> victoria21's two maps differ by 0.006)
MIRROR_MIN_GAIN = 0.05


def keeps_mirror_image(seed_orientation: float, mirror_orientation: float) -> bool:
    """Whether :func:`oriented_refinement` keeps the mirror image's map over the seed's.

    Only on clear evidence: the mirror image's mean orientation (:func:`mean_orientation`, in
    [-1, 1]) is at least :data:`MIRROR_MIN_ORIENTATION` and leads the seed's by
    :data:`MIRROR_MIN_GAIN`. Between two maps that both read near zero the orientation says
    nothing, and the descriptors' side decision (the seed) stands.
    """
    return mirror_orientation >= MIRROR_MIN_ORIENTATION and mirror_orientation - seed_orientation >= MIRROR_MIN_GAIN


def refined_candidates(
    source: MatchShape,
    target: MatchShape,
    sparse_src: np.ndarray,
    sparse_tgt: np.ndarray,
    matched: np.ndarray,
    confidence: Optional[np.ndarray],
    d_src: np.ndarray,
    turn_src: np.ndarray,
    turn_tgt: np.ndarray,
    refine_params: RefineParams,
    score: Callable[[np.ndarray], object],
    progress: Optional[ProgressCallback] = None,
) -> dict[str, np.ndarray]:
    """``{name: (n_source_vertices,) int64}``: the refined maps :func:`checked_refinement` chooses from.

    * ``"zoomout"``: ZoomOut (:func:`~.correspondence.refine_dense`) from the
      orientation-consistent matches (:func:`~.correspondence.consistent_matches`);
    * ``"zoomout-all"``: ZoomOut from all sparse matches. Across classes (gorilla -> human) the
      turning-sense test rejects many right matches, and a functional map fitted to the few left
      over misplaces limbs (measured on the TOSCA non-isometric dev pairs: docs/nonisometric.md);
    * ``"reoriented"``: only when the better of the two (by ``score``)
      mirrors more than :data:`REORIENT_SHARE` of the sparse points
      (:func:`~.correspondence.map_orientation`), ZoomOut again from the points where it keeps
      the orientation (which drops mirrored parts).

    ``score(dense)`` is the check's measure (any ordered value, lower is better).
    """
    basis_s, mass_s = _eigenbasis(source, max(REFINE_EIGENPAIRS, refine_params.k_final))
    basis_t, _ = _eigenbasis(target, max(REFINE_EIGENPAIRS, refine_params.k_final))
    seeds = consistent_matches(matched, d_src, confidence, turn_src, turn_tgt)
    out = {
        "zoomout": refine_dense(
            basis_s,
            basis_t,
            sparse_src[seeds],
            sparse_tgt[seeds],
            refine_params,
            source_mass=mass_s,
            progress=substage(progress, 0.0, 0.4),
        ),
        "zoomout-all": refine_dense(
            basis_s,
            basis_t,
            sparse_src,
            sparse_tgt,
            refine_params,
            source_mass=mass_s,
            progress=substage(progress, 0.4, 0.8),
        ),
    }
    best = min(out, key=lambda name: score(out[name]))
    orientation = map_orientation(
        source.mesh.vertices, source.mesh.faces, target.mesh.vertices, target.mesh.faces, out[best]
    )[sparse_src]
    keep = sparse_src[orientation > 0.5]
    if np.mean(orientation < 0) > REORIENT_SHARE and keep.size >= 3:
        out["reoriented"] = refine_dense(
            basis_s,
            basis_t,
            keep,
            out[best][keep],
            refine_params,
            source_mass=mass_s,
            progress=substage(progress, 0.8, 1.0),
        )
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


def _both_shapes(
    compute: Callable[[MatchShape, np.ndarray, Optional[ProgressCallback]], np.ndarray],
    first: tuple[MatchShape, np.ndarray],
    second: tuple[MatchShape, np.ndarray],
    progress: Optional[ProgressCallback],
) -> tuple[np.ndarray, np.ndarray]:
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

    with single_threaded_blas(), two_threads("sirf-shape") as pool:
        futures = [pool.submit(compute, *first, reporter(0)), pool.submit(compute, *second, reporter(1))]
        return futures[0].result(), futures[1].result()


@contextlib.contextmanager
def two_threads(prefix: str):
    """A two-thread pool that, when the block raises (an error, ``Cancelled``, Ctrl-C), does not
    wait for the other thread's running task: the exception reaches the caller at once (a
    ``with ThreadPoolExecutor`` would first wait for work whose result nobody wants)."""
    pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix=prefix)
    try:
        yield pool
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def _features(
    source: MatchShape,
    target: MatchShape,
    src_points: np.ndarray,
    tgt_points: np.ndarray,
    descriptor: str,
    dictionary: Optional[Dictionary],
    ring_params: Optional[RingParams],
    progress: Optional[ProgressCallback],
    sirf_options: Optional[SirfOptions] = None,
    handedness_weight: float = HANDEDNESS_WEIGHT,
) -> tuple[np.ndarray, np.ndarray]:
    if descriptor == "sihks":
        f_src = sihks_features(source, src_points, substage(progress, 0.0, 0.5))
        f_tgt = sihks_features(target, tgt_points, substage(progress, 0.5, 1.0))
        f_src, f_tgt = _standardise(f_src, f_tgt)
    else:

        def one(analysis: MatchShape, points: np.ndarray, callback: Optional[ProgressCallback]) -> np.ndarray:
            return sirf_features_at(
                analysis, points, dictionary, ring_params, callback, sirf_options, handedness_weight
            )

        f_src, f_tgt = _both_shapes(one, (source, src_points), (target, tgt_points), progress)
    report(progress, "descriptors", 1.0)
    return _fill_nan_rows(f_src), _fill_nan_rows(f_tgt)
