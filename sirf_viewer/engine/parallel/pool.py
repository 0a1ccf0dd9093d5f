"""Iso-geodesic rings of many centres in worker processes (potpourri3d holds the GIL).

:func:`~sirf_viewer.engine.rings.compute_rings` loops in Python over the centres, and the fast
marching it calls (potpourri3d) does not release the GIL, so threads do not overlap it. This
module runs that loop in a persistent pool of worker processes instead:

* The pool is started on first use and kept (module level, shared by every thread; shut down
  at exit). Its processes come from a ``forkserver`` (Linux; a fresh interpreter that forks
  the workers, so it is safe to start from a threaded process such as the Qt app), or from
  ``spawn`` where there is no forkserver. Size: the number of usable cores, at most
  :data:`MAX_PROCESSES`.
* Each call splits the centres into contiguous chunks (about :data:`CHUNKS_PER_PROCESS` per
  process, at least :data:`MIN_CHUNK` centres each) and sends every chunk with the cleaned
  mesh's arrays and edge graph. A worker rebuilds the :class:`~.mesh.Mesh` as it is (no second
  cleaning: same vertices, faces and ids) and its :class:`~.patch.PatchIndex` once per mesh
  content (keyed by :attr:`Mesh.content_hash` and a hash of the graph; the last
  :data:`WORKER_CACHE_SIZE` meshes are kept), then runs the same serial loop
  (:func:`~.rings.rings_of_points`). The chunks are put together in order, so the
  :class:`~.rings.RingSet` is bit-identical to the serial one.
* At most ``processes`` chunks of a call are in flight at once; progress is reported as chunks
  finish (and every :data:`POLL_SECONDS` while waiting, so a ``Cancelled`` raised by the
  callback is seen quickly). On ``Cancelled`` the call's queued chunks are cancelled (running
  ones finish in the background, their results dropped) and the exception propagates; the
  pool stays usable.

When processes are used (:func:`processes_for`): an explicit ``processes`` argument, else the
environment variable ``SIRF_RING_PROCESSES`` (``1`` = serial, ``0``/``auto`` = all usable cores up
to :data:`MAX_PROCESSES`), else all usable cores if :func:`use_processes_by_default` was called
(the ``sirf`` command and the app do; plain library use stays serial, since worker processes
import the caller's main script), and only for enough centres to pay off: at least
:data:`MIN_CENTERS_TO_START` to start the pool, :data:`MIN_PARALLEL_CENTERS` once it runs (a
click computes the rings of one point, serially and at once). Never inside a daemonic
process (Dask nanny workers, which cannot have children) nor inside a Dask worker task (the
Dask workers are the parallelism there): serial.
"""

from __future__ import annotations

import atexit
import hashlib
import multiprocessing
import os
import sys
import threading
import warnings
from collections import OrderedDict
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable, Optional, Sequence

import numpy as np
import scipy.sparse as sp

from .mesh import Mesh
from .patch import PatchIndex, patch_index
from .progress import ProgressCallback, report

#: largest pool, whatever the number of cores
MAX_PROCESSES = 8
#: environment variable overriding the number of processes (1 = serial, 0 or "auto" = all cores)
ENV_VAR = "SIRF_RING_PROCESSES"
#: fewest centres sent to a running pool. Measured (benchmarks/bench_rings.py --processes, 2 idle
#: cores, TOSCA cat0 5k, warm pool): 10 centres 0.82x the serial speed, 50 1.35x, 100 1.71x
MIN_PARALLEL_CENTERS = 64
#: fewest centres for which a pool is started: start-up took 0.48 s (forkserver and a worker),
#: what 2 processes save on about 300 centres of a 5k mesh (3.2 ms each serially)
MIN_CENTERS_TO_START = 300
#: fewest mesh vertices for which the AGD is computed in a worker (:func:`start_agd_in_worker`):
#: below, its ~0.1 s of fast marching is not worth the trip
MIN_AGD_VERTICES = 2000
#: chunks per process in one call (progress granularity and load balance)
CHUNKS_PER_PROCESS = 4
#: fewest centres in a chunk (a chunk carries the mesh arrays)
MIN_CHUNK = 16
#: meshes (with their patch index and tracer) each worker keeps
WORKER_CACHE_SIZE = 4
#: seconds between progress calls while waiting for chunks
POLL_SECONDS = 0.25


_DEFAULT_ON = False  # see use_processes_by_default


class RingPoolError(RuntimeError):
    """A ring worker process failed or died; the message names the mesh and the centres."""


class RingPoolWarning(UserWarning):
    """The worker processes could not start: rings are computed serially from then on."""


class _StartFailed(Exception):
    """The pool broke before any chunk ever came back (internal)."""


# --------------------------------------------------------------------------- settings


def use_processes_by_default(enabled: bool = True) -> None:
    """Let ``processes=None`` mean worker processes (all usable cores) in this process.

    Worker processes start from a fresh interpreter that imports the caller's ``__main__``
    module, so a script without an ``if __name__ == "__main__":`` guard would run its top-level
    code again there. So library use stays serial by default, and the entry points whose main
    module is safe to import (the ``sirf`` command, the app, the benchmarks) call this.
    ``SIRF_RING_PROCESSES`` or an explicit ``processes`` argument override it either way.
    """
    global _DEFAULT_ON
    _DEFAULT_ON = bool(enabled)


def default_processes() -> int:
    """Processes to use when none is given: ``SIRF_RING_PROCESSES``, else the usable cores
    (<= MAX_PROCESSES) after :func:`use_processes_by_default`, else 1 (serial).

    Raises
    ------
    ValueError
        ``SIRF_RING_PROCESSES`` is not a non-negative integer or "auto".
    """
    raw = os.environ.get(ENV_VAR, "").strip().lower()
    if raw == "":
        return _usable_cores() if _DEFAULT_ON else 1
    if raw in ("0", "auto"):
        return _usable_cores()
    try:
        value = int(raw)
    except ValueError:
        value = -1
    if value < 0:
        raise ValueError(f"{ENV_VAR}={raw!r}: expected a number of processes >= 1 (1 = serial) or 0/auto")
    return value


def processes_for(n_centers: int, processes: Optional[int] = None) -> int:
    """Worker processes to use for ``n_centers`` centres; 1 means serial, in this process.

    Parameters
    ----------
    n_centers : int
    processes : int, optional
        Wanted processes (>= 1); None: :func:`default_processes`.

    Raises
    ------
    ValueError
        ``processes`` < 1, or a bad ``SIRF_RING_PROCESSES``.
    """
    if processes is not None and (int(processes) != processes or processes < 1):
        raise ValueError(f"processes must be an integer >= 1 (1 = serial), got {processes!r}")
    wanted = min(default_processes() if processes is None else int(processes), MAX_PROCESSES)
    running = _POOL is not None and _POOL_SIZE >= wanted
    fewest = MIN_PARALLEL_CENTERS if running else MIN_CENTERS_TO_START
    if wanted <= 1 or n_centers < max(fewest, 2) or not may_start_processes():
        return 1
    return wanted


def may_start_processes() -> bool:
    """False in a daemonic process (which cannot have children), a ring worker or a Dask worker task."""
    if _IN_WORKER or _DISABLED or multiprocessing.current_process().daemon:
        return False
    distributed = sys.modules.get("distributed")   # only if already imported: a Dask process
    if distributed is not None:
        try:
            distributed.get_worker()
        except Exception:  # ValueError "No worker found" outside a Dask task
            return True
        return False
    return True


def _usable_cores() -> int:
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    return max(1, min(cores, MAX_PROCESSES))


# --------------------------------------------------------------------------- the pool

_POOL: Optional[ProcessPoolExecutor] = None
_POOL_SIZE = 0
_POOL_LOCK = threading.Lock()
_IN_WORKER = False
_EVER_WORKED = False            # a chunk came back from a worker in this process
_DISABLED: Optional[str] = None  # why the workers cannot start here (then always serial)


def _context() -> multiprocessing.context.BaseContext:
    if "forkserver" in multiprocessing.get_all_start_methods():
        context = multiprocessing.get_context("forkserver")
        # the forkserver imports the engine once; every worker forked from it has it loaded
        # (ignored when this process's forkserver already runs)
        context.set_forkserver_preload(["__main__", __name__, f"{__package__}.rings"])
        return context
    return multiprocessing.get_context("spawn")


def _get_pool(processes: int) -> ProcessPoolExecutor:
    """The shared pool, started (or grown to ``processes``) on demand."""
    global _POOL, _POOL_SIZE
    with _POOL_LOCK:
        if _POOL is not None and _POOL_SIZE < processes:
            _POOL.shutdown(wait=False)          # its running chunks finish; new ones go to the bigger pool
            _POOL = None
        if _POOL is None:
            _POOL = ProcessPoolExecutor(max_workers=processes, mp_context=_context(),
                                        initializer=_mark_worker)
            _POOL_SIZE = processes
        return _POOL


def _discard_pool(pool: ProcessPoolExecutor) -> None:
    """Forget a broken pool so the next call starts a fresh one."""
    global _POOL, _POOL_SIZE
    with _POOL_LOCK:
        if _POOL is pool:
            _POOL, _POOL_SIZE = None, 0
    pool.shutdown(wait=False, cancel_futures=True)


def _discard_broken_pool() -> None:
    """Forget the shared pool if it is broken (a worker died)."""
    with _POOL_LOCK:
        pool = _POOL
    if pool is not None and getattr(pool, "_broken", False):
        _discard_pool(pool)


def _disable(reason: str) -> None:
    """No worker processes in this process from now on (they broke before doing any work)."""
    global _DISABLED
    _DISABLED = reason
    warnings.warn(RingPoolWarning(
        f"the ring worker processes could not start ({reason}); rings are computed serially from now "
        "on. A script that computes rings must keep its top-level code under "
        f"`if __name__ == \"__main__\":` (the workers import it); {ENV_VAR}=1 skips the workers"), stacklevel=4)


def shutdown_pool() -> None:
    """Stop the worker processes (queued chunks are cancelled); the next parallel call starts a new pool."""
    global _POOL, _POOL_SIZE
    with _POOL_LOCK:
        pool, _POOL, _POOL_SIZE = _POOL, None, 0
    if pool is not None:
        pool.shutdown(wait=True, cancel_futures=True)


def pool_size() -> int:
    """Processes of the running pool (0 when none runs)."""
    return _POOL_SIZE


atexit.register(shutdown_pool)


# --------------------------------------------------------------------------- parent side


def compute_rings_parallel(mesh: Mesh, centers: Sequence[int] | np.ndarray | int, radius: float,
                           params=None, graph: Optional[sp.csr_matrix] = None, start_angle: float = 0.0,
                           progress: Optional[ProgressCallback] = None,
                           processes: Optional[int] = None):
    """:func:`~.rings.compute_rings` in worker processes, whatever the number of centres.

    Parameters are those of :func:`~.rings.compute_rings`; ``processes`` (>= 1, default
    :func:`default_processes`) is the number of workers used (even 1: one worker process).
    Use ``compute_rings`` itself to choose between serial and parallel automatically.

    Returns
    -------
    RingSet
        Bit-identical to the serial result.

    Raises
    ------
    ValueError
        Bad centre ids, radius, angle or ``processes``.
    RingPoolError
        A worker failed or died.
    """
    from .rings import RingParams, checked_ring_inputs

    params = params if params is not None else RingParams()
    if processes is not None and (int(processes) != processes or processes < 1):
        raise ValueError(f"processes must be an integer >= 1, got {processes!r}")
    centers, radii = checked_ring_inputs(mesh, centers, radius, params, start_angle)
    index = patch_index(mesh, graph)
    workers = min(default_processes() if processes is None else int(processes), MAX_PROCESSES)
    return rings_in_workers(mesh, index, centers, radii, int(params.n_samples), start_angle, progress,
                            max(1, workers))


def rings_in_workers(mesh: Mesh, index: PatchIndex, centers: np.ndarray, radii: np.ndarray, n_samples: int,
                     start_angle: float, progress: Optional[ProgressCallback], processes: int):
    """The rings of validated centres, computed in ``processes`` worker processes.

    Parameters
    ----------
    mesh : Mesh
    index : PatchIndex
        ``patch_index(mesh, graph)``; its graph is sent to the workers.
    centers : (n_points,) int64
        Valid cleaned vertex ids.
    radii : (n_rings,) float64
        Ring distances, mesh units.
    n_samples : int
    start_angle : float
        Radians.
    progress : ProgressCallback, optional
        ``progress("rings", fraction)``; may raise ``Cancelled``.
    processes : int
        Chunks in flight at once (the pool has at least this many processes).

    Returns
    -------
    RingSet
    """
    from .rings import RingSet, empty_ring_arrays, rings_of_points

    n = int(centers.size)
    positions, faces, bary, status = empty_ring_arrays(n, radii.size, n_samples)
    report(progress, "rings", 0.0)
    if n:
        chunks = _chunks(n, processes)
        key, payload = _mesh_key(mesh, index.graph), _mesh_payload(mesh, index.graph)
        try:
            _run_chunks(mesh, centers, chunks, (key, payload, radii, n_samples, start_angle),
                        (positions, faces, bary, status), progress, processes)
        except _StartFailed as exc:
            _disable(str(exc))
            positions, faces, bary, status = rings_of_points(mesh, index, centers, radii, n_samples,
                                                             start_angle, progress)
    report(progress, "rings", 1.0)
    return RingSet(centers, radii, positions, faces, bary, status)


def graph_distances_in_workers(mesh: Mesh, graph: sp.csr_matrix, points: np.ndarray,
                               progress: Optional[ProgressCallback] = None, processes: Optional[int] = None,
                               stage: str = "matching") -> Optional[np.ndarray]:
    """(n, n) float64 edge-graph (Dijkstra) distances among ``points``, computed in the pool.

    scipy's Dijkstra holds the GIL, so the two shapes of a pair do not overlap in threads; here
    the sources are split over the worker processes (the same pool and mesh cache as the
    rings). Returns None when processes are not to be used (:func:`processes_for`), so the
    caller runs it in-process; the rows are exactly ``dijkstra(graph, indices=points)[:, points]``.
    """
    points = np.asarray(points, dtype=np.int64)
    wanted = processes_for(int(points.size), processes)
    if wanted <= 1:
        return None
    out = np.empty((points.size, points.size))
    key, payload = _mesh_key(mesh, graph), _mesh_payload(mesh, graph)
    try:
        _run_chunks(mesh, points, _chunks(int(points.size), wanted), (key, payload, points), (out,),
                    progress, wanted, worker=_worker_graph_distances, stage=stage)
    except _StartFailed as exc:
        _disable(str(exc))
        return None
    return out


def start_agd_in_worker(mesh: Mesh, graph: sp.csr_matrix, n_sources: int, seed: int, method: str,
                        weighting: str, processes: Optional[int] = None) -> Optional[Future]:
    """Start :func:`~.agd.average_geodesic_distance` of ``mesh`` in a worker process.

    potpourri3d's fast marching holds the GIL, so the AGD of one shape (64 whole-mesh fields)
    stalls every other Python thread: the other shape of a pair, and this shape's SDF. Run in a
    worker it overlaps them. The worker rebuilds the mesh from the same arrays (and keeps it for
    the rings), so the result is bit-identical to the in-process one.

    Returns None for meshes of fewer than :data:`MIN_AGD_VERTICES` vertices or when processes
    are not to be used (:func:`start_call`); the caller then computes it in-process. Collect
    the result with :func:`agd_result`.
    """
    if mesh.n_vertices < MIN_AGD_VERTICES:
        return None
    return start_call(_worker_agd, _mesh_key(mesh, graph), _mesh_payload(mesh, graph), int(n_sources), int(seed),
                      str(method), str(weighting), processes=processes)


def agd_result(future: Future, mesh: Mesh, progress: Optional[ProgressCallback] = None) -> Optional[np.ndarray]:
    """(n_vertices,) float64 AGD from :func:`start_agd_in_worker`; None if the pool failed to start.

    Waits as :func:`call_result` does (stage ``"AGD"``).
    """
    try:
        return call_result(future, f"{mesh.source}: average geodesic distance", progress, "AGD")
    except _StartFailed as exc:
        _disable(str(exc))
        return None


def start_call(function: Callable, *args, processes: Optional[int] = None) -> Optional[Future]:
    """Start ``function(*args)`` (a module-level function, picklable arguments) in a worker process.

    For single long calls that hold the GIL and would stall the other shape's thread (the
    shift-invert Lanczos of the eigenpairs: ARPACK's reverse-communication loop runs in
    Python). Returns None when processes are not to be used (as :func:`processes_for` decides
    for a big job) or the pool cannot start: the caller then calls ``function`` itself. Collect
    the result with :func:`call_result` (or use :func:`call_in_worker`, which does both).
    """
    wanted = processes_for(MIN_CENTERS_TO_START, processes)
    if wanted <= 1:
        return None
    try:
        return _submit(getattr(function, "__name__", "job"), wanted, function, *args)
    except _StartFailed as exc:
        _disable(str(exc))
        return None


def call_result(future: Future, what: str, progress: Optional[ProgressCallback] = None,
                stage: str = "eigenpairs") -> Any:
    """The value of a :func:`start_call` job, waiting; ``what`` names it in errors.

    Calls ``progress(stage, 0.1)`` every :data:`POLL_SECONDS` so that a ``Cancelled`` raised
    by the callback is seen. Raises :class:`RingPoolError` when the worker failed or died
    (``_StartFailed`` when no worker of this process ever worked).
    """
    global _EVER_WORKED
    try:
        while not wait([future], timeout=POLL_SECONDS)[0]:
            report(progress, stage, 0.1)
    except BaseException:        # Cancelled by the callback: the job goes, or finishes unread
        future.cancel()
        raise
    try:
        value = future.result()
    except BrokenProcessPool as exc:
        _discard_broken_pool()
        if not _EVER_WORKED:
            raise _StartFailed(str(exc)) from exc
        raise RingPoolError(f"{what}: a worker process died ({exc}); {ENV_VAR}=1 computes in this "
                            "process") from exc
    except Exception as exc:
        raise RingPoolError(f"{what}: failed in a worker process: {type(exc).__name__}: {exc}") from exc
    _EVER_WORKED = True
    return value


def call_in_worker(function: Callable, *args, what: str, progress: Optional[ProgressCallback] = None,
                   stage: str = "eigenpairs", processes: Optional[int] = None) -> Any:
    """``function(*args)`` in a worker process when processes are in use, else in this one.

    The value is the same either way (the worker runs the same code on the same arrays). A
    pool that cannot start falls back to this process (as the rings do). ``what`` names the
    job in errors; ``progress`` and ``stage`` as in :func:`call_result`.
    """
    future = start_call(function, *args, processes=processes)
    if future is None:
        return function(*args)
    try:
        return call_result(future, what, progress, stage)
    except _StartFailed as exc:
        _disable(str(exc))
        return function(*args)


def _chunks(n: int, processes: int) -> list[tuple[int, int]]:
    """Contiguous ``(start, stop)`` ranges of the centres."""
    count = max(1, min(processes * CHUNKS_PER_PROCESS, -(-n // MIN_CHUNK)))
    bounds = np.linspace(0, n, count + 1).round().astype(int)
    return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]


def _run_chunks(mesh: Mesh, centers: np.ndarray, chunks: list[tuple[int, int]], shared: tuple,
                outputs: tuple, progress: Optional[ProgressCallback], in_flight: int,
                worker=None, stage: str = "rings") -> None:
    """Submit the chunks (at most ``in_flight`` at once), copy each result into ``outputs`` in place.

    ``worker(key, payload, centers_chunk, *rest)`` runs in the pool (default: the rings of a
    chunk) and returns one array per output."""
    worker = worker or _worker_rings
    running: dict[Future, tuple[int, int]] = {}
    waiting = list(reversed(chunks))
    done_centres = 0
    try:
        while waiting or running:
            while waiting and len(running) < in_flight:
                start, stop = waiting.pop()
                running[_submit(mesh.source, in_flight, worker, shared[0], shared[1], centers[start:stop],
                                *shared[2:])] = (start, stop)
            finished, _ = wait(list(running), timeout=POLL_SECONDS, return_when=FIRST_COMPLETED)
            for future in finished:
                start, stop = running.pop(future)
                result = _chunk_result(future, mesh, centers[start:stop], stage)
                for out, part in zip(outputs, result):
                    out[start:stop] = part
                done_centres += stop - start
            report(progress, stage, done_centres / centers.size)
    except BaseException:
        for future in running:   # queued chunks go; running ones finish in the background
            future.cancel()
        raise


def _submit(what: str, processes: int, function: Callable, *args) -> Future:
    """``function(*args)`` to the shared pool (fetched anew: another thread may have grown it meanwhile).

    Raises ``_StartFailed`` when the pool broke before any job of this process worked, else
    :class:`RingPoolError` naming ``what``.
    """
    for attempt in range(2):
        pool = _get_pool(processes)
        try:
            return pool.submit(function, *args)
        except BrokenProcessPool as exc:
            _discard_pool(pool)
            if not _EVER_WORKED:
                raise _StartFailed(str(exc)) from exc
            raise RingPoolError(f"{what}: the worker pool is broken ({exc}); the next call starts a new "
                                f"one ({ENV_VAR}=1 computes in this process)") from exc
        except RuntimeError:    # shut down by another thread (grown, or at exit): once more
            if attempt:
                raise
    raise AssertionError("unreachable")


def _chunk_result(future: Future, mesh: Mesh, centers: np.ndarray, stage: str = "rings") -> tuple:
    """The arrays of one chunk, or a :class:`RingPoolError` naming what failed."""
    what = "rings" if stage == "rings" else "point distances"
    where = f"{mesh.source}: {what} of centres {int(centers[0])}..{int(centers[-1])} ({centers.size} points)"
    global _EVER_WORKED
    try:
        result = future.result()
        _EVER_WORKED = True
        return result
    except BrokenProcessPool as exc:
        _discard_broken_pool()
        if not _EVER_WORKED:
            raise _StartFailed(str(exc)) from exc
        raise RingPoolError(f"{where}: a worker process died ({exc}). If this runs from a script, "
                            "its top-level code must be under `if __name__ == \"__main__\":`; "
                            f"{ENV_VAR}=1 computes rings serially") from exc
    except Exception as exc:
        raise RingPoolError(f"{where}: failed in a worker process: {type(exc).__name__}: {exc}") from exc


def _mesh_key(mesh: Mesh, graph: sp.csr_matrix) -> str:
    """Content hash of the mesh and of the exact edge graph the rings use."""
    digest = hashlib.sha256(mesh.content_hash.encode())
    for part in (graph.data, graph.indices, graph.indptr):
        digest.update(np.ascontiguousarray(part).tobytes())
    return digest.hexdigest()[:24]


def _mesh_payload(mesh: Mesh, graph: sp.csr_matrix) -> dict:
    """What a worker needs to rebuild ``mesh`` and its patch index exactly."""
    return {"vertices": mesh.vertices, "faces": mesh.faces, "original_ids": mesh.original_ids,
            "n_original": mesh.n_original, "source": mesh.source, "repairs": mesh.repairs,
            "graph": (graph.data, graph.indices, graph.indptr, graph.shape)}


# --------------------------------------------------------------------------- worker side

_WORKER_MESHES: "OrderedDict[str, tuple[Mesh, PatchIndex]]" = OrderedDict()


def _mark_worker() -> None:
    global _IN_WORKER
    _IN_WORKER = True


def _worker_mesh(key: str, payload: dict) -> tuple[Mesh, PatchIndex]:
    """The mesh and patch index of ``key``, rebuilt from ``payload`` on first use in this worker."""
    cached = _WORKER_MESHES.get(key)
    if cached is not None:
        _WORKER_MESHES.move_to_end(key)
        return cached
    mesh = Mesh(payload["vertices"], payload["faces"], payload["original_ids"], int(payload["n_original"]),
                payload["source"], tuple(payload["repairs"]))    # already cleaned: rebuilt as it is
    data, indices, indptr, shape = payload["graph"]
    graph = sp.csr_matrix((data, indices, indptr), shape=shape)
    entry = (mesh, patch_index(mesh, graph))
    _WORKER_MESHES[key] = entry
    while len(_WORKER_MESHES) > WORKER_CACHE_SIZE:
        _WORKER_MESHES.popitem(last=False)
    return entry


def _worker_rings(key: str, payload: dict, centers: np.ndarray, radii: np.ndarray, n_samples: int,
                  start_angle: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rings of one chunk of centres (runs in a worker process)."""
    from .rings import rings_of_points

    mesh, index = _worker_mesh(key, payload)
    return rings_of_points(mesh, index, centers, radii, n_samples, start_angle)


def _worker_graph_distances(key: str, payload: dict, sources: np.ndarray,
                            targets: np.ndarray) -> tuple[np.ndarray]:
    """Dijkstra rows of one chunk of sources at ``targets`` (runs in a worker process)."""
    from scipy.sparse.csgraph import dijkstra

    _, index = _worker_mesh(key, payload)
    return (dijkstra(index.graph, indices=sources)[:, targets],)


def _worker_agd(key: str, payload: dict, n_sources: int, seed: int, method: str, weighting: str) -> np.ndarray:
    """Average geodesic distance of the whole mesh (runs in a worker process)."""
    from .agd import average_geodesic_distance
    from .geodesic import GeodesicSolver

    mesh, _ = _worker_mesh(key, payload)
    return average_geodesic_distance(mesh, GeodesicSolver(mesh), n_sources, seed, method=method,
                                     weighting=weighting)


def worker_cpu_seconds() -> float:
    """CPU seconds (user + system) used so far by the running pool's processes (Linux ``/proc``; NaN elsewhere).

    For benchmarks: ``time.process_time()`` of the parent does not include its workers.
    """
    pool = _POOL
    processes = dict(getattr(pool, "_processes", None) or {}) if pool is not None else {}
    total = 0.0
    try:
        ticks = os.sysconf("SC_CLK_TCK")
        for pid in processes:
            with open(f"/proc/{pid}/stat") as handle:
                fields = handle.read().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / ticks
    except (OSError, ValueError, AttributeError):
        return float("nan")
    return total
