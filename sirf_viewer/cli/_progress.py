"""Progress of long engine steps on stderr (tqdm), for every ``sirf`` command.

:func:`progress_bar` returns an engine ``progress(stage, fraction)`` callback that shows one
tqdm bar per stage on stderr. Bars are drawn when stderr is a terminal, or always with
``SIRF_PROGRESS=1`` (``SIRF_PROGRESS=0``: never), so a log file or a test stays clean.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
from typing import Iterator, Optional


def progress_enabled(quiet: bool = False) -> bool:
    """Whether to draw bars: not ``quiet``; ``SIRF_PROGRESS`` 1/0 decides, else stderr is a terminal."""
    if quiet:
        return False
    forced = os.environ.get("SIRF_PROGRESS", "").strip()
    if forced in ("0", "1"):
        return forced == "1"
    return bool(getattr(sys.stderr, "isatty", lambda: False)())


class ProgressBars:
    """A ``progress(stage, fraction)`` callback drawing a tqdm bar on stderr.

    The engine's fraction is of the whole call (its sub-steps are mapped onto parts of
    [0, 1]); the bar shows the furthest fraction reported and the name of the stage running.
    Thread-safe: the engine reports from worker threads (the two shapes of a match at once).
    Use one instance per engine call.
    """

    #: seconds between redraws while the engine reports nothing (a long eigenpair solve): the
    #: elapsed time keeps moving, so a user sees the command is alive
    TICK = 1.0

    def __init__(self, prefix: str = "") -> None:
        self.prefix = prefix
        self._bar = None
        self._stage: Optional[str] = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._ticker: Optional[threading.Thread] = None

    def _tick(self) -> None:
        while not self._stop.wait(self.TICK):
            with self._lock:
                if self._bar is not None:
                    self._bar.refresh()

    def __call__(self, stage: str, fraction: float) -> None:
        from tqdm import tqdm

        target = int(round(1000 * min(1.0, max(0.0, fraction))))
        with self._lock:
            if self._bar is None:
                self._bar = tqdm(
                    total=1000,
                    desc=f"{self.prefix}{stage}",
                    file=sys.stderr,
                    leave=True,
                    dynamic_ncols=True,
                    bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed} elapsed, {remaining} left",
                )
                self._ticker = threading.Thread(target=self._tick, name="progress-tick", daemon=True)
                self._ticker.start()
            elif stage != self._stage:
                self._bar.set_description_str(f"{self.prefix}{stage}", refresh=False)
            self._stage = stage
            if target > self._bar.n:
                self._bar.update(target - self._bar.n)
            else:
                self._bar.refresh()

    def close(self) -> None:
        self._stop.set()
        if self._ticker is not None:
            self._ticker.join()
            self._ticker = None
        with self._lock:
            if self._bar is not None:
                self._bar.close()
                self._bar = None


@contextlib.contextmanager
def progress_bar(quiet: bool = False, prefix: str = "") -> Iterator[Optional[ProgressBars]]:
    """A :class:`ProgressBars` callback for one engine call (closed on exit), or None when bars
    are off (see :func:`progress_enabled`)::

        with progress_bar() as bars:
            shape.ring_descriptors(centers, params, progress=bars)
    """
    bars = ProgressBars(prefix) if progress_enabled(quiet) else None
    try:
        yield bars
    finally:
        if bars is not None:
            bars.close()
