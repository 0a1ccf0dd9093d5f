"""A persistent pool of worker processes for calls that hold the GIL (generic: it knows no mesh).

potpourri3d's fast marching, scipy's Dijkstra and ARPACK's Lanczos loop hold the GIL, so
threads do not overlap them. Callers send module-level functions and picklable arguments:

* The pool is started on first use and kept (module level, shared by every thread; shut down
  at exit). Its processes come from a ``forkserver`` (Linux; a fresh interpreter that forks
  the workers, so it is safe to start from a threaded process such as the Qt app), or from
  ``spawn`` where there is no forkserver. Size: the number of usable cores, at most
  :data:`MAX_PROCESSES`. Modules named with :func:`preload` are imported once by the
  forkserver, so every worker has them loaded.
* :func:`run_chunks` splits a list of items into contiguous chunks (about
  :data:`CHUNKS_PER_PROCESS` per process, at least :data:`MIN_CHUNK` items each,
  :func:`chunk_bounds`), keeps at most ``in_flight`` chunks running, copies every result into
  the caller's arrays in order (so results are bit-identical to a serial loop) and reports
  progress as chunks finish (and every :data:`POLL_SECONDS` while waiting, so a ``Cancelled``
  raised by the callback is seen quickly). On ``Cancelled`` the queued chunks are cancelled
  (running ones finish in the background, their results dropped); the pool stays usable.
* :func:`start_call` / :func:`call_result` / :func:`call_in_worker` run one long call.

When processes are used (:func:`processes_for`): an explicit ``processes`` argument, else the
environment variable ``SIRF_RING_PROCESSES`` (``1`` = serial, ``0``/``auto`` = all usable cores up
to :data:`MAX_PROCESSES`), else all usable cores if :func:`use_processes_by_default` was called
(the ``sirf`` command and the app do; plain library use stays serial, since worker processes
import the caller's main script), and only for enough items to pay off: at least
:data:`MIN_CENTERS_TO_START` to start the pool, :data:`MIN_PARALLEL_CENTERS` once it runs.
Never inside a daemonic process (Dask nanny workers, which cannot have children) nor inside a
Dask worker task (the Dask workers are the parallelism there): serial. A pool that cannot start
raises :class:`PoolStartFailed` once; the caller computes in-process and the pool stays off.
"""

from __future__ import annotations

import atexit
import multiprocessing
import os
import sys
import threading
import warnings
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Callable, Optional, TypeVar

import numpy as np

from sirf_viewer.engine.parallel.lifeline import kill_executor, watch_parent
from sirf_viewer.engine.progress import ProgressCallback, report

T = TypeVar("T")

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
#: chunks per process in one call (progress granularity and load balance)
CHUNKS_PER_PROCESS = 4
#: fewest centres in a chunk (a chunk carries the mesh arrays)
MIN_CHUNK = 16
#: seconds between progress calls while waiting for chunks
POLL_SECONDS = 0.25


_DEFAULT_ON = False  # see use_processes_by_default


class PoolError(RuntimeError):
    """A worker process failed or died; the message names the job (mesh, items)."""


class PoolWarning(UserWarning):
    """The worker processes could not start: work is computed in this process from then on."""


class PoolStartFailed(Exception):
    """The pool broke before any job of this process came back (the caller computes in-process)."""


# --------------------------------------------------------------------------- settings


def stay_serial(reason: str) -> None:
    """No worker processes in this process from now on, whatever ``SIRF_RING_PROCESSES`` says.

    For processes that are themselves one of several parallel jobs (``evaluate_pairs`` with
    ``jobs > 1``): their own pool would only oversubscribe the cores.
    """
    global _DISABLED
    _DISABLED = str(reason)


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
    distributed = sys.modules.get("distributed")  # only if already imported: a Dask process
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
_PRELOAD: list[str] = []  # modules the forkserver imports (see preload)
_EVER_WORKED = False  # a chunk came back from a worker in this process
_DISABLED: Optional[str] = None  # why the workers cannot start here (then always serial)


def _context() -> multiprocessing.context.BaseContext:
    if "forkserver" in multiprocessing.get_all_start_methods():
        context = multiprocessing.get_context("forkserver")
        # the forkserver imports the engine once; every worker forked from it has it loaded
        # (ignored when this process's forkserver already runs)
        context.set_forkserver_preload(["__main__", __name__, *_PRELOAD])
        return context
    return multiprocessing.get_context("spawn")


def preload(module: str) -> None:
    """Have the forkserver import ``module`` (a module of job functions) before forking workers.

    Takes effect for a forkserver started after the call (modules of job functions call it
    at import)."""
    if module not in _PRELOAD:
        _PRELOAD.append(module)


def _get_pool(processes: int) -> ProcessPoolExecutor:
    """The shared pool, started (or grown to ``processes``) on demand."""
    global _POOL, _POOL_SIZE
    with _POOL_LOCK:
        if _POOL is not None and _POOL_SIZE < processes:
            _POOL.shutdown(wait=False)  # its running chunks finish; new ones go to the bigger pool
            _POOL = None
        if _POOL is None:
            _POOL = ProcessPoolExecutor(
                max_workers=processes, mp_context=_context(), initializer=_mark_worker, initargs=(os.getpid(),)
            )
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


def disable(reason: str) -> None:
    """No worker processes in this process from now on (they broke before doing any work)."""
    global _DISABLED
    _DISABLED = reason
    warnings.warn(
        PoolWarning(
            f"the worker processes could not start ({reason}); rings and other long steps are computed "
            "serially from now on. A script that uses them must keep its top-level code under "
            f'`if __name__ == "__main__":` (the workers import it); {ENV_VAR}=1 skips the workers'
        ),
        stacklevel=4,
    )


def shutdown_pool() -> None:
    """Stop the worker processes (queued chunks are cancelled); the next parallel call starts a new pool."""
    global _POOL, _POOL_SIZE
    with _POOL_LOCK:
        pool, _POOL, _POOL_SIZE = _POOL, None, 0
    if pool is not None:
        pool.shutdown(wait=True, cancel_futures=True)


def kill_pool() -> None:
    """Kill the worker processes at once, without waiting (for a process about to exit on a signal)."""
    global _POOL, _POOL_SIZE
    with _POOL_LOCK:
        pool, _POOL, _POOL_SIZE = _POOL, None, 0
    if pool is not None:
        kill_executor(pool)


def pool_size() -> int:
    """Processes of the running pool (0 when none runs)."""
    return _POOL_SIZE


atexit.register(shutdown_pool)


# --------------------------------------------------------------------------- parent side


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
    except PoolStartFailed as exc:
        disable(str(exc))
        return None


def call_result(
    future: "Future[T]", what: str, progress: Optional[ProgressCallback] = None, stage: str = "eigenpairs"
) -> T:
    """The value of a :func:`start_call` job, waiting; ``what`` names it in errors.

    Calls ``progress(stage, 0.1)`` every :data:`POLL_SECONDS` so that a ``Cancelled`` raised
    by the callback is seen. Raises :class:`PoolError` when the worker failed or died
    (``PoolStartFailed`` when no worker of this process ever worked).
    """
    global _EVER_WORKED
    try:
        while not wait([future], timeout=POLL_SECONDS)[0]:
            report(progress, stage, 0.1)
    except BaseException:  # Cancelled by the callback: the job goes, or finishes unread
        future.cancel()
        raise
    try:
        value = future.result()
    except BrokenProcessPool as exc:
        _discard_broken_pool()
        if not _EVER_WORKED:
            raise PoolStartFailed(str(exc)) from exc
        raise PoolError(f"{what}: a worker process died ({exc}); {ENV_VAR}=1 computes in this process") from exc
    except Exception as exc:
        raise PoolError(f"{what}: failed in a worker process: {type(exc).__name__}: {exc}") from exc
    _EVER_WORKED = True
    return value


def call_in_worker(
    function: Callable[..., T],
    *args,
    what: str,
    progress: Optional[ProgressCallback] = None,
    stage: str = "eigenpairs",
    processes: Optional[int] = None,
) -> T:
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
    except PoolStartFailed as exc:
        disable(str(exc))
        return function(*args)


def chunk_bounds(n: int, processes: int) -> list[tuple[int, int]]:
    """Contiguous ``(start, stop)`` ranges splitting ``n`` items for ``processes`` workers."""
    count = max(1, min(processes * CHUNKS_PER_PROCESS, -(-n // MIN_CHUNK)))
    bounds = np.linspace(0, n, count + 1).round().astype(int)
    return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]


def run_chunks(
    function: Callable,
    lead: tuple,
    items: np.ndarray,
    tail: tuple,
    outputs: tuple,
    *,
    in_flight: int,
    what: str,
    noun: str,
    progress: Optional[ProgressCallback] = None,
    stage: str = "rings",
) -> None:
    """``function(*lead, items[start:stop], *tail)`` for every chunk of ``items``, in the pool.

    Parameters
    ----------
    function : callable
        A module-level function; returns one array per output, each with ``stop - start`` rows.
    lead, tail : tuple
        Picklable arguments before and after the chunk of items.
    items : (n_items,) ndarray
        What is split (centres, sources...), :func:`chunk_bounds` of ``in_flight`` processes.
    outputs : tuple of ndarray
        Filled in place: ``out[start:stop] = part``.
    in_flight : int
        Chunks running at once (the pool has at least this many processes).
    what, noun : str
        Name the job in errors: ``"{what}: {noun} of centres a..b (n points)"``.
    progress : ProgressCallback, optional
        ``progress(stage, fraction)`` as chunks finish; may raise ``Cancelled``.

    Raises
    ------
    PoolStartFailed
        The pool broke before any job of this process came back (call :func:`disable` and
        compute in-process).
    PoolError
        A worker failed or died.
    """
    running: dict[Future, tuple[int, int]] = {}
    waiting = list(reversed(chunk_bounds(int(items.size), in_flight)))
    done_items = 0
    try:
        while waiting or running:
            while waiting and len(running) < in_flight:
                start, stop = waiting.pop()
                running[_submit(what, in_flight, function, *lead, items[start:stop], *tail)] = (start, stop)
            finished, _ = wait(list(running), timeout=POLL_SECONDS, return_when=FIRST_COMPLETED)
            for future in finished:
                start, stop = running.pop(future)
                chunk = items[start:stop]
                where = f"{what}: {noun} of centres {int(chunk[0])}..{int(chunk[-1])} ({chunk.size} points)"
                for out, part in zip(outputs, _chunk_result(future, where)):
                    out[start:stop] = part
                done_items += stop - start
            report(progress, stage, done_items / items.size)
    except BaseException:
        for future in running:  # queued chunks go; running ones finish in the background
            future.cancel()
        raise


def _submit(what: str, processes: int, function: Callable, *args) -> Future:
    """``function(*args)`` to the shared pool (fetched anew: another thread may have grown it meanwhile).

    Raises ``PoolStartFailed`` when the pool broke before any job of this process worked, else
    :class:`PoolError` naming ``what``.
    """
    for attempt in range(2):
        pool = _get_pool(processes)
        try:
            return pool.submit(function, *args)
        except BrokenProcessPool as exc:
            _discard_pool(pool)
            if not _EVER_WORKED:
                raise PoolStartFailed(str(exc)) from exc
            raise PoolError(
                f"{what}: the worker pool is broken ({exc}); the next call starts a new "
                f"one ({ENV_VAR}=1 computes in this process)"
            ) from exc
        except RuntimeError:  # shut down by another thread (grown, or at exit): once more
            if attempt:
                raise
    raise AssertionError("unreachable")


def _chunk_result(future: Future, where: str) -> tuple:
    """The arrays of one chunk, or a :class:`PoolError` naming ``where`` it failed."""
    global _EVER_WORKED
    try:
        result = future.result()
        _EVER_WORKED = True
        return result
    except BrokenProcessPool as exc:
        _discard_broken_pool()
        if not _EVER_WORKED:
            raise PoolStartFailed(str(exc)) from exc
        raise PoolError(
            f"{where}: a worker process died ({exc}). If this runs from a script, "
            'its top-level code must be under `if __name__ == "__main__":`; '
            f"{ENV_VAR}=1 computes in this process"
        ) from exc
    except Exception as exc:
        raise PoolError(f"{where}: failed in a worker process: {type(exc).__name__}: {exc}") from exc


# --------------------------------------------------------------------------- worker side


def _mark_worker(parent_pid: Optional[int] = None) -> None:
    """Worker initializer: no pool of its own, and it dies with ``parent_pid`` (:mod:`.lifeline`)."""
    global _IN_WORKER
    _IN_WORKER = True
    if parent_pid is not None:
        watch_parent(parent_pid)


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
