"""Progress of long engine steps on stderr (tqdm), for every ``sirf`` command.

:func:`progress_bar` returns an engine ``progress(stage, fraction)`` callback that shows one
tqdm bar per stage on stderr. Bars are drawn when stderr is a terminal, or always with
``SIRF_PROGRESS=1`` (``SIRF_PROGRESS=0``: never), so a log file or a test stays clean.
"""

from __future__ import annotations

import os
import sys
import threading
from typing import Callable, Optional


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

    def __init__(self, prefix: str = "") -> None:
        self.prefix = prefix
        self._bar = None
        self._stage: Optional[str] = None
        self._lock = threading.Lock()

    def __call__(self, stage: str, fraction: float) -> None:
        from tqdm import tqdm

        target = int(round(1000 * min(1.0, max(0.0, fraction))))
        with self._lock:
            if self._bar is None:
                self._bar = tqdm(total=1000, desc=f"{self.prefix}{stage}", file=sys.stderr, leave=True,
                                 dynamic_ncols=True,
                                 bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed} elapsed, {remaining} left")
            elif stage != self._stage:
                self._bar.set_description_str(f"{self.prefix}{stage}", refresh=False)
            self._stage = stage
            if target > self._bar.n:
                self._bar.update(target - self._bar.n)
            else:
                self._bar.refresh()

    def close(self) -> None:
        with self._lock:
            if self._bar is not None:
                self._bar.close()
                self._bar = None


def progress_bar(quiet: bool = False, prefix: str = "") -> Optional[Callable[[str, float], None]]:
    """A :class:`ProgressBars` callback, or None when bars are off (see :func:`progress_enabled`)."""
    return ProgressBars(prefix) if progress_enabled(quiet) else None
