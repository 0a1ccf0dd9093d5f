"""Long compute jobs in a worker process, one at a time, with progress, results and Cancel by Qt signal.

The same interface as :class:`~sirf_viewer.gui.worker.TaskRunner` (``submit``, ``cancel``,
``busy``, ``pending``, ``shutdown``, ``job_ended``), but each job runs in a child process (see
:mod:`sirf_viewer.gui.compute_jobs` for why and for the protocol). What is submitted is a
``make_job()`` called on the GUI thread when the job starts (so a queued job sees what the jobs
before it computed), returning a picklable ``job(progress) -> value`` (a ``functools.partial`` of
a module-level function of :mod:`~sirf_viewer.gui.compute_jobs`). Per job:

* a child from the ``forkserver`` (a clean interpreter: safe to start from this threaded Qt
  process) runs :func:`~sirf_viewer.gui.compute_jobs.child_main`;
* a reader thread here waits on the pipe (no GIL held while waiting) and hands every message
  to the GUI thread by a queued signal, where the callbacks run;
* :meth:`ProcessRunner.cancel` sets the job's event (the engine stops at its next progress
  report); a child still running :data:`KILL_AFTER_S` later is killed;
* :meth:`ProcessRunner.shutdown` kills the running child at once. The child also ends by
  itself when this process dies, however it dies (:mod:`~sirf_viewer.engine.parallel.lifeline`).
"""

from __future__ import annotations

import atexit
import itertools
import multiprocessing
import os
import threading
import weakref
from dataclasses import dataclass, field
from typing import Callable, Optional

from PySide6.QtCore import QObject, QTimer, Signal, Slot

from sirf_viewer.engine.parallel import pool

from .compute_jobs import child_main

#: seconds after a cancel before a child that has not stopped is killed
KILL_AFTER_S = 5.0

_LIVE: "weakref.WeakSet[ProcessRunner]" = weakref.WeakSet()


def _context() -> multiprocessing.context.BaseContext:
    if "forkserver" in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("forkserver")
    return multiprocessing.get_context("spawn")


@dataclass
class _Job:
    job_id: int
    make_job: Callable[[], Callable]
    done: Optional[Callable[[object], None]] = None
    error: Optional[Callable[[str], None]] = None
    progress: Optional[Callable[[str, float], None]] = None
    cancelled: Optional[Callable[[], None]] = None
    cancel_requested: bool = False
    process: Optional[multiprocessing.process.BaseProcess] = None
    event: Optional[object] = None
    reader: Optional[threading.Thread] = None
    ended: bool = False
    kill_timer: Optional[QTimer] = field(default=None, repr=False)


class ProcessRunner(QObject):
    """Runs submitted jobs one after another, each in a fresh worker process.

    Parameters
    ----------
    name : str
        Name of the worker processes (shown by ``ps``).
    """

    _message = Signal(int, object)
    job_started = Signal(int)
    job_ended = Signal(int)

    def __init__(self, name: str = "sirf-compute", parent: Optional[QObject] = None) -> None:
        super().__init__(parent)
        self.name = name
        self._ids = itertools.count(1)
        self._queue: list[_Job] = []
        self._running: Optional[_Job] = None
        self._closed = False
        self._message.connect(self._on_message)
        _LIVE.add(self)

    # ------------------------------------------------------------------ API

    def submit(
        self,
        make_job: Callable[[], Callable],
        done: Optional[Callable[[object], None]] = None,
        error: Optional[Callable[[str], None]] = None,
        progress: Optional[Callable[[str, float], None]] = None,
        cancelled: Optional[Callable[[], None]] = None,
    ) -> int:
        """Queue a job: ``make_job()`` (GUI thread, at its start) gives the picklable ``job(progress)``
        a worker process runs; the callbacks run on the GUI thread. Returns the job id."""
        job = _Job(next(self._ids), make_job, done, error, progress, cancelled)
        self._queue.append(job)
        if self._running is None:
            QTimer.singleShot(0, self._start_next)
        return job.job_id

    def cancel(self, job_id: Optional[int] = None) -> None:
        """Stop job ``job_id`` (default: all): a queued one is dropped, a running one stops at its next report."""
        for job in list(self._queue):
            if job_id is None or job.job_id == job_id:
                self._queue.remove(job)
                QTimer.singleShot(0, lambda j=job: self._finish(j, ("cancelled",)))
        job = self._running
        if job is not None and (job_id is None or job.job_id == job_id) and not job.cancel_requested:
            job.cancel_requested = True
            if job.event is not None:
                job.event.set()
            job.kill_timer = QTimer(self)
            job.kill_timer.setSingleShot(True)
            job.kill_timer.timeout.connect(lambda j=job: self._kill(j))
            job.kill_timer.start(int(KILL_AFTER_S * 1000))

    @property
    def busy(self) -> bool:
        """True while a job is queued or running."""
        return self._running is not None or bool(self._queue)

    def pending(self) -> list[int]:
        """Ids of the jobs queued or running."""
        ids = [job.job_id for job in self._queue]
        if self._running is not None:
            ids.insert(0, self._running.job_id)
        return ids

    def worker_pid(self) -> Optional[int]:
        """Process id of the running job's worker (None when no job runs)."""
        job = self._running
        return None if job is None or job.process is None else job.process.pid

    def shutdown(self, wait_ms: int = 2000) -> None:
        """Drop the queue and kill the running worker (on window close / app quit); idempotent."""
        self._closed = True
        self._queue.clear()
        job, self._running = self._running, None
        if job is not None:
            job.done = job.error = job.progress = job.cancelled = None  # nothing calls back into a closing window
            self._kill(job)
            if job.process is not None:
                job.process.join(wait_ms / 1000)
            if job.reader is not None:
                job.reader.join(wait_ms / 1000)

    # ------------------------------------------------------------- running

    @Slot()
    def _start_next(self) -> None:
        if self._running is not None or not self._queue or self._closed:
            return
        job = self._queue.pop(0)
        self._running = job
        context = _context()
        receiver, sender = context.Pipe(duplex=False)
        try:
            job.event = context.Event()
            job.process = context.Process(
                target=child_main,
                args=(sender, job.event, os.getpid(), job.make_job(), pool.default_processes() > 1),
                name=self.name,
            )
            job.process.start()
        except Exception as exc:  # cannot start a process (or pickle the job): the user is told
            sender.close()
            receiver.close()
            message = f"cannot start the worker process: {type(exc).__name__}: {exc}"
            QTimer.singleShot(0, lambda: self._finish(job, ("failed", message)))
            return
        sender.close()  # the child holds the write end: EOF here when it ends
        job.reader = threading.Thread(target=self._read, args=(job, receiver), name=f"{self.name}-reader", daemon=True)
        job.reader.start()
        self.job_started.emit(job.job_id)

    def _read(self, job: _Job, receiver) -> None:
        """Reader thread: every message of the child to the GUI thread, then wait for its exit."""
        try:
            while True:
                try:
                    message = receiver.recv()
                except (EOFError, OSError):  # the child ended without a last word
                    code = None
                    if job.process is not None:
                        job.process.join(KILL_AFTER_S)
                        code = job.process.exitcode
                    self._message.emit(job.job_id, ("eof", code))
                    return
                self._message.emit(job.job_id, message)
                if message[0] != "progress":
                    return
        finally:
            receiver.close()
            if job.process is not None:
                job.process.join(KILL_AFTER_S)

    @Slot(int, object)
    def _on_message(self, job_id: int, message: tuple) -> None:
        job = self._running
        if job is None or job.job_id != job_id or job.ended:
            return
        if message[0] == "progress":
            if job.progress is not None and not job.cancel_requested:
                job.progress(message[1], message[2])
            return
        if message[0] == "eof":
            if job.cancel_requested:
                message = ("cancelled",)
            else:
                message = ("failed", f"the worker process ended without a result (exit status {message[1]})")
        self._finish(job, message)

    def _finish(self, job: _Job, message: tuple) -> None:
        """The job ended (``done`` / ``failed`` / ``cancelled``): call back, start the next one."""
        if job.ended:
            return
        job.ended = True
        if job.kill_timer is not None:
            job.kill_timer.stop()
        if self._running is job:
            self._running = None
        kind = message[0]
        if job.cancel_requested and kind == "done":
            kind = "cancelled"  # the result came in after Cancel: not shown
        if kind == "done" and job.done is not None:
            job.done(message[1])
        elif kind == "failed" and job.error is not None:
            job.error(message[1])
        elif kind == "cancelled" and job.cancelled is not None:
            job.cancelled()
        if not self._closed:
            self.job_ended.emit(job.job_id)
            QTimer.singleShot(0, self._start_next)

    def _kill(self, job: _Job) -> None:
        process = job.process
        if process is not None and process.is_alive():
            try:
                process.kill()
            except (OSError, ValueError, AttributeError):
                pass


@atexit.register
def _kill_all() -> None:
    """No worker outlives the app, even when a window was never shut down."""
    for runner in list(_LIVE):
        job = runner._running
        if job is not None:
            runner._kill(job)
