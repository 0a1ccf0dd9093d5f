"""Progress of long engine steps on stderr (tqdm), for every ``sirf`` command.

:func:`progress_bar` returns an engine ``progress(stage, fraction)`` callback that shows one
tqdm bar per stage on stderr. Bars are drawn when stderr is a terminal, or always with
``SIRF_PROGRESS=1`` (``SIRF_PROGRESS=0``: never), so a log file or a test stays clean.
"""

from __future__ import annotations

import os
import sys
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
    """A ``progress(stage, fraction)`` callback drawing one tqdm bar per stage on stderr."""

    def __init__(self, prefix: str = "") -> None:
        self.prefix = prefix
        self._bar = None
        self._stage: Optional[str] = None

    def __call__(self, stage: str, fraction: float) -> None:
        from tqdm import tqdm

        if stage != self._stage:
            self.close()
            self._stage = stage
            self._bar = tqdm(total=1000, desc=f"{self.prefix}{stage}", file=sys.stderr, leave=True,
                             bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed} elapsed, {remaining} left",
                             dynamic_ncols=True)
        target = int(round(1000 * min(1.0, max(0.0, fraction))))
        if self._bar is not None and target > self._bar.n:
            self._bar.update(target - self._bar.n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
            self._stage = None


def progress_bar(quiet: bool = False, prefix: str = "") -> Optional[Callable[[str, float], None]]:
    """A :class:`ProgressBars` callback, or None when bars are off (see :func:`progress_enabled`)."""
    return ProgressBars(prefix) if progress_enabled(quiet) else None
