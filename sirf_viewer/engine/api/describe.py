"""What ``sirf batch`` computes per mesh for retrieval (paper section 4.3): points, descriptors, codes, SI-RF.

The per-mesh step :func:`describe_for_retrieval` that :func:`~sirf_viewer.engine.retrieval.batch.run_batch`
runs on the Dask workers; it goes through the per-shape facade, so nothing is computed twice.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict

import numpy as np

from sirf_viewer.engine.api.shape import ShapeAnalysis
from sirf_viewer.engine.coding.dictionary_file import load_dictionary
from sirf_viewer.engine.coding.sirf import RECOMMENDED, sirf_features
from sirf_viewer.engine.coding.sisc import encode_chunks
from sirf_viewer.engine.features.descriptors import SIHKS_COLUMNS
from sirf_viewer.engine.geometry.mesh import Mesh, check_analysable
from sirf_viewer.engine.retrieval.batch import BatchParams
from sirf_viewer.engine.retrieval.ssbof import pooled_codes, signed_code_sums

#: points coded at a time in :func:`describe_for_retrieval`: the codes of a chunk (256 x 8 x 80 x 80
#: float32, 52 MB) instead of all 1500 points (310 MB) are alive at once. Codes of a point do not
#: depend on the other points (engine.sisc.encode), so the chunk size does not change the results.
CODE_CHUNK = 256


class _StepClock:
    """Process CPU time per named step (s), accumulated; stored in the cache as ``step_cpu_json``."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._last = time.process_time()

    def done(self, step: str) -> None:
        now = time.process_time()
        self.seconds[step] = self.seconds.get(step, 0.0) + now - self._last
        self._last = now

    def json(self) -> np.ndarray:
        return np.array(json.dumps({k: round(v, 3) for k, v in self.seconds.items()}))


def describe_for_retrieval(mesh: Mesh, params: BatchParams) -> dict:
    """The default per-mesh step of ``sirf batch``: everything retrieval needs, per sampled point.

    Steps: FPS points; the 8 per-vertex descriptors (eigenpairs, SI-HKS, SDF, AGD; all
    through one :class:`~.shape.ShapeAnalysis`, so nothing is computed twice); geodesic
    distances between the points; and with a dictionary the rings and ring descriptors,
    the sparse codes (in chunks of :data:`CODE_CHUNK` points, one thread: the Dask workers
    are the parallelism), the pooled codes and SI-RF.

    Returns
    -------
    dict of arrays
        ``points`` (n_points,) int64 cleaned vertex ids of the FPS samples;
        ``points_original`` (n_points,) int64 the same in the file's vertex ids;
        ``vertex_descriptors`` (n_vertices, 8) float32 SDF, SI-HKS 1-6, AGD;
        ``sihks`` (n_points, 6) float64 SI-HKS at the points;
        ``point_distances`` (n_points, n_points) float16 geodesic distance between points
        divided by the geodesic diameter (:meth:`~.shape.ShapeAnalysis.point_distances`, edge-graph
        Dijkstra by default, symmetrised);
        ``diameter`` () float64 geodesic diameter, mesh units;
        ``step_cpu_json`` () str: process CPU seconds per step (JSON);
        with a dictionary also ``ring_ok`` (n_points,) bool, ``code_words``
        (n_points, n_dims * n_bases) float32 the sparse codes pooled over shifts
        (:func:`retrieval.pooled_codes`), ``signed_code_sums`` (n_points, 2 * n_dims * n_bases)
        float32 the positive and negative code parts summed over the shifts, not normalised
        (:func:`retrieval.signed_code_sums`; all points, use ``ring_ok``), ``sirf`` (n_points, D) float16 SI-RF with
        ``engine.sirf.RECOMMENDED`` options (D = 5176 for 8 x 80 atoms; the paper-literal
        26,240 values per point would make 78 MB per mesh at 1500 points) and
        ``sirf_options`` (JSON of those options). Points whose rings failed keep their
        (meaningless) SI-RF row; use ``ring_ok``.
    """
    check_analysable(mesh)  # too small or flat: the same one line as the other commands
    clock = _StepClock()
    shape = ShapeAnalysis(mesh, seed=params.seed)
    n_points = min(params.n_points, mesh.n_vertices)
    points = shape.feature_points(n_points, seed=params.seed)
    diameter = shape.diameter
    clock.done("FPS + diameter")
    shape.eigenpairs(100)
    clock.done("eigenpairs")
    values = shape.vertex_descriptors()
    clock.done("SI-HKS + SDF + AGD")
    distances = shape.point_distances(points, stage="point distances", method=params.distance_method) / diameter
    clock.done("point distances")
    out = {
        "points": points.astype(np.int64),
        "points_original": mesh.original_ids[points].astype(np.int64),
        "vertex_descriptors": values.astype(np.float32),
        "sihks": values[points, SIHKS_COLUMNS].astype(np.float64),
        "diameter": np.array(diameter, dtype=np.float64),
        "point_distances": distances.astype(np.float16),
    }
    if params.dictionary is not None:
        out.update(_sparse_code_features(shape, points, params, clock))
    out["step_cpu_json"] = clock.json()
    return out


def _sparse_code_features(shape: ShapeAnalysis, points: np.ndarray, params: BatchParams, clock: _StepClock) -> dict:
    """``ring_ok``, ``code_words``, ``sirf``, ``sirf_options`` of :func:`describe_for_retrieval`."""
    dictionary = load_dictionary(params.dictionary)
    ring_descriptors = np.nan_to_num(shape.ring_descriptors(points))
    ok = np.asarray(shape.rings(points).ok, dtype=bool)
    clock.done("rings + ring descriptors")
    words, sums, features = [], [], []
    chunks = encode_chunks(dictionary, ring_descriptors, CODE_CHUNK, n_iter=params.code_iterations, n_threads=1)
    for part, codes in chunks:
        clock.done("sparse coding")
        words.append(pooled_codes(codes, valid=ok[part]).astype(np.float32))
        sums.append(signed_code_sums(codes).astype(np.float32))
        features.append(np.asarray(sirf_features(codes, RECOMMENDED, dictionary=dictionary), dtype=np.float16))
        clock.done("pooled codes + SI-RF")
    return {
        "ring_ok": ok,
        "code_words": np.concatenate(words),
        "signed_code_sums": np.concatenate(sums),
        "sirf": np.concatenate(features),
        "sirf_options": np.array(json.dumps(asdict(RECOMMENDED), sort_keys=True)),
    }
