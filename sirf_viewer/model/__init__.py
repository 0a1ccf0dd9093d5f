"""The viewer's state without Qt or pyvista: :class:`ViewerModel` and its events (napari's pattern)."""

from .events import EmitterGroup, Event, EventEmitter
from .viewer_model import (
    CORRESPONDENCE,
    RANGE_MODES,
    REPRESENTATIONS,
    SIDES,
    MatchState,
    RingSettings,
    Shading,
    ShapeState,
    ViewerModel,
)

__all__ = [
    "CORRESPONDENCE",
    "RANGE_MODES",
    "REPRESENTATIONS",
    "SIDES",
    "EmitterGroup",
    "Event",
    "EventEmitter",
    "MatchState",
    "RingSettings",
    "Shading",
    "ShapeState",
    "ViewerModel",
]
