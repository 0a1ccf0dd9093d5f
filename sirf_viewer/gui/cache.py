"""Result cache for the viewer: in memory, and on disk so a re-opened pair is instant.

Keys are built from ``Mesh.content_hash`` values and the parameters of the step,
so a different file with the same content hits the same entry and any change of
settings misses. Entries are pickled; an unreadable entry is treated as a miss.
"""

from __future__ import annotations

import hashlib
import os
import pickle
from typing import Any, Optional


def cache_key(*parts: Any) -> str:
    """A 32-character hex key from ``repr`` of the parts (hashes, parameter tuples, names).

    The engine's pipeline and coding versions are part of every key, so results made by an
    older engine are never served after an upgrade.
    """
    from sirf_viewer.engine.matching.pipeline import PIPELINE_VERSION
    from sirf_viewer.engine.coding.sisc import CODING_VERSION

    versioned = (("pipeline", PIPELINE_VERSION), ("coding", CODING_VERSION)) + parts
    return hashlib.sha256(repr(versioned).encode("utf-8")).hexdigest()[:32]


class ResultCache:
    """Memory + optional disk cache.

    Parameters
    ----------
    folder : str or None
        Directory for pickled entries; ``None`` keeps everything in memory only.
    """

    def __init__(self, folder: Optional[str] = None) -> None:
        self.folder = folder
        self._memory: dict[str, Any] = {}
        if folder:
            os.makedirs(folder, exist_ok=True)

    def _path(self, key: str) -> Optional[str]:
        return os.path.join(self.folder, f"{key}.pkl") if self.folder else None

    def get(self, key: str) -> Optional[Any]:
        """The stored value or None."""
        if key in self._memory:
            return self._memory[key]
        path = self._path(key)
        if path and os.path.isfile(path):
            try:
                with open(path, "rb") as handle:
                    value = pickle.load(handle)
            except Exception:  # a stale or partial entry is a miss
                return None
            self._memory[key] = value
            return value
        return None

    def put(self, key: str, value: Any) -> None:
        """Store ``value`` (on disk too when a folder is set; written atomically)."""
        self._memory[key] = value
        path = self._path(key)
        if not path:
            return
        tmp = f"{path}.{os.getpid()}.tmp"
        try:
            with open(tmp, "wb") as handle:
                pickle.dump(value, handle, protocol=pickle.HIGHEST_PROTOCOL)
            os.replace(tmp, path)
        except Exception:  # unpicklable or disk full: keep the memory entry only
            if os.path.exists(tmp):
                os.remove(tmp)

    def __contains__(self, key: str) -> bool:
        return self.get(key) is not None
