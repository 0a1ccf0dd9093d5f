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

Each run also writes ``manifest.json`` (every file, its cache file with its size and
SHA-256, or its error) and ``failures.csv`` (``file,error,detail``: the one-line error and
the traceback) in the cache folder.

What a cache can be trusted for:

* an existing entry is used only after a load test (every member read with
  ``allow_pickle=False``, so zip CRCs are checked, and the entry's own keys present); a
  truncated, random, empty or pickled entry is removed and recomputed. ``sirf retrieve``
  checks size and SHA-256 against the manifest (:func:`verify_entry`);
* every cache path read from a manifest is confined to the cache folder
  (:func:`confined_entry`): a name with a folder part, ``..`` or an absolute path is refused;
* one writer per entry: a worker computes an entry only while it holds an ``flock`` on
  ``.locks/<entry>.lock`` in the cache folder, so two runs on one cache share the work (a
  mesh locked by the other run is put back and found cached later) instead of both computing
  everything; ``flock`` is per host, so runs on several hosts sharing a network folder are
  not coordinated;
* temporary files (``.tmp-*``) of a killed writer are removed by the next run: an entry's
  temporary file once nobody holds its lock, other ones after :data:`STALE_TEMP_SECONDS`.

Dask: by default a :class:`distributed.LocalCluster` made for the run (worker
processes, one thread each: potpourri3d holds the GIL); or any running scheduler
given by address. Workers must see the mesh and cache folders at the same paths.
"""

from __future__ import annotations

import asyncio
import contextlib
import csv
import fcntl
import hashlib
import json
import os
import resource
import time
import traceback
import uuid
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Optional

import numpy as np

from sirf_viewer.engine.data.npz_file import TEMP_PREFIX, write_npz_atomic
from sirf_viewer.engine.geometry.mesh import SUPPORTED_SUFFIXES, Mesh, load_mesh

CACHE_VERSION = "retrieval-cache-7"
MANIFEST_NAME = "manifest.json"
FAILURES_NAME = "failures.csv"
MANIFEST_INTERVAL = 5.0  # s between rewrites of the manifest during a run
DISTANCE_METHODS = ("dijkstra", "heat", "fmm")
LOCK_FOLDER = ".locks"
#: a temporary file that belongs to no entry (manifest, failures) is stale after this many seconds
STALE_TEMP_SECONDS = 600.0
#: members every cache entry has (written by :func:`process_mesh`)
ENTRY_KEYS = ("source_file", "params_json")


class BatchError(ValueError):
    """A batch run cannot start (bad folder, bad parameters, no meshes)."""


class CacheEntryError(BatchError):
    """A cache entry is missing, corrupt or outside the cache folder; the message names the file."""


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

        The dictionary enters by content, not path; ``CACHE_VERSION`` is part of the key.
        """
        fields = {
            "version": CACHE_VERSION,
            "n_points": self.n_points,
            "seed": self.seed,
            "dictionary": self.dictionary_hash,
            "code_iterations": self.code_iterations,
            "distances": self.distance_method,
            "extra": [list(x) for x in self.extra],
        }
        return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:12]


def make_params(
    n_points: int = 1500,
    seed: int = 0,
    dictionary: Optional[str | os.PathLike] = None,
    code_iterations: int = 20,
    extra: Iterable[tuple[str, str]] = (),
    distance_method: str = "dijkstra",
) -> BatchParams:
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
    return BatchParams(
        int(n_points),
        int(seed),
        path,
        digest,
        int(code_iterations),
        str(distance_method),
        tuple((str(a), str(b)) for a, b in extra),
    )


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
    size : int
        Bytes of the cache file (0 when failed).
    sha256 : str
        SHA-256 (hex) of the cache file (empty when failed).
    detail : str
        Traceback of a failure (for ``failures.csv``; empty otherwise).
    """

    file: str
    status: str
    cache: str = ""
    error: str = ""
    seconds: float = 0.0
    cpu_seconds: float = 0.0
    peak_rss_mb: float = 0.0
    worker: str = ""
    size: int = 0
    sha256: str = ""
    detail: str = ""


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


def load_cache_entry(path: str | os.PathLike, names: Optional[Iterable[str]] = None) -> dict:
    """The arrays of one cache file as a dict (loaded into memory): all, or those of ``names`` it has.

    Raises
    ------
    CacheEntryError
        The file is not a readable ``.npz`` of plain arrays (truncated, random, empty, pickled).
    """
    try:
        with np.load(path, allow_pickle=False) as data:
            if not hasattr(data, "files"):
                raise ValueError("a single array, not an .npz archive")
            wanted = data.files if names is None else [n for n in names if n in data.files]
            return {name: data[name] for name in wanted}
    except (OSError, ValueError, EOFError, TypeError, AttributeError, zipfile.BadZipFile, KeyError) as exc:
        raise CacheEntryError(
            f"{path}: corrupt cache entry ({_one_line(exc)}); run 'sirf batch' again to recompute it"
        ) from exc


def file_digest(path: str | os.PathLike) -> tuple[int, str]:
    """``(size in bytes, SHA-256 hex)`` of a file."""
    digest = hashlib.sha256()
    size = 0
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
            size += len(block)
    return size, digest.hexdigest()


def verify_entry(
    path: str | os.PathLike, size: Optional[int] = None, sha256: Optional[str] = None, load: bool = True
) -> Optional[dict]:
    """Check one cache entry before trusting it; returns its arrays (None with ``load=False``).

    Size and SHA-256 are compared when given (from the manifest), then, with ``load``, the
    entry is loaded (every member, zip CRCs checked, no pickles) and must hold :data:`ENTRY_KEYS`.

    Raises
    ------
    CacheEntryError
        Missing, a different size or checksum, unreadable, or not a cache entry; one line naming
        the file.
    """
    path = Path(path)
    if not path.is_file():
        raise CacheEntryError(f"{path}: cache entry is missing; run 'sirf batch' again to recompute it")
    if size or sha256:
        actual_size, actual_sha = file_digest(path)
        if size and actual_size != int(size):
            raise CacheEntryError(
                f"{path}: corrupt cache entry ({actual_size} bytes, the manifest says {size}); "
                "run 'sirf batch' again to recompute it"
            )
        if sha256 and actual_sha != sha256:
            raise CacheEntryError(
                f"{path}: corrupt cache entry (its SHA-256 differs from the manifest's); "
                "run 'sirf batch' again to recompute it"
            )
    if not load:
        return None
    arrays = load_cache_entry(path)
    missing = [k for k in ENTRY_KEYS if k not in arrays]
    if missing:
        raise CacheEntryError(
            f"{path}: not a cache entry of 'sirf batch' (no {', '.join(missing)}); "
            "run 'sirf batch' again to recompute it"
        )
    return arrays


def confined_entry(cache_dir: str | os.PathLike, name: object) -> Path:
    """The path of cache entry ``name`` inside ``cache_dir``; a :class:`CacheEntryError` for any other name.

    Only a plain file name ending in ``.npz`` is accepted: no folder part, no ``..``, not absolute.
    """
    cache = Path(cache_dir)
    text = name if isinstance(name, str) else ""
    if (
        not text
        or text != os.path.basename(text)
        or "\\" in text
        or text in (".", "..")
        or not text.endswith(".npz")
        or "\0" in text
    ):
        raise CacheEntryError(
            f"{cache / MANIFEST_NAME}: cache entry {name!r} is not a file name inside the cache folder (refused)"
        )
    path = cache / text
    if path.resolve().parent != cache.resolve():
        raise CacheEntryError(f"{cache / MANIFEST_NAME}: cache entry {name!r} leads outside the cache folder (refused)")
    return path


@contextlib.contextmanager
def entry_lock(cache_dir: str | os.PathLike, name: str, wait: bool = True):
    """Hold the ``flock`` of cache entry ``name`` (yields True), or yield False when another
    process holds it and ``wait`` is False."""
    folder = Path(cache_dir) / LOCK_FOLDER
    folder.mkdir(exist_ok=True)
    fd = os.open(folder / f"{name}.lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            yield False
            return
        try:
            yield True
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def clean_stale_temp_files(cache_dir: str | os.PathLike, now: Optional[float] = None) -> list[str]:
    """Remove temporary files left by killed writers; returns their names.

    An entry's temporary file (``.tmp-<entry stem>-<8 hex>.npz``) goes once nobody holds that
    entry's lock; any other ``.tmp-*`` file once it is :data:`STALE_TEMP_SECONDS` old.
    """
    cache = Path(cache_dir)
    now = time.time() if now is None else now
    removed = []
    for path in sorted(cache.glob(f"{TEMP_PREFIX}*")):
        if not path.is_file():
            continue
        stem = path.name[len(TEMP_PREFIX) :]
        entry = stem.rsplit("-", 1)[0] + ".npz" if stem.endswith(".npz") and "-" in stem else None
        try:
            if entry is not None and (cache / LOCK_FOLDER / f"{entry}.lock").exists():
                with entry_lock(cache, entry, wait=False) as free:
                    if not free:
                        continue
                    path.unlink()
            elif now - path.stat().st_mtime > STALE_TEMP_SECONDS or entry is not None:
                path.unlink()
            else:
                continue
        except FileNotFoundError:
            continue
        removed.append(path.name)
    return removed


# ------------------------------------------------------------------ one mesh


def process_mesh(
    path: str, relative: str, cache_dir: str, params: BatchParams, compute: MeshFunction, wait: bool = True
) -> MeshResult:
    """Load, hash, skip-if-cached, compute and store one mesh. Never raises on mesh errors.

    Runs inside a Dask worker (or directly, for tests and single runs). An existing entry is
    used only if it passes :func:`verify_entry` (else it is removed and recomputed). The entry
    is computed under its lock (:func:`entry_lock`); when another process holds it and
    ``wait`` is False the result has status ``"busy"`` (the caller tries again later).
    """
    start, cpu_start = time.perf_counter(), time.process_time()
    result = MeshResult(file=relative, status="failed", worker=f"{os.uname().nodename}:{os.getpid()}")
    try:
        mesh = load_mesh(path)
        result.cache = cache_name(mesh.content_hash, params)
        target = Path(cache_dir) / result.cache
        with entry_lock(cache_dir, result.cache, wait=wait) as mine:
            if not mine:
                result.status = "busy"
            elif _usable(target):
                result.status = "cached"
            else:
                arrays = dict(compute(mesh, params))
                arrays.setdefault("source_file", np.array(relative))
                arrays.setdefault("params_json", np.array(json.dumps(asdict(params), sort_keys=True)))
                write_npz_atomic(target, arrays)
                result.status = "done"
            if mine:
                result.size, result.sha256 = file_digest(target)
    except Exception as exc:  # one bad mesh must not stop the run: record it
        result.status = "failed"
        result.error = _one_line(exc)
        result.detail = traceback.format_exc()
        if not isinstance(exc, ValueError):  # an engine bug rather than bad input: keep where
            result.error += " @ " + _where(exc)
    result.seconds = time.perf_counter() - start
    result.cpu_seconds = time.process_time() - cpu_start
    result.peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return result


def _usable(target: Path) -> bool:
    """True when ``target`` is a sound cache entry; a corrupt one is removed (to be recomputed)."""
    if not target.is_file():
        return False
    try:
        verify_entry(target)
    except CacheEntryError:
        target.unlink()
        return False
    return True


# ------------------------------------------------------------------ the run


def run_batch(
    dataset_dir: str | os.PathLike,
    cache_dir: str | os.PathLike,
    params: BatchParams,
    compute: MeshFunction,
    scheduler: Optional[str] = None,
    n_workers: int = 2,
    memory_limit: str = "4GB",
    on_result: Optional[Callable[[MeshResult, int], None]] = None,
    files: Optional[list[Path]] = None,
) -> BatchSummary:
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
    from distributed import Client

    root = Path(dataset_dir).resolve()
    files = [Path(f).resolve() for f in files] if files is not None else find_meshes(root)
    if not files:
        raise BatchError(f"{root}: no mesh files ({', '.join(SUPPORTED_SUFFIXES)}) found")
    if int(n_workers) < 1:
        raise BatchError(f"--workers must be at least 1, got {n_workers}")
    if scheduler is None:
        check_memory_limit(memory_limit)
    cache = Path(cache_dir).resolve()
    cache.mkdir(parents=True, exist_ok=True)
    clean_stale_temp_files(cache)
    relative = [_relative(f, root) for f in files]
    started = time.perf_counter()
    cluster = local_cluster(int(n_workers), memory_limit) if scheduler is None else None
    results: dict[int, MeshResult] = {}
    last_write = time.perf_counter()
    try:
        with Client(cluster if cluster is not None else scheduler) as client:
            futures = {}
            order = submission_order(len(files), params.seed)
            for rank, index in enumerate(order):
                future = client.submit(
                    process_mesh,
                    str(files[index]),
                    relative[index],
                    str(cache),
                    params,
                    compute,
                    False,
                    key=f"sirf-mesh-{index}-{uuid.uuid4().hex[:8]}",
                    pure=False,
                    retries=0,
                    priority=len(files) - rank,
                )
                futures[future] = index
            for future in _as_completed(client, futures, cluster is not None):
                index = futures[future]
                try:
                    if future.cancelled():
                        raise BatchError(
                            f"no Dask worker process for {NO_WORKER_SECONDS:.0f} s (the last one "
                            "died and could not be restarted)"
                        )
                    result = _future_result(client, future, cluster is not None)
                except (Exception, asyncio.CancelledError) as exc:  # the worker died, or could not run it
                    result = MeshResult(
                        file=relative[index], status="failed", error=_one_line(exc), detail=_dask_failure_detail(exc)
                    )
                future.release()
                if result.status == "busy":  # another run computes it: wait for it after the rest
                    again = client.submit(
                        process_mesh,
                        str(files[index]),
                        relative[index],
                        str(cache),
                        params,
                        compute,
                        True,
                        key=f"sirf-mesh-{index}-{uuid.uuid4().hex[:8]}",
                        pure=False,
                        retries=0,
                        priority=-1,
                    )
                    futures[again] = index
                    continue
                results[index] = result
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


#: smallest memory limit of a LocalCluster worker: an idle worker process takes ~150 MB, and below
#: its own size the nanny restarts it forever without running a task
MIN_WORKER_MEMORY = 256 * 2**20
#: times a mesh's task may kill its worker (memory limit, crash) before it is recorded as failed
WORKER_DEATHS_PER_MESH = 2


def check_memory_limit(memory_limit) -> None:
    """A :class:`BatchError` (one line) for a LocalCluster memory limit that is unreadable or too small."""
    from dask.utils import parse_bytes

    if memory_limit in (None, "auto", 0, "0"):
        return
    try:
        value = parse_bytes(memory_limit) if isinstance(memory_limit, str) else int(memory_limit)
    except (ValueError, TypeError) as exc:
        raise BatchError(f"--memory-limit {memory_limit!r}: not a size (e.g. 4GB)") from exc
    if value < MIN_WORKER_MEMORY:
        raise BatchError(
            f"--memory-limit {memory_limit}: below the {MIN_WORKER_MEMORY >> 20} MiB a worker process needs to start"
        )


def local_cluster(n_workers: int, memory_limit):
    """The LocalCluster of a run: worker processes with one thread each, reachable only with this run's
    credentials.

    The scheduler and workers listen on 127.0.0.1 over TLS with mutual authentication by
    certificates made for this cluster (``Security.temporary()``, held in this process's
    memory): another local user's or process's client cannot connect, submit code or read
    results. The scheduler's HTTP endpoints (health, metrics and, with bokeh, the read-only
    dashboard; they take no code) listen on a free port of 127.0.0.1 only. Dask's own log lines are silenced (failures go to ``failures.csv``); a mesh whose
    task kills its worker more than :data:`WORKER_DEATHS_PER_MESH` times is recorded as failed,
    and only that mesh (a worker holds one task at a time).
    """
    import logging

    import dask
    from distributed import LocalCluster
    from distributed.security import Security

    settings = {
        "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": WORKER_MALLOC_TRIM,
        "distributed.nanny.pre-spawn-environ.MALLOC_MMAP_THRESHOLD_": WORKER_MALLOC_TRIM,
        "distributed.scheduler.allowed-failures": WORKER_DEATHS_PER_MESH,
        # one task per worker thread at a time: a worker killed by its mesh takes no queued
        # mesh with it (Dask counts a death against every task processing on the worker)
        "distributed.scheduler.worker-saturation": 1.0,
    }
    with dask.config.set(settings):
        return LocalCluster(
            n_workers=n_workers,
            threads_per_worker=1,
            processes=True,
            memory_limit=memory_limit,
            host="127.0.0.1",
            protocol="tls",
            security=Security.temporary(),
            dashboard_address="127.0.0.1:0",
            worker_dashboard_address=None,
            silence_logs=logging.CRITICAL,
        )


def _dask_failure_detail(exc: BaseException) -> str:
    """The traceback text of a task that failed in Dask (for ``failures.csv``)."""
    return "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))


#: seconds a LocalCluster may have no worker at all before the meshes left are recorded as failed
#: (a worker restart can fail, e.g. under extreme load, and Dask then waits forever)
NO_WORKER_SECONDS = 120.0
POLL_SECONDS = 2.0


class _NoWorkers:
    """Whether a LocalCluster has been without any worker for :data:`NO_WORKER_SECONDS`."""

    def __init__(self, client) -> None:
        self.client, self.since = client, None

    def for_too_long(self) -> bool:
        if self.client.scheduler_info().get("workers"):
            self.since = None
        elif self.since is None:
            self.since = time.monotonic()
        return self.since is not None and time.monotonic() - self.since > NO_WORKER_SECONDS


def _future_result(client, future, own_cluster: bool):
    """``future.result()``, waiting in steps: a finished task whose result was lost with its worker
    is run again, and with no worker left (``own_cluster``) that would be forever."""
    watch = _NoWorkers(client)
    while True:
        try:
            return future.result(timeout=POLL_SECONDS)
        except TimeoutError:
            if own_cluster and watch.for_too_long():
                future.cancel()
                raise BatchError(
                    f"no Dask worker process for {NO_WORKER_SECONDS:.0f} s (the last one died "
                    "and could not be restarted)"
                ) from None


def _as_completed(client, futures: dict, own_cluster: bool):
    """Yield the futures of ``futures`` as they finish, including ones added to it meanwhile.

    With ``own_cluster`` (a LocalCluster of this run), when no worker has been alive for
    :data:`NO_WORKER_SECONDS` the futures left are cancelled and yielded anyway (their
    ``result()`` raises), so the run ends with those meshes failed instead of hanging.
    """
    from distributed import wait as dask_wait

    seen: set = set()
    watch = _NoWorkers(client)
    while True:
        pending = [f for f in futures if f not in seen]
        if not pending:
            return
        try:
            done, _ = dask_wait(pending, timeout=POLL_SECONDS, return_when="FIRST_COMPLETED")
        except TimeoutError:
            done = set()
        for future in pending:
            if future in done:
                seen.add(future)
                yield future
        if done or not own_cluster:
            watch.since = None
            continue
        if watch.for_too_long():
            for future in pending:
                future.cancel()
            for future in pending:
                seen.add(future)
                yield future


def submission_order(n_files: int, seed: int) -> np.ndarray:
    """(n_files,) int64 order in which meshes are handed to Dask: a seeded permutation.

    Files are sorted by name, so in name order the meshes of one class come together;
    a shuffled order makes the cache of a partial (killed or still running) run a
    roughly even sample of the classes. Results are still reported in file order.
    """
    return np.random.default_rng(seed).permutation(n_files).astype(np.int64)


def write_manifest(cache: Path, root: Path, params: BatchParams, summary: BatchSummary, complete: bool = True) -> None:
    """Write ``manifest.json`` and ``failures.csv`` of a run into the cache folder (atomically).

    During a run (``complete=False``) the manifest lists the meshes finished so far, so the
    cache of a killed or unfinished run can already be used by ``sirf retrieve``.
    """
    manifest = {
        "dataset": str(root),
        "params": asdict(params),
        "params_key": params.key(),
        "complete": bool(complete),
        "wall_seconds": summary.wall_seconds,
        "shapes": [asdict(r) for r in summary.results],
    }
    _write_text_atomic(cache / MANIFEST_NAME, json.dumps(manifest, indent=1))
    rows = [["file", "error", "detail"]] + [[r.file, r.error, r.detail] for r in summary.failed]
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
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BatchError(f"{path}: unreadable manifest ({exc})") from exc
    except OSError as exc:
        raise BatchError(f"{path}: cannot read the manifest ({exc.strerror or exc})") from exc
    return checked_manifest(manifest, path)


def checked_manifest(manifest: object, path: str | os.PathLike = MANIFEST_NAME) -> dict:
    """``manifest`` if it has the structure :func:`write_manifest` gives it; else a :class:`BatchError`.

    A JSON object whose ``shapes`` is a list of objects, each with string ``file``, ``status``
    and ``cache``; ``params`` (if any) an object. Cache names are checked where they are used
    (:func:`confined_entry`).
    """
    if not isinstance(manifest, dict):
        raise BatchError(f"{path}: not a batch manifest (a JSON {type(manifest).__name__}, not an object)")
    shapes = manifest.get("shapes", [])
    if not isinstance(shapes, list):
        raise BatchError(f"{path}: not a batch manifest ('shapes' is a {type(shapes).__name__}, not a list)")
    for k, shape in enumerate(shapes):
        if not isinstance(shape, dict) or not all(
            isinstance(shape.get(f, ""), str) for f in ("file", "status", "cache")
        ):
            raise BatchError(
                f"{path}: not a batch manifest (shape {k} is not an object with string file, status and cache)"
            )
        if not isinstance(shape.get("size", 0), int) or not isinstance(shape.get("sha256", ""), str):
            raise BatchError(f"{path}: not a batch manifest (shape {k} has a malformed size or sha256)")
    if not isinstance(manifest.get("params", {}), dict):
        raise BatchError(f"{path}: not a batch manifest ('params' is not an object)")
    return manifest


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
    return {
        "dataset": "",
        "params": json.loads(rows[0][2]),
        "params_key": key,
        "complete": False,
        "shapes": [asdict(MeshResult(file=f, status="cached", cache=c)) for f, c, _ in rows],
    }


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
WORKER_MALLOC_TRIM = 256 * 2**20
