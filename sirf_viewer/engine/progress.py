"""Progress reporting and cancellation shared by every long engine step.

Every long step takes ``progress: ProgressCallback | None``. The engine calls
``progress(stage, fraction)`` with a short stage name and a fraction in
[0, 1]. A client cancels by raising :class:`Cancelled` from inside the
callback; the engine lets it propagate and leaves no partial result behind.
"""

from __future__ import annotations

from typing import Callable, Optional

ProgressCallback = Callable[[str, float], None]


class Cancelled(Exception):
    """Raised (by a progress callback) to stop a long engine step."""


def report(progress: Optional[ProgressCallback], stage: str, fraction: float) -> None:
    """Call ``progress(stage, fraction)`` if a callback was given.

    Parameters
    ----------
    progress : callable or None
        The client's callback; it may raise :class:`Cancelled`.
    stage : str
        Short human-readable name of the running stage ("rings", "coding", ...).
    fraction : float
        Completed fraction of the stage, clipped to [0, 1].
    """
    if progress is not None:
        progress(stage, min(1.0, max(0.0, float(fraction))))


def substage(progress: Optional[ProgressCallback], start: float, stop: float) -> Optional[ProgressCallback]:
    """A callback that maps a sub-step's [0, 1] onto [start, stop] of its parent."""
    if progress is None:
        return None

    def mapped(stage: str, fraction: float) -> None:
        progress(stage, start + (stop - start) * fraction)

    return mapped
