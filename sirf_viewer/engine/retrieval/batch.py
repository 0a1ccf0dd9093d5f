"""Per-mesh descriptors for whole datasets, computed on Dask and cached on disk.

A *batch run* applies one per-mesh function (:data:`MeshFunction`) to every mesh
file of a folder and stores the arrays it returns in a cache folder, one ``.npz``
file per mesh, named ``<content hash>-<parameter key>.npz``
(:attr:`Mesh.content_hash`, :meth:`BatchParams.key`). The run is resumable:

* a mesh whose cache file exists is skipped (the worker loads the mesh to hash it,
  which costs a fraction of a second, then returns);
* a cache file is written under a temporary name (``.tmp-...npz``) in the cache
  folder and renamed when complete, so a killed run leaves either a whole file or
  an ignored temporary one; at most the meshes in flight are lost;
* a failing mesh (unreadable file, engine error, worker killed) is recorded with its
  error and the run continues.

Each run also writes ``manifest.json`` (every file, its cache file or its error)
and ``failures.csv`` (``file,error``) in the cache folder.

Dask: by default a :class:`distributed.LocalCluster` made for the run (worker
processes, one thread each: potpourri3d holds the GIL); or any running scheduler
given by address. Workers must see the mesh and cache folders at the same paths.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import resource
import time
import traceback
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Optional

import numpy as np

from sirf_viewer.engine.geometry.mesh import SUPPORTED_SUFFIXES, Mesh, load_mesh

PIPELINE_VERSION = "retrieval-cache-5"
MANIFEST_NAME = "manifest.json"
FAILURES_NAME = "failures.csv"
TEMP_PREFIX = ".tmp-"
MANIFEST_INTERVAL = 5.0  # s between rewrites of the manifest during a run
DISTANCE_METHODS = ("dijkstra", "heat", "fmm")


class BatchError(ValueError):
    """A batch run cannot start (bad folder, bad parameters, no meshes)."""


@dataclass(frozen=True)
class BatchParams:
    """Parameters that decide the cached arrays (and so the cache key).

    Attributes
    ----------
    n_points : int
        Farthest-point samples per mesh.
    seed : int
        Seed of every random choice (FPS start, SDF rays, ...).
    dictionary : str or None
        Path of the SISC dictionary file (``None``: no SI-RF).
    dictionary_hash : str
        SHA-256 prefix of the dictionary file's bytes (filled by :func:`make_params`).
    code_iterations : int
        ADMM iterations of the sparse coding (``engine.sisc.encode``'s ``n_iter``). Default 20
        (the engine's matching default is 15): objective +3.5% over converged (15: +6.6%); the
        retrieval ablation in the README was measured with 20.
    distance_method : str
        How :func:`retrieval.point_distances` measures the distances between the points:
        ``"dijkstra"`` (edge graph, default), ``"heat"`` or ``"fmm"``.
    extra : tuple of (str, str)
        Further settings of a custom :data:`MeshFunction` that must enter the key.
    """

    n_points: int = 1500
    seed: int = 0
    dictionary: Optional[str] = None
    dictionary_hash: str = ""
    code_iterations: int = 20
    distance_method: str = "dijkstra"
    extra: tuple = ()

    def key(self) -> str:
        """12 hex characters identifying everything that changes the cached arrays.

        The dictionary enters by content, not path; ``PIPELINE_VERSION`` is part of the key.
        """
        fields = {"version": PIPELINE_VERSION, "n_points": self.n_points, "seed": self.seed,
                  "dictionary": self.dictionary_hash,
                  "code_iterations": self.code_iterations, "distances": self.distance_method, "extra": [list(x) for x in self.extra]}
        return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:12]


def make_params(n_points: int = 1500, seed: int = 0, dictionary: Optional[str | os.PathLike] = None,
                code_iterations: int = 20, extra: Iterable[tuple[str, str]] = (),
                distance_method: str = "dijkstra") -> BatchParams:
    """:class:`BatchParams` with the dictionary file hashed; a :class:`BatchError` on bad values."""
    if int(n_points) < 2:
        raise BatchError(f"--points must be at least 2, got {n_points}")
    if int(code_iterations) < 1:
        raise BatchError(f"--code-iterations must be at least 1, got {code_iterations}")
    if distance_method not in DISTANCE_METHODS:
        raise BatchError(f"--distances must be one of {', '.join(DISTANCE_METHODS)}, got {distance_method!r}")
    digest = ""
    path = None
    if dictionary is not None:
        path = os.path.abspath(os.fspath(dictionary))
        if not os.path.isfile(path):
            raise BatchError(f"{path}: no such dictionary file")
        with open(path, "rb") as handle:
            digest = hashlib.sha256(handle.read()).hexdigest()[:16]
    return BatchParams(int(n_points), int(seed), path, digest, int(code_iterations), str(distance_method),
                       tuple((str(a), str(b)) for a, b in extra))


MeshFunction = Callable[[Mesh, BatchParams], dict]
"""``compute(mesh, params) -> {name: array}``: the per-mesh step. Must be picklable
(a module-level function) and deterministic for given (mesh, params)."""


@dataclass
class MeshResult:
    """Outcome of one mesh.

    Attributes
    ----------
    file : str
        Path of the mesh file relative to the dataset folder.
    status : str
        ``"done"`` (computed now), ``"cached"`` (skipped) or ``"failed"``.
    cache : str
        Name of the cache file in the cache folder (empty when failed before hashing).
    error : str
        One-line error (empty unless failed).
    seconds : float
        Wall time of the task in the worker, s.
    cpu_seconds : float
        CPU time of the worker process during the task, s.
    peak_rss_mb : float
        Peak resident memory of the worker process so far, MiB (``ru_maxrss``).
    worker : str
        Worker identifier (process id on its host).
    """

    file: str
    status: str
    cache: str = ""
    error: str = ""
    seconds: float = 0.0
    cpu_seconds: float = 0.0
    peak_rss_mb: float = 0.0
    worker: str = ""


@dataclass
class BatchSummary:
    """All :class:`MeshResult` of a run, in the dataset's file order, and its wall time (s)."""

    results: list = field(default_factory=list)
    wall_seconds: float = 0.0

    def count(self, status: str) -> int:
        return sum(r.status == status for r in self.results)

    @property
    def failed(self) -> list:
        return [r for r in self.results if r.status == "failed"]


# ------------------------------------------------------------------ files


def find_meshes(folder: str | os.PathLike) -> list[Path]:
    """Every mesh file (``SUPPORTED_SUFFIXES``, any case) under ``folder``, recursively, sorted.

    Hidden files and folders (names starting with ``.``) are skipped.
    """
    root = Path(folder)
    if not root.is_dir():
        raise BatchError(f"{root}: not a folder")
    found = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for name in filenames:
            if not name.startswith(".") and os.path.splitext(name)[1].lower() in SUPPORTED_SUFFIXES:
                found.append(Path(dirpath) / name)
    return sorted(found, key=lambda p: p.relative_to(root).as_posix())


def cache_name(content_hash: str, params: BatchParams) -> str:
    """File name of a mesh's cache entry: ``<content hash>-<params key>.npz``."""
    return f"{content_hash}-{params.key()}.npz"


def write_npz_atomic(path: str | os.PathLike, arrays: dict) -> None:
    """Write ``arrays`` to ``path`` (.npz) under a temporary name in the same folder, then rename."""
    path = Path(path)
    tmp = path.with_name(f"{TEMP_PREFIX}{path.stem}-{uuid.uuid4().hex[:8]}.npz")
    try:
        with open(tmp, "wb") as handle:
            np.savez(handle, **arrays)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def load_cache_entry(path: str | os.PathLike) -> dict:
    """All arrays of one cache file as a dict (loaded into memory)."""
    with np.load(path, allow_pickle=False) as data:
        return {name: data[name] for name in data.files}


# ------------------------------------------------------------------ one mesh


def process_mesh(path: str, relative: str, cache_dir: str, params: BatchParams,
                 compute: MeshFunction) -> MeshResult:
    """Load, hash, skip-if-cached, compute and store one mesh. Never raises on mesh errors.

    Runs inside a Dask worker (or directly, for tests and single runs).
    """
    start, cpu_start = time.perf_counter(), time.process_time()
    result = MeshResult(file=relative, status="failed", worker=f"{os.uname().nodename}:{os.getpid()}")
    try:
        mesh = load_mesh(path)
        result.cache = cache_name(mesh.content_hash, params)
        target = Path(cache_dir) / result.cache
        if target.is_file():
            result.status = "cached"
        else:
            arrays = dict(compute(mesh, params))
            arrays.setdefault("source_file", np.array(relative))
            arrays.setdefault("params_json", np.array(json.dumps(asdict(params), sort_keys=True)))
            write_npz_atomic(target, arrays)
            result.status = "done"
    except Exception as exc:  # one bad mesh must not stop the run: record it
        result.status = "failed"
        result.error = _one_line(exc)
        if not isinstance(exc, ValueError):  # an engine bug rather than bad input: keep where
            result.error += " @ " + _where(exc)
    result.seconds = time.perf_counter() - start
    result.cpu_seconds = time.process_time() - cpu_start
    result.peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return result


# ------------------------------------------------------------------ the run


def run_batch(dataset_dir: str | os.PathLike, cache_dir: str | os.PathLike, params: BatchParams,
              compute: MeshFunction, scheduler: Optional[str] = None, n_workers: int = 2,
              memory_limit: str = "4GB", on_result: Optional[Callable[[MeshResult, int], None]] = None,
              files: Optional[list[Path]] = None) -> BatchSummary:
    """Compute ``compute(mesh, params)`` for every mesh of ``dataset_dir`` on Dask, caching the results.

    Parameters
    ----------
    dataset_dir : path
        Folder searched recursively for mesh files (:func:`find_meshes`).
    cache_dir : path
        Output folder (created); one ``.npz`` per mesh plus ``manifest.json`` and ``failures.csv``.
    params : BatchParams
    compute : MeshFunction
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://host:port``); default: a
        LocalCluster of ``n_workers`` processes with one thread each.
    n_workers : int
        Workers of the LocalCluster (ignored with ``scheduler``). The LocalCluster listens on
        127.0.0.1 only (its HTTP endpoints on a free local port).
    memory_limit : str
        Memory limit per LocalCluster worker (Dask syntax, "4GB"); a worker going over it
        is restarted and its mesh recorded as failed.
    on_result : callable, optional
        ``on_result(result, n_total)`` after each mesh (for a progress bar).
    files : list of Path, optional
        Mesh files to process instead of all of ``dataset_dir``.

    Returns
    -------
    BatchSummary
        Results in the order of the file list (the meshes are *computed* in the seeded
        order of :func:`submission_order`).
    """
    from distributed import Client, LocalCluster, as_completed

    root = Path(dataset_dir).resolve()
    files = [Path(f).resolve() for f in files] if files is not None else find_meshes(root)
    if not files:
        raise BatchError(f"{root}: no mesh files ({', '.join(SUPPORTED_SUFFIXES)}) found")
    if int(n_workers) < 1:
        raise BatchError(f"--workers must be at least 1, got {n_workers}")
    cache = Path(cache_dir).resolve()
    cache.mkdir(parents=True, exist_ok=True)
    relative = [_relative(f, root) for f in files]
    started = time.perf_counter()
    cluster = None
    if scheduler is None:
        import dask

        with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": WORKER_MALLOC_TRIM,
                              "distributed.nanny.pre-spawn-environ.MALLOC_MMAP_THRESHOLD_": WORKER_MALLOC_TRIM}):
            cluster = LocalCluster(n_workers=int(n_workers), threads_per_worker=1, processes=True,
                                   memory_limit=memory_limit, host="127.0.0.1", dashboard_address="127.0.0.1:0",
                                   worker_dashboard_address=None)
    results: dict[int, MeshResult] = {}
    last_write = time.perf_counter()
    try:
        with Client(cluster if cluster is not None else scheduler) as client:
            futures = {}
            order = submission_order(len(files), params.seed)
            for rank, index in enumerate(order):
                future = client.submit(process_mesh, str(files[index]), relative[index], str(cache), params,
                                       compute, key=f"sirf-mesh-{index}-{uuid.uuid4().hex[:8]}", pure=False,
                                       retries=0, priority=len(files) - rank)
                futures[future] = index
            for future in as_completed(futures):
                index = futures[future]
                try:
                    result = future.result()
                except Exception as exc:  # the worker died (memory limit) or could not run the task
                    result = MeshResult(file=relative[index], status="failed", error=_one_line(exc))
                results[index] = result
                future.release()
                if time.perf_counter() - last_write > MANIFEST_INTERVAL:  # a killed run keeps a manifest
                    partial = BatchSummary([results[i] for i in sorted(results)], time.perf_counter() - started)
                    write_manifest(cache, root, params, partial, complete=False)
                    last_write = time.perf_counter()
                if on_result is not None:
                    on_result(result, len(files))
    finally:
        if cluster is not None:
            cluster.close()
    summary = BatchSummary([results[i] for i in range(len(files))], time.perf_counter() - started)
    write_manifest(cache, root, params, summary)
    return summary


def submission_order(n_files: int, seed: int) -> np.ndarray:
    """(n_files,) int64 order in which meshes are handed to Dask: a seeded permutation.

    Files are sorted by name, so in name order the meshes of one class come together;
    a shuffled order makes the cache of a partial (killed or still running) run a
    roughly even sample of the classes. Results are still reported in file order.
    """
    return np.random.default_rng(seed).permutation(n_files).astype(np.int64)


def write_manifest(cache: Path, root: Path, params: BatchParams, summary: BatchSummary,
                   complete: bool = True) -> None:
    """Write ``manifest.json`` and ``failures.csv`` of a run into the cache folder (atomically).

    During a run (``complete=False``) the manifest lists the meshes finished so far, so the
    cache of a killed or unfinished run can already be used by ``sirf retrieve``.
    """
    manifest = {"dataset": str(root), "params": asdict(params), "params_key": params.key(),
                "complete": bool(complete), "wall_seconds": summary.wall_seconds,
                "shapes": [asdict(r) for r in summary.results]}
    _write_text_atomic(cache / MANIFEST_NAME, json.dumps(manifest, indent=1))
    rows = [["file", "error"]] + [[r.file, r.error] for r in summary.failed]
    tmp = cache / f"{TEMP_PREFIX}{uuid.uuid4().hex[:8]}.csv"
    with open(tmp, "w", newline="") as handle:
        csv.writer(handle).writerows(rows)
    os.replace(tmp, cache / FAILURES_NAME)


def read_manifest(cache_dir: str | os.PathLike) -> dict:
    """The ``manifest.json`` of the last run in ``cache_dir``.

    Without a manifest (a run killed early), the cache files are scanned instead
    (:func:`scan_cache`); a :class:`BatchError` when there is neither.
    """
    path = Path(cache_dir) / MANIFEST_NAME
    if not path.is_file():
        scanned = scan_cache(cache_dir)
        if not scanned["shapes"]:
            raise BatchError(f"{path}: no manifest and no cache files; run 'sirf batch DATASET -o {cache_dir}' first")
        return scanned
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise BatchError(f"{path}: unreadable manifest ({exc})") from exc


def scan_cache(cache_dir: str | os.PathLike) -> dict:
    """A manifest rebuilt from the cache files themselves (their ``source_file`` and ``params_json``).

    When files of several parameter sets are present, those of the most frequent set are
    listed (ties: the first in name order). Temporary files are ignored.
    """
    entries: dict[str, list] = {}
    for path in sorted(Path(cache_dir).glob("*.npz")):
        if path.name.startswith(TEMP_PREFIX):
            continue
        try:
            with np.load(path, allow_pickle=False) as data:
                source, params_json = str(data["source_file"]), str(data["params_json"])
        except Exception:  # unreadable or foreign file: not a cache entry
            continue
        key = path.stem.rsplit("-", 1)[-1]
        entries.setdefault(key, []).append((source, path.name, params_json))
    if not entries:
        return {"shapes": [], "params": {}, "complete": False}
    key = max(sorted(entries), key=lambda k: len(entries[k]))
    rows = sorted(entries[key])
    return {"dataset": "", "params": json.loads(rows[0][2]), "params_key": key, "complete": False,
            "shapes": [asdict(MeshResult(file=f, status="cached", cache=c)) for f, c, _ in rows]}


def _write_text_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f"{TEMP_PREFIX}{uuid.uuid4().hex[:8]}{path.suffix}")
    tmp.write_text(text)
    os.replace(tmp, path)


def _relative(path: Path, root: Path) -> str:
    try:
        return path.relative_to(root).as_posix()
    except ValueError:
        return path.as_posix()


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _where(exc: BaseException) -> str:
    frames = traceback.extract_tb(exc.__traceback__)
    if not frames:
        return "?"
    last = frames[-1]
    return f"{os.path.basename(last.filename)}:{last.lineno}"


# ------------------------------------------------------------------ Dask workers

#: glibc trim and mmap thresholds in LocalCluster workers. Dask's nanny sets
#: MALLOC_TRIM_THRESHOLD_=65536, and setting any threshold also stops glibc from raising its mmap
#: threshold, so every temporary array of the sparse coding is mmapped and page-faulted afresh:
#: coding 1000 points (20 iterations, one thread) took 13.6 s CPU with Dask's setting and 5.4 s
#: without; with only the trim threshold raised it stayed slow (17.7 vs 9.4 s under load, with the
#: mmap threshold raised too). 256 MiB for both keeps a worker's peak near 0.6 GB.
WORKER_MALLOC_TRIM = 256 * 2 ** 20
