"""Whole-process measurements for benchmarks: CPU seconds and peak memory of a process tree.

``time.process_time()`` and ``ru_maxrss`` see one process; the engine runs rings, point
distances, the AGD and the eigenpairs in worker processes (a forkserver and its children), so
a benchmark that reports only the parent under-counts both. :class:`TreeMonitor` samples a
process and all its descendants (``psutil``) every ``interval`` seconds:

* CPU: the sum over every process seen of its last user + system seconds (a process that ends
  between two samples loses at most ``interval`` of CPU).
* memory: the peak of the summed RSS of the tree. Pages shared between processes (a forked
  worker's copy of the interpreter) are counted once per process, so this is an upper bound
  of what the tree holds. With ``pss=True`` also the peak summed PSS (proportional set size:
  a page shared by k processes counts 1/k in each), which is what the tree really holds;
  reading it costs a few milliseconds per process and sample.
"""

from __future__ import annotations

import os
import subprocess
import threading
import time
from dataclasses import dataclass
from typing import Optional, Sequence

import psutil


class TreeMonitor:
    """Samples CPU seconds and summed RSS of process ``pid`` and its descendants.

    Use as a context manager (starts and stops the sampling thread). ``cpu()`` and
    ``take_peak()`` may be called at any time (stage boundaries).
    """

    def __init__(self, pid: Optional[int] = None, interval: float = 0.02, pss: bool = False) -> None:
        self.root = psutil.Process(pid or os.getpid())
        self.interval = float(interval)
        self.pss = bool(pss)
        self._peak_pss = 0
        self._cpu: dict[int, float] = {}
        self._lock = threading.Lock()
        self._peak = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="tree-monitor", daemon=True)

    def __enter__(self) -> "TreeMonitor":
        self.sample()
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            self.sample()

    def sample(self) -> int:
        """Read the tree once; returns its summed RSS in bytes (0 when the root has gone)."""
        try:
            procs = [self.root] + self.root.children(recursive=True)
        except psutil.NoSuchProcess:
            return 0
        rss = pss = 0
        with self._lock:
            for proc in procs:
                try:
                    with proc.oneshot():
                        times = proc.cpu_times()
                        rss += proc.memory_info().rss
                        if self.pss:
                            pss += proc.memory_full_info().pss
                        key = (proc.pid, proc.create_time())
                except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
                    continue
                self._cpu[key] = times.user + times.system
            self._peak = max(self._peak, rss)
            self._peak_pss = max(self._peak_pss, pss)
        return rss

    def cpu(self) -> float:
        """CPU seconds (user + system) of every process of the tree seen so far."""
        self.sample()
        with self._lock:
            return float(sum(self._cpu.values()))

    def take_peak(self) -> float:
        """Peak summed RSS (MB) since the last call, then restart the peak from the current RSS."""
        now = self.sample()
        with self._lock:
            peak, self._peak = self._peak, now
        return peak / 2**20

    @property
    def peak_mb(self) -> float:
        """Peak summed RSS (MB) since the last :meth:`take_peak` (or the start)."""
        with self._lock:
            return self._peak / 2**20

    @property
    def peak_pss_mb(self) -> float:
        """Peak summed PSS (MB) since the start (0 unless ``pss=True``)."""
        with self._lock:
            return self._peak_pss / 2**20


@dataclass
class RunFigures:
    """One command run to its end: wall seconds, CPU seconds and peak RSS of its whole tree."""

    wall: float
    cpu: float
    peak_mb: float
    peak_pss_mb: float
    returncode: int
    stdout: str
    stderr: str


def run_measured(
    command: Sequence[str], env: Optional[dict] = None, interval: float = 0.05, cwd: Optional[str] = None
) -> RunFigures:
    """Run ``command`` and measure its whole process tree (wall, CPU, peak summed RSS).

    The CPU is the larger of the sampled tree CPU and the kernel's ``RUSAGE_CHILDREN`` account
    of the reaped child (which includes the descendants it waited for).
    """
    before = os.times()
    clock = time.perf_counter()
    proc = subprocess.Popen(list(command), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=cwd)
    monitor = TreeMonitor(proc.pid, interval, pss=True)
    with monitor:
        out, err = proc.communicate()
    wall = time.perf_counter() - clock
    after = os.times()
    reaped = (after.children_user - before.children_user) + (after.children_system - before.children_system)
    return RunFigures(wall, max(reaped, monitor.cpu()), monitor.peak_mb, monitor.peak_pss_mb, proc.returncode, out, err)
