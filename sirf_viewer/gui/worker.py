"""Background engine work: a QThread with a QObject worker that runs jobs one at a time.

A job is a plain callable ``fn(progress) -> result``. Its ``progress(stage, fraction)``
callback forwards progress to the GUI by signal (throttled) and raises
:class:`~sirf_viewer.engine.progress.Cancelled` once :meth:`TaskRunner.cancel` was
called, so the engine stops at its next report. Results, errors and cancellations
come back by queued signals and the callbacks given to :meth:`TaskRunner.submit`
run on the GUI thread: only the GUI thread ever touches a plotter.
"""

from __future__ import annotations

import threading
import time
import traceback
from dataclasses import dataclass
from typing import Callable, Optional

from PySide6.QtCore import QObject, QThread, Signal, Slot

from sirf_viewer.engine.progress import Cancelled

Job = Callable[[Callable[[str, float], None]], object]


@dataclass
class _Callbacks:
    done: Optional[Callable[[object], None]]
    error: Optional[Callable[[str], None]]
    progress: Optional[Callable[[str, float], None]]
    cancelled: Optional[Callable[[], None]]
    cancel_event: threading.Event


class _Worker(QObject):
    """Lives in the worker thread; runs the jobs it receives through :attr:`TaskRunner._request`."""

    progressed = Signal(int, str, float)
    finished = Signal(int, object)
    failed = Signal(int, str)
    cancelled = Signal(int)

    def __init__(self, events: dict) -> None:
        super().__init__()
        self._events = events

    @Slot(int, object)
    def run(self, job_id: int, fn: Job) -> None:
        event: threading.Event = self._events.get(job_id) or threading.Event()
        last = [0.0, ""]

        def progress(stage: str, fraction: float) -> None:
            if event.is_set():
                raise Cancelled(stage)
            now = time.monotonic()
            if stage != last[1] or fraction >= 1.0 or now - last[0] > 0.05:
                last[0], last[1] = now, stage
                self.progressed.emit(job_id, str(stage), float(fraction))

        if event.is_set():
            self.cancelled.emit(job_id)
            return
        try:
            result = fn(progress)
        except Cancelled:
            self.cancelled.emit(job_id)
        except Exception as exc:  # any engine error is shown to the user, never kills the app
            message = str(exc) or type(exc).__name__
            if not isinstance(exc, ValueError):
                message = f"{type(exc).__name__}: {message}\n\n{traceback.format_exc(limit=6)}"
            self.failed.emit(job_id, message)
        else:
            self.finished.emit(job_id, result)


class TaskRunner(QObject):
    """One background thread running submitted jobs in order.

    Parameters
    ----------
    name : str
        Thread name (shown in debuggers).
    """

    _request = Signal(int, object)
    job_started = Signal(int)
    job_ended = Signal(int)

    def __init__(self, name: str = "sirf-worker", parent: Optional[QObject] = None) -> None:
        super().__init__(parent)
        self._events: dict[int, threading.Event] = {}
        self._callbacks: dict[int, _Callbacks] = {}
        self._next_id = 0
        self._thread = QThread()
        self._thread.setObjectName(name)
        self._worker = _Worker(self._events)
        self._worker.moveToThread(self._thread)
        self._request.connect(self._worker.run)
        self._worker.progressed.connect(self._on_progress)
        self._worker.finished.connect(self._on_finished)
        self._worker.failed.connect(self._on_failed)
        self._worker.cancelled.connect(self._on_cancelled)
        self._thread.start()

    # ------------------------------------------------------------------ API

    def submit(self, fn: Job, done=None, error=None, progress=None, cancelled=None) -> int:
        """Queue ``fn(progress)``; the callbacks run on the GUI thread. Returns the job id."""
        self._next_id += 1
        job_id = self._next_id
        event = threading.Event()
        self._events[job_id] = event
        self._callbacks[job_id] = _Callbacks(done, error, progress, cancelled, event)
        self._request.emit(job_id, fn)
        return job_id

    def cancel(self, job_id: Optional[int] = None) -> None:
        """Ask job ``job_id`` (default: every pending or running job) to stop at its next progress report."""
        ids = [job_id] if job_id is not None else list(self._events)
        for key in ids:
            if key in self._events:
                self._events[key].set()

    @property
    def busy(self) -> bool:
        """True while a job is queued or running."""
        return bool(self._callbacks)

    def pending(self) -> list[int]:
        """Ids of the jobs queued or running."""
        return sorted(self._callbacks)

    @property
    def running(self) -> bool:
        """True until :meth:`shutdown` stopped the thread."""
        return self._thread.isRunning()

    def shutdown(self, wait_ms: int = 10000) -> None:
        """Cancel everything, stop the thread and wait for it (call on window close / app quit).

        A job stops at its next progress report; one stuck in a single long library call for
        more than ``wait_ms`` is terminated so the application can exit.
        """
        self.cancel()
        self._callbacks.clear()  # nothing may call back into a closing window
        self._thread.quit()
        if not self._thread.wait(wait_ms):
            self._thread.terminate()
            self._thread.wait(1000)

    # -------------------------------------------------------------- signals

    def _pop(self, job_id: int) -> Optional[_Callbacks]:
        self._events.pop(job_id, None)
        return self._callbacks.pop(job_id, None)

    @Slot(int, str, float)
    def _on_progress(self, job_id: int, stage: str, fraction: float) -> None:
        cb = self._callbacks.get(job_id)
        if cb is not None and cb.progress is not None and not cb.cancel_event.is_set():
            cb.progress(stage, fraction)

    @Slot(int, object)
    def _on_finished(self, job_id: int, result: object) -> None:
        cb = self._pop(job_id)
        if cb is not None and cb.done is not None:
            cb.done(result)
        self.job_ended.emit(job_id)

    @Slot(int, str)
    def _on_failed(self, job_id: int, message: str) -> None:
        cb = self._pop(job_id)
        if cb is not None and cb.error is not None:
            cb.error(message)
        self.job_ended.emit(job_id)

    @Slot(int)
    def _on_cancelled(self, job_id: int) -> None:
        cb = self._pop(job_id)
        if cb is not None and cb.cancelled is not None:
            cb.cancelled()
        self.job_ended.emit(job_id)
