"""A viewing session's engine calls, shared by the Qt viewer (in its worker threads) and ``sirf render``.

No Qt and no plotter here: plain functions over :class:`~.shape.ShapeAnalysis` that
package what a viewer needs (shading values, rings, matches, ground truth, errors). Each
takes the caller's ``progress(stage, fraction)`` callback where the step is long.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from sirf_viewer.engine.api.shape import ShapeAnalysis
from sirf_viewer.engine.coding.sisc import Dictionary
from sirf_viewer.engine.geometry.mesh import Mesh
from sirf_viewer.engine.matching.pipeline import (
    MatchOptions,
    MatchResult,
    feature_points,
    sihks_features,
    sirf_features_at,
)
from sirf_viewer.engine.progress import ProgressCallback, report, substage
from sirf_viewer.engine.rings.iso_rings import RingParams

MATCH_DESCRIPTORS = ("SI-RF", "SI-HKS")
MATCH_METHODS = ("raw", "spectral", "refined")


def descriptor_names() -> tuple[str, ...]:
    """``DESCRIPTOR_NAMES`` of engine/features/descriptors.py (the paper's 8-vector)."""
    from sirf_viewer.engine.features.descriptors import DESCRIPTOR_NAMES

    return tuple(DESCRIPTOR_NAMES)


@dataclass
class LoadedShape:
    """A loaded shape: its file and its one :class:`~.shape.ShapeAnalysis`.

    The compute thread and the ring thread share the analysis: its caches are filled under
    per-key locks, so the diameter, FPS points and descriptors are computed once.
    """

    path: str
    analysis: ShapeAnalysis

    @property
    def mesh(self) -> Mesh:
        return self.analysis.mesh


def load_shape(path: str | os.PathLike) -> LoadedShape:
    """Load ``path`` into a :class:`~sirf_viewer.engine.api.shape.ShapeAnalysis`.

    Raises ``MeshError`` (a ValueError naming the file) on bad input.
    """
    path = os.fspath(path)
    return LoadedShape(path=path, analysis=ShapeAnalysis.from_file(path))


def demo_files() -> tuple[str, str, str]:
    """``(demo_a.off, demo_b.off, demo_map.txt)`` of the bundled demo pair (made if missing)."""
    from sirf_viewer.engine.data.demo import demo_paths

    return tuple(str(p) for p in demo_paths(generate_if_missing=True))  # type: ignore[return-value]


def shading_values(shape: LoadedShape, progress: Optional[ProgressCallback] = None) -> np.ndarray:
    """(n_vertices, 8) float64 per-vertex descriptors (SDF, SI-HKS 1-6, AGD) and the diameter warmed up."""
    values = np.asarray(shape.analysis.vertex_descriptors(progress=progress), dtype=np.float64)
    report(progress, "descriptors", 1.0)
    return values


def ring_params(n_rings: int, n_samples: int, radius_fraction: float) -> RingParams:
    """An engine ``RingParams`` (raises a ValueError naming the bad parameter)."""
    if n_rings < 1:
        raise ValueError(f"Nr must be at least 1, got {n_rings}")
    if n_samples < 3:
        raise ValueError(f"Ns must be at least 3, got {n_samples}")
    if not 0 < radius_fraction < 1:
        raise ValueError(f"ring radius must be a fraction of the diameter in (0, 1), got {radius_fraction}")
    return RingParams(n_rings=int(n_rings), n_samples=int(n_samples), radius_fraction=float(radius_fraction))


@dataclass
class RingResult:
    """What the GUI draws for a ring request."""

    centers: np.ndarray  # (n_points,) int64 cleaned vertex ids
    positions: np.ndarray  # (n_points, n_rings, n_samples, 3) float64
    ok: np.ndarray  # (n_points,) bool
    radii: np.ndarray  # (n_rings,) float64 mesh units
    diameter: float


def compute_ring_set(
    shape: LoadedShape, centers: np.ndarray, params: RingParams, progress: Optional[ProgressCallback] = None
) -> RingResult:
    """Rings at ``centers`` through the shape's analysis (run on the ring thread)."""
    analysis = shape.analysis
    rings = analysis.rings(np.asarray(centers, dtype=np.int64), params, progress=progress)
    return RingResult(
        np.asarray(rings.centers),
        np.asarray(rings.positions),
        np.asarray(rings.ok),
        np.asarray(rings.radii),
        float(analysis.diameter),
    )


def warm_up_rings(
    shape: LoadedShape, params: Optional[RingParams] = None, progress: Optional[ProgressCallback] = None
) -> None:
    """Compute the geodesic diameter and the ring search structures once, so the first click is fast."""
    analysis = shape.analysis
    report(progress, "diameter", 0.0)
    _ = analysis.diameter  # computed and cached by the facade
    analysis.rings(np.array([0]), params or RingParams())
    report(progress, "diameter", 1.0)


def feature_rings(
    shape: LoadedShape, n_points: int, params: RingParams, seed: int = 0, progress: Optional[ProgressCallback] = None
) -> RingResult:
    """FPS feature points of the shape and their rings."""
    centers = shape.analysis.feature_points(int(n_points), seed=seed)
    return compute_ring_set(shape, centers, params, progress)


# ------------------------------------------------------------- correspondence


@dataclass(frozen=True)
class MatchSettings:
    """The parameters a match result depends on (part of its cache key)."""

    descriptor: str = "SI-RF"
    method: str = "raw"
    n_samples: int = 1000
    seed: int = 0
    dictionary: str = ""  # path of the dictionary file, or "" for the shipped default / none

    def key(self) -> tuple:
        return (self.descriptor, self.method, self.n_samples, self.seed, self.dictionary)


def default_dictionary_path() -> Optional[str]:
    """The shipped ``sirf_viewer/assets/default_dictionary.npz`` when it is installed."""
    from sirf_viewer.engine.data.package_files import default_dictionary_path as shipped

    path = shipped()
    return str(path) if path is not None else None


def default_dictionary_tag() -> str:
    """``"default:<size>:<mtime>"`` of the shipped dictionary (a cache key part), or "" when there is none."""
    path = default_dictionary_path()
    if not path:
        return ""
    stat = os.stat(path)
    return f"default:{stat.st_size}:{int(stat.st_mtime)}"


def load_dictionary(path: str) -> Dictionary:
    """Read a dictionary file (:func:`~sirf_viewer.engine.coding.dictionary_file.load_dictionary`)."""
    from sirf_viewer.engine.coding.dictionary_file import load_dictionary as load

    return load(path)


_LOADED: dict[tuple, Dictionary] = {}


def _load_once(path: str) -> Dictionary:
    """:func:`load_dictionary`, one object per (path, size, mtime): the features a match computes are
    kept by the shapes' analyses under a key holding the dictionary, so a second call (the feature
    field of the match) must see the same object to reuse them."""
    stat = os.stat(path)
    key = (os.path.abspath(path), stat.st_size, stat.st_mtime_ns)
    if key not in _LOADED:
        _LOADED.clear()
        _LOADED[key] = load_dictionary(path)
    return _LOADED[key]


def resolve_dictionary(
    settings: MatchSettings, dictionary: Optional[Dictionary] = None, progress: Optional[ProgressCallback] = None
) -> Optional[Dictionary]:
    """The dictionary an SI-RF match uses: the given one, else ``settings.dictionary``, else the shipped default."""
    if dictionary is not None or settings.descriptor != "SI-RF":
        return dictionary
    tag = settings.dictionary
    path = tag if tag and not tag.startswith(("learned:", "default:")) else default_dictionary_path()
    if path:
        report(progress, "dictionary", 0.0)
        dictionary = _load_once(path)
        report(progress, "dictionary", 1.0)
    return dictionary


def feature_distance_field(
    a: LoadedShape,
    b: LoadedShape,
    settings: MatchSettings,
    source_vertex: int,
    dictionary: Optional[Dictionary] = None,
    memo: Optional[dict] = None,
    progress: Optional[ProgressCallback] = None,
) -> np.ndarray:
    """(n_vertices_b,) float64: feature distance from A's vertex ``source_vertex`` to B.

    Features are those of the match (``settings.descriptor``) at B's FPS candidates (the points
    ``match_shapes`` matches against); every vertex of B takes the value of its nearest candidate.
    ``memo`` (a dict the caller keeps per match) holds B's candidate features between clicks.
    """
    from scipy.spatial import cKDTree

    memo = {} if memo is None else memo
    dictionary = resolve_dictionary(settings, dictionary, progress)
    if "target" not in memo:
        candidates = feature_points(b.analysis, min(settings.n_samples, b.mesh.n_vertices), settings.seed)
        if settings.descriptor == "SI-HKS":
            feats = sihks_features(b.analysis, candidates, progress)
        else:
            feats = sirf_features_at(b.analysis, candidates, dictionary, progress=progress)
        feats = np.asarray(feats, dtype=np.float64)
        scale = np.nanstd(feats, axis=0)
        scale[~(scale > 0)] = 1.0
        _, nearest = cKDTree(b.mesh.vertices[candidates]).query(b.mesh.vertices)
        memo["target"] = (feats / scale, scale, nearest)
    feats, scale, nearest = memo["target"]
    point = np.array([int(source_vertex)])
    if settings.descriptor == "SI-HKS":
        query = sihks_features(a.analysis, point)
    else:
        query = sirf_features_at(a.analysis, point, dictionary)
    query = np.asarray(query, dtype=np.float64)[0] / scale
    distance = np.linalg.norm(feats - query, axis=1)
    return distance[nearest]


@dataclass
class FeatureField:
    """Match features of both shapes, kept so a click shades B by feature distance without engine work.

    Attributes
    ----------
    source_points : (n_a,) int64
        A's FPS points the match computed features at (cleaned ids).
    source_features : (n_a, D) float64
        Their features, divided by ``scale``.
    target_features : (n_c, D) float64
        Features of B's FPS candidates, divided by ``scale``.
    nearest : (n_vertices_b,) int64
        Index of the candidate nearest (Euclidean) to each vertex of B.
    """

    source_points: np.ndarray
    source_features: np.ndarray
    target_features: np.ndarray
    nearest: np.ndarray

    def distances_from(self, source_vertex: int, source_vertices: np.ndarray) -> np.ndarray:
        """(n_vertices_b,) float64 feature distance of B's vertices to the FPS point of A nearest to
        ``source_vertex`` (``source_vertices`` are A's (n, 3) positions)."""
        V = np.asarray(source_vertices, dtype=np.float64)
        d = np.einsum(
            "ij,ij->i", V[self.source_points] - V[int(source_vertex)], V[self.source_points] - V[int(source_vertex)]
        )
        query = self.source_features[int(np.argmin(d))]
        distance = np.sqrt(np.nansum((self.target_features - query) ** 2, axis=1))
        return distance[self.nearest]


def match_feature_field(
    a: LoadedShape,
    b: LoadedShape,
    settings: MatchSettings,
    dictionary: Optional[Dictionary] = None,
    progress: Optional[ProgressCallback] = None,
) -> FeatureField:
    """The :class:`FeatureField` of a match made with ``settings``.

    The features are those :func:`run_match` computed (same FPS points, seed, dictionary), which the
    shapes' analyses keep (``ShapeAnalysis.memo``), so right after a match this costs no coding.
    """
    from scipy.spatial import cKDTree

    dictionary = resolve_dictionary(settings, dictionary, progress)
    src = feature_points(a.analysis, min(settings.n_samples, a.mesh.n_vertices), settings.seed)
    tgt = feature_points(b.analysis, min(settings.n_samples, b.mesh.n_vertices), settings.seed)
    if settings.descriptor == "SI-HKS":
        f_src, f_tgt = sihks_features(a.analysis, src, progress), sihks_features(b.analysis, tgt, progress)
    else:
        f_src = sirf_features_at(a.analysis, src, dictionary, progress=progress)
        f_tgt = sirf_features_at(b.analysis, tgt, dictionary, progress=progress)
    f_src, f_tgt = np.asarray(f_src, dtype=np.float64), np.asarray(f_tgt, dtype=np.float64)
    scale = np.nanstd(np.vstack([f_src, f_tgt]), axis=0)
    scale[~(scale > 0)] = 1.0
    _, nearest = cKDTree(b.mesh.vertices[tgt]).query(b.mesh.vertices)
    return FeatureField(src, f_src / scale, f_tgt / scale, np.asarray(nearest, dtype=np.int64))


def run_match(
    a: LoadedShape,
    b: LoadedShape,
    settings: MatchSettings,
    dictionary: Optional[Dictionary] = None,
    progress: Optional[ProgressCallback] = None,
    shape_cache: Optional[str] = None,
) -> MatchResult:
    """:func:`~sirf_viewer.engine.matching.pipeline.match_shapes` on the two shapes.

    ``shape_cache``: a folder for the per-shape disk cache (:mod:`.shape_cache`): a shape matched
    before (any partner, same settings) skips its eigenpairs, descriptors and features. None: no cache.
    """
    from sirf_viewer.engine.api.shape_cache import DiskShapeCache, match_shapes_cached

    dictionary = resolve_dictionary(settings, dictionary, progress)
    options = MatchOptions(
        descriptor=settings.descriptor, method=settings.method, n_samples=settings.n_samples, seed=settings.seed
    )
    cache = DiskShapeCache(shape_cache) if shape_cache else None
    return match_shapes_cached(a.analysis, b.analysis, cache, options, dictionary=dictionary, progress=progress)


def run_learn(
    a: LoadedShape,
    b: LoadedShape,
    seed: int = 0,
    n_points: int = 300,
    ring_params: Optional[RingParams] = None,
    progress: Optional[ProgressCallback] = None,
    **learn_options: int | float,
) -> Dictionary:
    """Learn an SISC dictionary (engine ``sisc.learn_dictionary``) from ring descriptors of both shapes.

    ``n_points`` FPS points per shape (engine ``pipeline.feature_points``); points whose rings
    failed are left out. Stages reported: "descriptors" (ring descriptors), then the engine's
    "dictionary l=..." iterations. ``learn_options`` go to ``sisc.learn_dictionary`` (e.g.
    ``n_bases``, ``n_iter``: small values make a quick, rough dictionary).
    """
    from sirf_viewer.engine.coding.sisc import learn_dictionary

    params = ring_params or RingParams()
    parts = []
    for k, shape in enumerate((a, b)):
        span = substage(progress, 0.5 * k, 0.5 * (k + 1))
        points = feature_points(shape.analysis, min(n_points, shape.mesh.n_vertices), seed)
        rd = shape.analysis.ring_descriptors(points, params, progress=_as_stage(span, "descriptors"))
        parts.append(rd[np.isfinite(rd).all(axis=(1, 2, 3))])
    training = np.concatenate(parts)
    if training.shape[0] < 10:
        raise ValueError(f"only {training.shape[0]} usable training rings on the two shapes; try a smaller ring radius")
    report(progress, "descriptors", 1.0)
    return learn_dictionary(training, seed=seed, progress=progress, **learn_options)


def _as_stage(progress: Optional[ProgressCallback], stage: str) -> Optional[ProgressCallback]:
    """A callback reporting every sub-step under one stage name."""
    if progress is None:
        return None
    return lambda _stage, fraction: progress(stage, fraction)


# ---------------------------------------------------------------- ground truth


@dataclass
class GroundTruth:
    """Ground-truth pairs in cleaned ids, and where they came from."""

    source: np.ndarray  # (k,) int64 cleaned ids on A
    target: np.ndarray  # (k,) int64 cleaned ids on B
    label: str


def ground_truth_from_map(path: str, mesh_a: Mesh, mesh_b: Mesh) -> GroundTruth:
    """A map file: one ``a b`` pair of 0-based file vertex ids per line ('#' comments allowed)."""
    try:
        pairs = np.loadtxt(path, dtype=np.float64, comments="#", ndmin=2)
    except Exception as exc:
        raise ValueError(f"{path}: cannot read as a map file of 'source target' lines ({exc})") from exc
    if pairs.ndim != 2 or pairs.shape[1] < 2 or pairs.shape[0] == 0:
        raise ValueError(f"{path}: expected lines of two vertex ids 'source target'")
    pairs = pairs[:, :2]
    if (pairs != np.round(pairs)).any() or (pairs < 0).any():
        raise ValueError(f"{path}: vertex ids must be non-negative integers")
    src, tgt = pairs[:, 0].astype(np.int64), pairs[:, 1].astype(np.int64)
    if src.max() >= mesh_a.n_original or tgt.max() >= mesh_b.n_original:
        raise ValueError(
            f"{path}: a vertex id is out of range (A has {mesh_a.n_original}, B has {mesh_b.n_original} vertices)"
        )
    cs, ct = mesh_a.original_to_clean()[src], mesh_b.original_to_clean()[tgt]
    keep = (cs >= 0) & (ct >= 0)
    return GroundTruth(cs[keep], ct[keep], os.path.basename(path))


def ground_truth_from_vts(path_a: str, path_b: str, mesh_a: Mesh, mesh_b: Mesh) -> GroundTruth:
    """Two ``.vts`` files (TOSCA layout): line i of A's file corresponds to line i of B's."""
    from sirf_viewer.engine.data.datasets import load_vts, vts_pairs_to_clean

    src, tgt = vts_pairs_to_clean(load_vts(path_a), load_vts(path_b), mesh_a, mesh_b, f"{path_a} / {path_b}")
    return GroundTruth(src, tgt, f"{os.path.basename(path_a)} / {os.path.basename(path_b)}")


def find_ground_truth(
    path_a: str, path_b: str, mesh_a: Mesh, mesh_b: Mesh, demo: Optional[tuple[str, str, str]] = None
) -> Optional[GroundTruth]:
    """Ground truth found next to the files: the demo map, or ``corres/NAME.vts`` of a TOSCA folder."""
    if demo is not None and os.path.isfile(demo[2]):
        if os.path.abspath(path_a) == os.path.abspath(demo[0]) and os.path.abspath(path_b) == os.path.abspath(demo[1]):
            return ground_truth_from_map(demo[2], mesh_a, mesh_b)
    vts = [Path(p).parent / "corres" / (Path(p).stem + ".vts") for p in (path_a, path_b)]
    if all(v.is_file() for v in vts):
        return ground_truth_from_vts(str(vts[0]), str(vts[1]), mesh_a, mesh_b)
    return None


def match_errors(
    b: LoadedShape,
    gt: GroundTruth,
    source_vertices: np.ndarray,
    target_vertices: np.ndarray,
    mesh_a: Mesh,
    progress: Optional[ProgressCallback] = None,
) -> np.ndarray:
    """(n_matches,) float64 geodesic error of each match, fraction of B's geodesic diameter."""
    from sirf_viewer.engine.matching.evaluation import geodesic_errors
    from sirf_viewer.engine.data.datasets import ground_truth_map

    true = ground_truth_map(gt.source, gt.target, np.asarray(source_vertices), mesh_a.vertices)
    return geodesic_errors(b.analysis.solver, np.asarray(target_vertices), true, b.analysis.diameter, progress=progress)
