"""A per-shape disk cache for matching: one template matched against N shapes pays for it once.

Everything :func:`~sirf_viewer.engine.matching.pipeline.match_shapes` computes for one shape
alone is stored in one ``.npz`` file per shape and settings, in the format of ``sirf batch``'s
cache (:mod:`sirf_viewer.engine.retrieval.batch`): named ``<mesh content hash>-match-<key>.npz``,
written under a temporary name and renamed (atomic: a reader never sees half a file, and two
writers of one entry leave one whole file), read with ``allow_pickle=False`` (plain arrays only,
nothing is unpickled). The key (:meth:`CacheSettings.key`) holds every input the arrays depend
on: the mesh content (its hash names the file), the facade's seed, the FPS count and seed, the
dictionary's content, the ring, SI-RF, handedness and spectral settings, and the versions of
the pipeline, the coding and this format.

An entry holds the geodesic diameter, the 100 Laplace-Beltrami eigenpairs, the per-vertex
descriptors and handedness fields, the FPS points and, when the match computed them, the SI-RF
features at those points, their graph distances and the shape's self-symmetry. Loading puts them
into the :class:`~.shape.ShapeAnalysis` caches, so the pipeline skips those stages; the map is
the same as without the cache (the arrays are the same bits). An entry that cannot be read or
does not fit (corrupted, truncated, another key) is a miss: the shape is recomputed and the
entry rewritten.

A shape matched on a decimated copy (more than ``MatchOptions.max_vertices`` vertices) also
stores the copy itself, ``<mesh content hash>-proxy-<n>-v<PROXY_FORMAT>.npz`` (its cleaned
arrays, the full-mesh vertex of each copy vertex and the copy vertex nearest to each mesh
vertex, checked against the mesh on reading), so a cached big shape is not decimated again; the
copy's own work goes in a ``-match-`` entry named by the copy's content hash.

The CLI uses it as ``sirf match --cache DIR``; the app can call :func:`match_shapes_cached`
(or :meth:`DiskShapeCache.load` / :meth:`DiskShapeCache.save` around its own calls).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from sirf_viewer.engine.api.shape import ShapeAnalysis
from sirf_viewer.engine.coding.sisc import Dictionary
from sirf_viewer.engine.data.npz_file import write_npz_atomic
from sirf_viewer.engine.geometry.mesh import Mesh
from sirf_viewer.engine.geometry.proxy import Proxy
from sirf_viewer.engine.matching.pipeline import (
    MatchOptions,
    MatchResult,
    match_shapes,
    matched_on_copy,
    matching_shapes,
)
from sirf_viewer.engine.progress import ProgressCallback

#: Bump when the layout or meaning of an entry changes.
CACHE_VERSION = 1
#: Bump when the decimated copies' entries or the decimation change.
PROXY_FORMAT = 1
N_EIGENPAIRS = 100  # what the descriptors use (the refinement and the side functions use the first 60)


def dictionary_hash(dictionary: Optional[Dictionary]) -> str:
    """SHA-256 prefix (16 hex) of a SISC dictionary's content ("none" for None)."""
    if dictionary is None:
        return "none"
    digest = hashlib.sha256()
    for name in ("atoms", "mean", "scale"):
        digest.update(np.ascontiguousarray(getattr(dictionary, name), dtype="<f8").tobytes())
    digest.update(repr((float(dictionary.lam), float(dictionary.rho), int(dictionary.n_samples))).encode())
    return digest.hexdigest()[:16]


@dataclass(frozen=True)
class CacheSettings:
    """What a shape's cached arrays depend on besides the mesh (see :func:`settings_for`).

    Attributes
    ----------
    n_points : int
        FPS points of the shape.
    fps_seed : int
        Seed of the FPS (the match's ``seed``).
    shape_seed : int
        The facade's seed (SDF rays, AGD sources, Lanczos start).
    dictionary : str
        :func:`dictionary_hash` of the dictionary.
    matching : tuple of (str, str)
        ``repr`` of the ring parameters, SI-RF options, handedness weight and spectral
        parameters the features and the self-symmetry were computed with.
    """

    n_points: int
    fps_seed: int
    shape_seed: int
    dictionary: str
    matching: tuple = field(default_factory=tuple)

    def key(self) -> str:
        """16 hex characters identifying the settings and every version they depend on."""
        from sirf_viewer.engine.coding.sisc import CODING_VERSION
        from sirf_viewer.engine.matching.pipeline import PIPELINE_VERSION

        fields = {
            "cache": CACHE_VERSION,
            "pipeline": PIPELINE_VERSION,
            "coding": CODING_VERSION,
            "n_points": self.n_points,
            "fps_seed": self.fps_seed,
            "shape_seed": self.shape_seed,
            "dictionary": self.dictionary,
            "matching": [list(x) for x in self.matching],
        }
        return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:16]


def settings_for(
    analysis: ShapeAnalysis,
    n_points: int,
    dictionary: Optional[Dictionary] = None,
    options: MatchOptions = MatchOptions(),
) -> CacheSettings:
    """The :class:`CacheSettings` of one shape of ``match_shapes(..., options)``: the seed, ring
    parameters, SI-RF options, handedness weight and spectral parameters of ``options``."""
    matching = (
        ("rings", repr(options.rings)),
        ("sirf", repr(options.sirf)),
        ("handedness", repr(float(options.handedness_weight))),
        ("spectral", repr(options.spectral)),
    )
    return CacheSettings(int(n_points), int(options.seed), int(analysis.seed), dictionary_hash(dictionary), matching)


class DiskShapeCache:
    """One folder of per-shape matching entries (created on first use).

    Attributes
    ----------
    folder : Path
    last_status : dict[str, str]
        Per entry file name, what the last :meth:`load` found: ``"hit"``, ``"miss"`` or
        ``"corrupt"`` (unreadable or not fitting; recomputed and rewritten by :meth:`save`).
    """

    def __init__(self, folder: str | os.PathLike) -> None:
        self.folder = Path(folder)
        self.last_status: dict[str, str] = {}
        self._loaded: dict[str, frozenset] = {}

    def path(self, analysis: ShapeAnalysis, settings: CacheSettings) -> Path:
        """The entry's file: ``<content hash>-match-<settings key>.npz``."""
        return self.folder / f"{analysis.mesh.content_hash}-match-{settings.key()}.npz"

    # ------------------------------------------------------------------ reading

    def load(self, analysis: ShapeAnalysis, settings: CacheSettings, dictionary: Optional[Dictionary] = None) -> bool:
        """Fill ``analysis``'s caches from the entry; False (and nothing filled) on a miss.

        ``dictionary`` is the object the match will use (the feature memo is keyed by it).
        """
        path = self.path(analysis, settings)
        if not path.is_file():
            self.last_status[path.name] = "miss"
            return False
        try:
            arrays = _read_entry(path, analysis, settings)
        except Exception:  # noqa: BLE001 - any unreadable or misfitting file is a miss
            self.last_status[path.name] = "corrupt"
            return False
        _restore(analysis, arrays, settings, dictionary)
        self.last_status[path.name] = "hit"
        self._loaded[path.name] = frozenset(arrays)
        return True

    # ------------------------------------------------------------------ decimated copies

    def proxy_path(self, analysis: ShapeAnalysis, n_vertices: int) -> Path:
        """The file of ``analysis``'s copy decimated to ``n_vertices``: ``<hash>-proxy-<n>-v<format>.npz``."""
        return self.folder / f"{analysis.mesh.content_hash}-proxy-{int(n_vertices)}-v{PROXY_FORMAT}.npz"

    def load_proxy(self, analysis: ShapeAnalysis, n_vertices: int) -> bool:
        """Put the stored decimated copy into ``analysis`` (``ShapeAnalysis.proxy``); False on a
        miss or an entry that does not fit (then the copy is made again and rewritten)."""
        path = self.proxy_path(analysis, n_vertices)
        if not path.is_file():
            self.last_status[path.name] = "miss"
            return False
        try:
            copy = _read_proxy(path, analysis)
        except Exception:  # noqa: BLE001 - any unreadable or misfitting file is a miss
            self.last_status[path.name] = "corrupt"
            return False
        analysis.restore(("proxy", int(n_vertices)), (ShapeAnalysis(copy.mesh, seed=analysis.seed), copy))
        self.last_status[path.name] = "hit"
        return True

    def save_proxy(self, analysis: ShapeAnalysis, n_vertices: int) -> Optional[Path]:
        """Write ``analysis``'s decimated copy (atomically) unless it is not made or already stored."""
        path = self.proxy_path(analysis, n_vertices)
        held = analysis.cached_value(("proxy", int(n_vertices)))
        if held is None or (path.is_file() and self.last_status.get(path.name) == "hit"):
            return None
        copy = held[1]
        self.folder.mkdir(parents=True, exist_ok=True)
        write_npz_atomic(
            path,
            {
                "mesh": np.array(analysis.mesh.content_hash),
                "vertices": copy.mesh.vertices,
                "faces": copy.mesh.faces,
                "original_ids": copy.mesh.original_ids,
                "n_original": np.array(copy.mesh.n_original),
                "repairs": np.array(list(copy.mesh.repairs), dtype=str),
                "full_ids": copy.full_ids,
                "nearest": copy.nearest,
            },
        )
        return path

    # ------------------------------------------------------------------ writing

    def save(
        self,
        analysis: ShapeAnalysis,
        settings: CacheSettings,
        dictionary: Optional[Dictionary] = None,
        overwrite: bool = False,
    ) -> Optional[Path]:
        """Write what ``analysis`` holds for ``settings`` (atomically); the path, or None when
        the per-shape arrays are not all computed yet or the entry loaded last already holds
        every array there is (unless ``overwrite``)."""
        path = self.path(analysis, settings)
        arrays = _collect(analysis, settings, dictionary)
        if arrays is None:
            return None
        loaded = self._loaded.get(path.name)
        if not overwrite and path.is_file() and loaded is not None and loaded >= set(arrays):
            return None
        self.folder.mkdir(parents=True, exist_ok=True)
        write_npz_atomic(path, arrays)
        return path


def match_shapes_cached(
    source: ShapeAnalysis,
    target: ShapeAnalysis,
    cache: Optional[DiskShapeCache],
    options: MatchOptions = MatchOptions(),
    *,
    dictionary: Optional[Dictionary] = None,
    source_vertices: Optional[np.ndarray] = None,
    progress: Optional[ProgressCallback] = None,
) -> MatchResult:
    """:func:`~sirf_viewer.engine.matching.pipeline.match_shapes` with each shape's work read from
    and written to ``cache`` (None: no cache). Same arguments and the same result.

    The source is cached only when its points are the FPS samples (no ``source_vertices``, or
    ``method="refined"``); its per-mesh arrays are always reused when cached.
    """

    def run() -> MatchResult:
        return match_shapes(
            source, target, options, dictionary=dictionary, source_vertices=source_vertices, progress=progress
        )

    if cache is None:
        return run()
    n_samples, n_target = options.sample_counts()
    # a big shape is matched on its decimated copy (``options.max_vertices``): the copy is cached, and its work
    big = [shape for shape in {id(s): s for s in (source, target)}.values() if matched_on_copy(shape, options)]
    for shape in big:
        cache.load_proxy(shape, options.proxy_vertices)
    clock = time.perf_counter()
    (coarse_src, _), (coarse_tgt, _) = (
        matching_shapes(source, target, options) if big else ((source, None), (target, None))
    )
    proxy_seconds = time.perf_counter() - clock
    for shape in big:
        cache.save_proxy(shape, options.proxy_vertices)
    roles = [(coarse_tgt, settings_for(coarse_tgt, min(n_target, coarse_tgt.mesh.n_vertices), dictionary, options))]
    if source is not target:
        roles.insert(
            0, (coarse_src, settings_for(coarse_src, min(n_samples, coarse_src.mesh.n_vertices), dictionary, options))
        )
    for analysis, settings in roles:
        cache.load(analysis, settings, dictionary)
    result = run()
    for analysis, settings in roles:
        cache.save(analysis, settings, dictionary)
    if "proxy" in result.timings:  # the copies were made (or read) above
        result.timings["proxy"] += proxy_seconds
    return result


# ---------------------------------------------------------------------- entries


def _read_proxy(path: Path, analysis: ShapeAnalysis) -> Proxy:
    """A stored decimated copy, checked against the full mesh (ValueError when it does not fit)."""
    with np.load(path, allow_pickle=False) as data:
        arrays = {name: data[name] for name in data.files}
    full = analysis.mesh
    if str(arrays["mesh"]) != full.content_hash:
        raise ValueError(f"{path}: written for another mesh")
    vertices, faces = np.asarray(arrays["vertices"], dtype=np.float64), np.asarray(arrays["faces"], dtype=np.int64)
    full_ids, nearest = np.asarray(arrays["full_ids"], dtype=np.int64), np.asarray(arrays["nearest"], dtype=np.int64)
    n = vertices.shape[0]
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3 or n == 0:
        raise ValueError(f"{path}: bad vertex or face arrays")
    if full_ids.shape != (n,) or nearest.shape != (full.n_vertices,):
        raise ValueError(f"{path}: vertex maps of the wrong size")
    if faces.min() < 0 or faces.max() >= n or full_ids.min() < 0 or full_ids.max() >= full.n_vertices:
        raise ValueError(f"{path}: ids out of range")
    if nearest.min() < 0 or nearest.max() >= n or not np.array_equal(full.vertices[full_ids], vertices):
        raise ValueError(f"{path}: the copy's vertices are not the mesh's")
    mesh = Mesh(
        vertices,
        faces,
        np.asarray(arrays["original_ids"], dtype=np.int64),
        int(arrays["n_original"]),
        f"{full.source} (proxy)",
        tuple(str(line) for line in arrays["repairs"]),
    )  # cleaned when it was made: rebuilt as it is (the same content hash)
    return Proxy(mesh, full_ids, nearest)


def _read_entry(path: Path, analysis: ShapeAnalysis, settings: CacheSettings) -> dict:
    """The entry's arrays, checked against the mesh and the settings (ValueError when they do not fit)."""
    with np.load(path, allow_pickle=False) as data:
        arrays = {name: data[name] for name in data.files}
    n = analysis.mesh.n_vertices
    if str(arrays["key"]) != settings.key() or str(arrays["mesh"]) != analysis.mesh.content_hash:
        raise ValueError(f"{path}: written for other settings")
    expected = {
        "evals": (N_EIGENPAIRS,),
        "evecs": (n, N_EIGENPAIRS),
        "descriptors": (n, 8),
        "points": (settings.n_points,),
    }
    for name, shape in expected.items():
        if arrays[name].shape != shape:
            raise ValueError(f"{path}: {name} has shape {arrays[name].shape}, expected {shape}")
    if arrays["handedness"].shape[0] != n or float(arrays["diameter"]) <= 0:
        raise ValueError(f"{path}: bad handedness or diameter")
    points = arrays["points"]
    if points.size and (points.min() < 0 or points.max() >= n):
        raise ValueError(f"{path}: point ids out of range")
    for name in ("features", "symmetry"):
        if name in arrays and arrays[name].shape[0] != settings.n_points:
            raise ValueError(f"{path}: {name} has {arrays[name].shape[0]} rows, expected {settings.n_points}")
    if "distances" in arrays and arrays["distances"].shape != (settings.n_points, settings.n_points):
        raise ValueError(f"{path}: distances have shape {arrays['distances'].shape}")
    for name, value in arrays.items():
        if value.dtype.kind == "f" and name != "features" and not np.isfinite(value).all():
            raise ValueError(f"{path}: {name} holds non-finite values")
    return arrays


def _keys(points: np.ndarray, settings: CacheSettings, dictionary: Optional[Dictionary]) -> dict:
    """The facade memo keys of the pipeline's per-shape results at ``points``."""
    from sirf_viewer.engine.matching import pipeline as pl

    weight = float(_setting(settings, "handedness"))  # the repr of a float
    feature_key = pl._feature_key("sirf", points, dictionary, None, None, weight)
    spectral = MatchOptions().spectral
    n_hand = pl._handedness_columns("sirf", weight)
    return {
        "features": feature_key,
        "distances": (np.asarray(points, dtype=np.int64).tobytes(), "dijkstra"),
        "symmetry": feature_key + (int(n_hand), spectral, pl.SYMMETRY_EXCLUDE_RADIUS, int(settings.fps_seed)),
    }


def _setting(settings: CacheSettings, name: str) -> str:
    """The recorded ``repr`` of one matching setting (``"rings"``, ``"sirf"``, ``"handedness"``, ``"spectral"``)."""
    return dict(settings.matching)[name]


def _default_options(settings: CacheSettings) -> bool:
    """True when the features were made with the pipeline's default ring params and SI-RF options
    (the only ones whose memo keys :func:`_keys` rebuilds)."""
    from sirf_viewer.engine.coding.sirf import RECOMMENDED
    from sirf_viewer.engine.rings import RingParams

    return (
        _setting(settings, "rings") == repr(RingParams())
        and _setting(settings, "sirf") == repr(RECOMMENDED)
        and _setting(settings, "spectral") == repr(MatchOptions().spectral)
    )


def _collect(analysis: ShapeAnalysis, settings: CacheSettings, dictionary: Optional[Dictionary]) -> Optional[dict]:
    """The arrays to store, or None when a per-mesh one is missing."""
    eig = analysis.cached_value("eig")
    points = analysis.cached_value(("fps", settings.n_points, settings.fps_seed))
    pieces = {
        "descriptors": analysis.cached_value("descriptors"),
        "handedness": analysis.cached_value("handedness"),
        "diameter": analysis.cached_value("diameter"),
    }
    if eig is None or eig[0].size < N_EIGENPAIRS or points is None or any(v is None for v in pieces.values()):
        return None
    arrays = {
        "key": np.array(settings.key()),
        "mesh": np.array(analysis.mesh.content_hash),
        "evals": np.asarray(eig[0][:N_EIGENPAIRS]),
        "evecs": np.asarray(eig[1][:, :N_EIGENPAIRS]),
        "descriptors": np.asarray(pieces["descriptors"]),
        "handedness": np.asarray(pieces["handedness"]),
        "diameter": np.array(float(pieces["diameter"])),
        "points": np.asarray(points, dtype=np.int64),
    }
    if _default_options(settings):
        for name, key in _keys(np.asarray(points, dtype=np.int64), settings, dictionary).items():
            value = analysis.memo_peek(
                {"features": "sirf", "distances": "point distances", "symmetry": "symmetry"}[name], key
            )
            if value is not None:
                arrays[name] = np.asarray(value)
    return arrays


def _restore(analysis: ShapeAnalysis, arrays: dict, settings: CacheSettings, dictionary: Optional[Dictionary]) -> None:
    """Put an entry's arrays into the facade's caches and memos."""
    points = np.asarray(arrays["points"], dtype=np.int64)
    analysis.restore("eig", (np.asarray(arrays["evals"]), np.asarray(arrays["evecs"])))
    analysis.restore("descriptors", np.asarray(arrays["descriptors"]))
    analysis.restore("handedness", np.asarray(arrays["handedness"]))
    analysis.restore("diameter", float(arrays["diameter"]))
    analysis.restore(("fps", settings.n_points, settings.fps_seed), points)
    if not _default_options(settings):
        return
    kinds = {"features": "sirf", "distances": "point distances", "symmetry": "symmetry"}
    for name, key in _keys(points, settings, dictionary).items():
        if name in arrays:
            value = np.array(arrays[name])
            analysis.memo(kinds[name], key, lambda value=value: value)
