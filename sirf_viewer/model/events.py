"""A minimal event system in the style of napari's ``EmitterGroup`` (no Qt).

``model.events.selection.connect(callback)``; the model calls ``model.events.selection(key="A")``
and every callback receives an :class:`Event` with ``type`` and the keyword arguments as
attributes. Callbacks run synchronously, in connection order, on the caller's thread.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

Callback = Callable[["Event"], object]


class Event:
    """What happened: ``type`` (the emitter's name) and the emitter's keyword arguments as attributes."""

    def __init__(self, type: str, **kwargs: Any) -> None:
        self.type = type
        self.__dict__.update(kwargs)

    def __repr__(self) -> str:
        fields = ", ".join(f"{k}={v!r}" for k, v in self.__dict__.items() if k != "type")
        return f"Event({self.type}{', ' if fields else ''}{fields})"


class EventEmitter:
    """One kind of event; call it to emit."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._callbacks: list[Callback] = []

    def connect(self, callback: Callback) -> Callback:
        """Call ``callback(event)`` on every emission (returns it, so it can decorate)."""
        if callback not in self._callbacks:
            self._callbacks.append(callback)
        return callback

    def disconnect(self, callback: Callback | None = None) -> None:
        """Stop calling ``callback`` (None: every callback)."""
        if callback is None:
            self._callbacks.clear()
        elif callback in self._callbacks:
            self._callbacks.remove(callback)

    def __call__(self, **kwargs: Any) -> Event:
        event = Event(self.name, **kwargs)
        for callback in list(self._callbacks):
            callback(event)
        return event


class EmitterGroup:
    """Named emitters as attributes: ``EmitterGroup("shape", "selection").selection``."""

    def __init__(self, *names: str) -> None:
        self.names = tuple(names)
        for name in names:
            setattr(self, name, EventEmitter(name))

    def disconnect_all(self) -> None:
        for name in self.names:
            getattr(self, name).disconnect()
