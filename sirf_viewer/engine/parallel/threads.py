"""Threads of this process: the BLAS thread count and the coding threads.

The one place that sets how many BLAS threads run (through threadpoolctl) and how many
threads sparse coding uses. Worker processes are :mod:`~sirf_viewer.engine.parallel.pool`.
"""

from __future__ import annotations

import os
import threading
from contextlib import contextmanager
from typing import Iterator, Optional

import threadpoolctl
from threadpoolctl import ThreadpoolController

#: environment variable fixing the coding threads (:func:`default_threads`)
THREADS_ENV_VAR = "SIRF_THREADS"
#: most coding threads when none are asked for
MAX_DEFAULT_THREADS = 4

_DEFAULT_THREADS: Optional[int] = None  # set_default_threads
_BLAS_LOCK = threading.Lock()
_BLAS_DEPTH = 0
_BLAS_LIMITS: Optional[object] = None  # threadpoolctl limiter of the outermost block


def blas_thread_counts() -> list[int]:
    """Threads of every BLAS library loaded in this process (empty when none is)."""
    return [int(info["num_threads"]) for info in ThreadpoolController().select(user_api="blas").info()]


@contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Run the block with every loaded BLAS on one thread.

    The per-frequency products of sparse coding are small; a multi-threaded OpenBLAS spins
    its threads on them and costs 4-5x the CPU time. Our own threads give the parallelism
    instead, and one BLAS thread keeps the arithmetic (and so the results) the same wherever
    the block runs. The setting is process-wide, so uses may nest and overlap in several
    threads: the first entry saves the thread counts and the last exit restores them.
    """
    global _BLAS_DEPTH, _BLAS_LIMITS
    with _BLAS_LOCK:
        if _BLAS_DEPTH == 0:  # a new controller: it sees every BLAS loaded by now (scipy's too)
            _take_blas_control()
            _BLAS_LIMITS = ThreadpoolController().limit(limits=1, user_api="blas")
        _BLAS_DEPTH += 1
    try:
        yield
    finally:
        with _BLAS_LOCK:
            _BLAS_DEPTH -= 1
            if _BLAS_DEPTH == 0 and _BLAS_LIMITS is not None:
                _take_blas_control()
                _BLAS_LIMITS.restore_original_limits()
                _BLAS_LIMITS = None


def _take_blas_control() -> None:
    """Let this thread set OpenBLAS's process-wide thread count.

    threadpoolctl lets only the first thread that set a pthreads OpenBLAS change it again
    (others silently do nothing); here every change is made under ``_BLAS_LOCK``, by whichever
    thread enters first or leaves last, so the ownership is handed over explicitly.
    """
    clear = getattr(getattr(threadpoolctl, "OpenBLASController", None), "clear_controlling_thread", None)
    if clear is not None:
        clear(force=True)


def set_default_threads(n_threads: Optional[int]) -> None:
    """Fix the coding threads of this process (None: back to ``SIRF_THREADS`` / the CPU count)."""
    global _DEFAULT_THREADS
    if n_threads is not None and int(n_threads) < 1:
        raise ValueError(f"n_threads must be at least 1, got {n_threads}")
    _DEFAULT_THREADS = None if n_threads is None else int(n_threads)


def default_threads() -> int:
    """Worker threads for coding: :func:`set_default_threads`, else env ``SIRF_THREADS``, else the
    CPU count, at most 4."""
    if _DEFAULT_THREADS is not None:
        return _DEFAULT_THREADS
    env = os.environ.get(THREADS_ENV_VAR)
    if env:
        return max(1, int(env))
    return max(1, min(MAX_DEFAULT_THREADS, os.cpu_count() or 1))


#: malloc arenas allowed by :func:`limit_malloc_arenas` (glibc's default is 8 per core)
MALLOC_ARENAS = 2
_M_ARENA_MAX = -8  # glibc's mallopt parameter number


def limit_malloc_arenas(n_arenas: int = MALLOC_ARENAS) -> bool:
    """Cap glibc's malloc arenas for this process (call it before threads start); True if set.

    Every thread that allocates gets an arena of its own (up to 8 per core), and memory freed in
    one stays there: with the two shape threads, the coding threads and the search threads, a
    5k ``sirf match --method refined`` peaked at 939 MB in the parent process, 770 MB with 2
    arenas (docs/speed.md), at the same CPU time and with the same map. A ``MALLOC_ARENA_MAX``
    in the environment is left to glibc; elsewhere than glibc nothing is done.
    """
    if os.environ.get("MALLOC_ARENA_MAX"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        return bool(libc.mallopt(_M_ARENA_MAX, int(n_arenas)))
    except (OSError, AttributeError):
        return False
