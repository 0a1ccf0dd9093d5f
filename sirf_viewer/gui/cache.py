"""Result cache for the viewer: in memory, and on disk so a re-opened pair is instant.

Keys are built from ``Mesh.content_hash`` values and the parameters of the step,
so a different file with the same content hits the same entry and any change of
settings misses.

Nothing is ever unpickled. An entry on disk is one ``<key>.npz`` file read with
``allow_pickle=False``: its arrays, plus a JSON description (member ``__json__``) of how
they fit together. Values that can be stored: numpy arrays (not of dtype object), numbers,
strings, None, lists, tuples and dicts with string keys of those, and dataclasses of the
engine (``sirf_viewer.engine.*``, rebuilt through their constructor from the stored fields).
Anything else stays in memory only. An unreadable, foreign or tampered entry (a planted
pickle, a ``.npz`` with object arrays, a class outside the engine) is a miss.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import io
import json
import os
import tempfile
from typing import Any, Optional

import numpy as np

ENGINE_PACKAGE = "sirf_viewer.engine."
_JSON_MEMBER = "__json__"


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
        Directory for ``.npz`` entries; ``None`` keeps everything in memory only.
    """

    def __init__(self, folder: Optional[str] = None) -> None:
        self.folder = folder
        self._memory: dict[str, Any] = {}
        if folder:
            os.makedirs(folder, exist_ok=True)

    def _path(self, key: str) -> Optional[str]:
        if not self.folder or not all(c in "0123456789abcdef" for c in key) or not key:
            return None  # keys are hex digests: nothing else names a file
        return os.path.join(self.folder, f"{key}.npz")

    def get(self, key: str) -> Optional[Any]:
        """The stored value or None."""
        if key in self._memory:
            return self._memory[key]
        path = self._path(key)
        if path and os.path.isfile(path):
            try:
                value = load_entry(path)
            except Exception:  # a stale, partial or foreign entry is a miss
                return None
            self._memory[key] = value
            return value
        return None

    def put(self, key: str, value: Any) -> None:
        """Store ``value`` (on disk too when a folder is set and the value can be stored; atomically)."""
        self._memory[key] = value
        path = self._path(key)
        if not path:
            return
        try:
            data = encode_entry(value)
        except (TypeError, ValueError):  # a value this cache does not store on disk: memory only
            return
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".npz", dir=self.folder)
        try:
            with os.fdopen(fd, "wb") as handle:
                handle.write(data)
            os.replace(tmp, path)
        except OSError:  # disk full, read-only: keep the memory entry only
            pass
        finally:
            if os.path.exists(tmp):
                os.remove(tmp)

    def __contains__(self, key: str) -> bool:
        return self.get(key) is not None


def encode_entry(value: Any) -> bytes:
    """The ``.npz`` bytes of ``value`` (see the module docstring); TypeError for what cannot be stored."""
    arrays: dict[str, np.ndarray] = {}
    tree = _encode(value, arrays)
    arrays[_JSON_MEMBER] = np.array(json.dumps(tree))
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def load_entry(path: str) -> Any:
    """The value stored in one ``.npz`` entry; ValueError (or an I/O error) when it is not one."""
    with np.load(path, allow_pickle=False) as data:
        if not hasattr(data, "files") or _JSON_MEMBER not in data.files:
            raise ValueError(f"{path}: not a result cache entry")
        tree = json.loads(str(data[_JSON_MEMBER]))
        arrays = {name: data[name] for name in data.files if name != _JSON_MEMBER}
    return _decode(tree, arrays)


def _encode(value: Any, arrays: dict) -> Any:
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (int, float)):
        return value
    if isinstance(value, np.generic):
        return _encode(value.item(), arrays)
    if isinstance(value, np.ndarray):
        if value.dtype.hasobject:
            raise TypeError("object arrays are not stored")
        name = f"a{len(arrays)}"
        arrays[name] = value
        return {"array": name}
    if isinstance(value, (list, tuple)):
        return {"tuple" if isinstance(value, tuple) else "list": [_encode(v, arrays) for v in value]}
    if isinstance(value, dict):
        if not all(isinstance(k, str) for k in value):
            raise TypeError("only dicts with string keys are stored")
        return {"dict": {k: _encode(v, arrays) for k, v in value.items()}}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        cls = type(value)
        if not cls.__module__.startswith(ENGINE_PACKAGE):
            raise TypeError(f"{cls.__qualname__} is not an engine dataclass")
        fields = {f.name: _encode(getattr(value, f.name), arrays) for f in dataclasses.fields(value) if f.init}
        return {"dataclass": f"{cls.__module__}:{cls.__qualname__}", "fields": fields}
    raise TypeError(f"{type(value).__name__} values are not stored on disk")


def _decode(tree: Any, arrays: dict) -> Any:
    if tree is None or isinstance(tree, (bool, int, float, str)):
        return tree
    if not isinstance(tree, dict) or len(tree) not in (1, 2):
        raise ValueError("malformed cache entry")
    if "array" in tree:
        return arrays[tree["array"]]
    if "list" in tree:
        return [_decode(v, arrays) for v in tree["list"]]
    if "tuple" in tree:
        return tuple(_decode(v, arrays) for v in tree["tuple"])
    if "dict" in tree:
        return {str(k): _decode(v, arrays) for k, v in tree["dict"].items()}
    if "dataclass" in tree:
        module_name, _, qualname = str(tree["dataclass"]).partition(":")
        if not module_name.startswith(ENGINE_PACKAGE) or "." in qualname or not qualname:
            raise ValueError(f"class {tree['dataclass']!r} is not an engine dataclass")
        cls = getattr(importlib.import_module(module_name), qualname, None)
        if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
            raise ValueError(f"{tree['dataclass']!r} is not a dataclass")
        return cls(**{str(k): _decode(v, arrays) for k, v in tree["fields"].items()})
    raise ValueError("malformed cache entry")
