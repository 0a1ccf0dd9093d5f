"""``ShapeAnalysis``: the one cached facade over the engine for one mesh.

The GUI, the CLI, the viewer calls (:mod:`.viewer`) and the benchmarks all go through this
class, so every costly per-mesh quantity (geodesic solver, diameter, eigenpairs, per-vertex
descriptors, FPS points, rings, distances among points) is computed once and shared. Every
method is a call of a pure engine function; the facade only caches. It is what
:func:`~sirf_viewer.engine.matching.pipeline.match_shapes` asks of a shape
(:class:`~sirf_viewer.engine.matching.pipeline.MatchShape`).

Thread safety: each cached quantity is filled under its own lock, so one
instance can be shared by a compute thread and an interactive thread: a click
that needs only the diameter and rings does not wait for the descriptors being
computed elsewhere, and nothing is ever computed twice.
"""

from __future__ import annotations

import os
import threading
from collections import OrderedDict
from typing import Callable, Hashable, Optional, TypeVar

import numpy as np

from sirf_viewer.engine.geometry.distances import point_distances
from sirf_viewer.engine.geometry.geodesic import GeodesicSolver, geodesic_diameter
from sirf_viewer.engine.geometry.mesh import Mesh, check_analysable, load_mesh
from sirf_viewer.engine.geometry.ops import total_area
from sirf_viewer.engine.geometry.proxy import Proxy, decimated_proxy
from sirf_viewer.engine.progress import ProgressCallback, report, substage

T = TypeVar("T")


class ShapeAnalysis:
    """Cached analysis of one cleaned mesh.

    Parameters
    ----------
    mesh : Mesh
        The cleaned mesh (see :func:`sirf_viewer.engine.geometry.mesh.load_mesh`).
    seed : int
        Seed for every random choice made here (SDF rays, AGD sources).
    """

    def __init__(self, mesh: Mesh, seed: int = 0) -> None:
        self.mesh = mesh
        self.seed = int(seed)
        self.solver = GeodesicSolver(mesh)
        self._cache: dict = {}
        self._locks: dict[Hashable, threading.Lock] = {}
        self._locks_guard = threading.Lock()
        self._last_rings: Optional[tuple] = None

    def _lock_for(self, key: Hashable) -> threading.RLock:
        """The lock of one cache key (re-entrant: a memo computation may read the kept results
        of its own kind, see :meth:`memo_items`)."""
        with self._locks_guard:
            return self._locks.setdefault(key, threading.RLock())

    def _cached(self, key: Hashable, compute: Callable[[], T]) -> T:
        """Return ``self._cache[key]``, computing it once (under a per-key lock)."""
        if key in self._cache:
            return self._cache[key]
        with self._lock_for(key):
            if key not in self._cache:
                self._cache[key] = compute()
        return self._cache[key]

    def memo(self, kind: str, key: Hashable, compute: Callable[[], T], keep: int = 2) -> T:
        """``compute()`` for ``key``, kept among the last ``keep`` keys of ``kind``.

        For results that depend on more than the mesh (SI-RF at a set of points with a given
        dictionary, the distances among a set of points): the pair pipeline asks for them once
        per method, and an evaluation once per pair the shape is in. Arrays are returned
        read-only, since every caller shares them. ``key`` must be hashable and must hold
        every input of ``compute`` (objects without value equality, like a dictionary, by
        identity: the key keeps them alive).
        """
        with self._lock_for(("memo", kind)):  # one kind at a time: the table is shared
            table = self._cache.setdefault(("memo", kind), OrderedDict())
            if key in table:
                table.move_to_end(key)
                return table[key]
            value = compute()
            if isinstance(value, np.ndarray):
                value.setflags(write=False)
            table[key] = value
            while len(table) > max(1, int(keep)):
                table.popitem(last=False)
            return value

    def memo_peek(self, kind: str, key: Hashable) -> Optional[object]:
        """The value :meth:`memo` keeps for ``(kind, key)``, or None (nothing is computed)."""
        with self._lock_for(("memo", kind)):
            return self._cache.get(("memo", kind), {}).get(key)

    def memo_from_prefix(
        self, kind: str, key: tuple, compute: Callable[[], np.ndarray], take: Callable[[np.ndarray, int], np.ndarray]
    ) -> np.ndarray:
        """:meth:`memo` for results per point at ``key[0]`` (the points' int64 bytes): on a miss,
        ``take(value, n)`` of a kept result of ``kind`` whose points begin with these ``n`` points
        (the rest of the key equal), else ``compute()``.

        FPS samples are nested (the first n of 1000 samples are the n samples), and a point's
        SI-RF and distances do not depend on the other points: so refined matching's seeds
        (``pipeline.REFINE_SAMPLES``) reuse what raw or spectral matching of the same pair
        computed (distances bit for bit; SI-RF up to the float32 rounding of the coding's last
        partial batch of 16 points, ~1e-6).
        """
        points, rest = key[0], key[1:]

        def from_prefix() -> np.ndarray:
            for other, value in self.memo_items(kind):
                if other[1:] == rest and len(other[0]) > len(points) and other[0].startswith(points):
                    return np.array(take(value, len(points) // 8))
            return compute()

        return self.memo(kind, key, from_prefix)

    def memo_items(self, kind: str) -> list[tuple[Hashable, object]]:
        """The ``(key, value)`` pairs :meth:`memo` keeps for ``kind``, oldest first."""
        with self._lock_for(("memo", kind)):
            return list(self._cache.get(("memo", kind), {}).items())

    def restore(self, key: Hashable, value: object) -> None:
        """Put a value computed elsewhere (a disk cache, :mod:`.shape_cache`) under a cache key
        of this facade (``"diameter"``, ``"eig"``, ``"descriptors"``, ``"handedness"``,
        ``("fps", n, seed)``), unless one is there already."""
        with self._lock_for(key):
            self._cache.setdefault(key, value)

    def cached_value(self, key: Hashable) -> Optional[object]:
        """What the facade holds under ``key`` (see :meth:`restore`), or None."""
        return self._cache.get(key)

    @classmethod
    def from_file(cls, path: str | os.PathLike, seed: int = 0) -> "ShapeAnalysis":
        """Load ``path`` (OFF/OBJ/PLY/STL) and wrap it; raises ``MeshError`` on bad input.

        Also refuses meshes the descriptors cannot be computed on (too few vertices, flat):
        see :func:`~sirf_viewer.engine.geometry.mesh.check_analysable`.
        """
        mesh = load_mesh(path)
        check_analysable(mesh)
        return cls(mesh, seed=seed)

    # ------------------------------------------------------------ proxy

    def proxy(self, n_vertices: int) -> tuple["ShapeAnalysis", Proxy]:
        """A facade over this mesh decimated to about ``n_vertices`` vertices, and the
        :class:`~sirf_viewer.engine.geometry.proxy.Proxy` that leads back (built once per size).

        Big meshes are matched on it (``MatchOptions.max_vertices``). Raises ``ProxyError`` if
        ``n_vertices`` is not below the vertex count or the decimation fails.
        """

        def compute() -> tuple["ShapeAnalysis", Proxy]:
            coarse = decimated_proxy(self.mesh, int(n_vertices), self.edge_graph)
            return ShapeAnalysis(coarse.mesh, seed=self.seed), coarse

        return self._cached(("proxy", int(n_vertices)), compute)

    # ------------------------------------------------------------ geometry

    @property
    def diameter(self) -> float:
        """Geodesic diameter (double sweep, heat method), mesh units."""
        return self._cached("diameter", lambda: geodesic_diameter(self.solver))

    @property
    def edge_graph(self):
        """(n_vertices, n_vertices) CSR edge-length graph, built once (also held by ``solver``)."""
        return self._cached("edge_graph", lambda: self.solver.edge_graph)

    @property
    def area(self) -> float:
        """Total surface area, squared mesh units."""
        return total_area(self.mesh.vertices, self.mesh.faces)

    def point_distances(
        self,
        points: np.ndarray,
        progress: Optional[ProgressCallback] = None,
        stage: str = "matching",
        method: str = "dijkstra",
    ) -> np.ndarray:
        """(n, n) float64 symmetric geodesic distances among ``points``, mesh units
        (:func:`~sirf_viewer.engine.geometry.distances.point_distances`); kept (read-only) for the
        last two sets of points (:meth:`memo`)."""
        points = np.asarray(points, dtype=np.int64)
        return self.memo_from_prefix(
            "point distances",
            (points.tobytes(), method),
            lambda: point_distances(self.solver, points, method, progress=progress, stage=stage),
            lambda d, n: d[:n, :n],
        )

    def laplacian(self):
        """``(L, M)``: cotan Laplacian and lumped mass (:func:`~.hks.laplacian`), built once."""
        from sirf_viewer.engine.features.hks import laplacian

        return self._cached("laplacian", lambda: laplacian(self.mesh))

    @property
    def vertex_areas(self) -> np.ndarray:
        """(n_vertices,) float64 lumped vertex areas (the diagonal of ``M``), squared mesh units."""
        return self._cached("vertex_areas", lambda: np.asarray(self.laplacian()[1].diagonal()).reshape(-1))

    def eigenpairs(self, k: int = 100, progress: Optional[ProgressCallback] = None) -> tuple[np.ndarray, np.ndarray]:
        """Laplace-Beltrami eigenpairs: ``(evals (k,) float64, evecs (n_vertices, k) float64)``.

        Cached; a request for fewer pairs than cached is served from the cache.
        """
        from sirf_viewer.engine.features.hks import eigenpairs

        with self._lock_for("eig"):
            cached = self._cache.get("eig")
            if cached is None or cached[0].size < k:
                report(progress, "eigenpairs", 0.0)
                cached = eigenpairs(self.mesh, k=k, seed=self.seed, operators=self.laplacian())
                self._cache["eig"] = cached
        report(progress, "eigenpairs", 1.0)
        return cached[0][:k], cached[1][:, :k]

    # ---------------------------------------------------------- descriptors

    def vertex_descriptors(self, progress: Optional[ProgressCallback] = None) -> np.ndarray:
        """(n_vertices, 8) float64: SDF, SI-HKS 1-6, AGD (paper eq. 1). Cached."""
        from sirf_viewer.engine.features.descriptors import vertex_descriptors

        def compute() -> np.ndarray:
            eig = self.eigenpairs(100, progress=substage(progress, 0.0, 0.4))
            return vertex_descriptors(
                self.mesh, solver=self.solver, eig=eig, seed=self.seed, progress=substage(progress, 0.4, 1.0)
            )

        return self._cached("descriptors", compute)

    def handedness(self, progress: Optional[ProgressCallback] = None) -> np.ndarray:
        """(n_vertices, 21) float64 global handedness fields (:mod:`~.handedness`). Cached."""
        from sirf_viewer.engine.features.handedness import handedness_fields

        def compute() -> np.ndarray:
            descriptors = self.vertex_descriptors(progress=progress)
            evals, evecs = self.eigenpairs(100)
            return handedness_fields(self.mesh.vertices, self.mesh.faces, descriptors, evals, evecs, self.vertex_areas)

        return self._cached("handedness", compute)

    def feature_points(self, n_points: int, seed: int = 0, progress: Optional[ProgressCallback] = None) -> np.ndarray:
        """(n_points,) int64 farthest-point samples (cleaned vertex ids). Cached per (n, seed)."""
        from sirf_viewer.engine.geometry.sampling import farthest_point_sampling

        return self._cached(
            ("fps", int(n_points), int(seed)),
            lambda: farthest_point_sampling(
                self.mesh, int(n_points), seed=int(seed), graph=self.edge_graph, progress=progress
            ),
        )

    # ---------------------------------------------------------------- rings

    def ring_radius(self, params=None) -> float:
        """Outer ring radius in mesh units: ``params.radius_fraction`` x geodesic diameter."""
        from sirf_viewer.engine.rings.iso_rings import RingParams

        params = params or RingParams()
        return float(params.radius_fraction * self.diameter)

    def rings(
        self,
        centers,
        params=None,
        start_angle: float = 0.0,
        progress: Optional[ProgressCallback] = None,
        processes: Optional[int] = None,
    ):
        """Iso-geodesic rings (:class:`~sirf_viewer.engine.rings.iso_rings.RingSet`) at cleaned vertex ids ``centers``.

        The last result is cached, so ``ring_descriptors`` followed by ``rings`` on the
        same centres computes the rings once. ``processes`` as in
        :func:`~sirf_viewer.engine.rings.iso_rings.compute_rings` (None: worker processes for many
        centres, see :mod:`~sirf_viewer.engine.parallel.pool`; the result does not depend on it).
        """
        from sirf_viewer.engine.rings.iso_rings import RingParams, compute_rings

        params = params or RingParams()
        centers = np.atleast_1d(np.asarray(centers, dtype=np.int64))
        key = (centers.tobytes(), params, float(start_angle))
        last = self._last_rings
        if last is not None and last[0] == key:
            return last[1]
        rings = compute_rings(
            self.mesh,
            centers,
            self.ring_radius(params),
            params=params,
            graph=self.edge_graph,
            start_angle=start_angle,
            progress=progress,
            processes=processes,
        )
        self._last_rings = (key, rings)
        return rings

    def ring_descriptors(
        self, centers, params=None, start_angle: float = 0.0, progress: Optional[ProgressCallback] = None
    ) -> np.ndarray:
        """Ring descriptors F(v) of paper eq. 2 at cleaned vertex ids ``centers``.

        Returns
        -------
        (n_points, n_rings, n_samples, 8) float64
            Per-vertex descriptors interpolated on the ring samples; NaN where a ring
            failed (``self.rings(centers, params).ok`` flags the usable points).
        """
        values = self.vertex_descriptors(progress=substage(progress, 0.0, 0.6))
        rings = self.rings(centers, params, start_angle=start_angle, progress=substage(progress, 0.6, 0.95))
        descriptors = rings.interpolate(self.mesh.faces, values)
        report(progress, "ring descriptors", 1.0)
        return descriptors
