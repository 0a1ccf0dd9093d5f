"""Atomic ``.npz`` writing shared by the shape cache (engine.api) and ``sirf batch`` (engine.retrieval)."""

from __future__ import annotations

import os
import uuid
from pathlib import Path

import numpy as np

#: name prefix of a file being written; a crashed writer leaves only such files behind
TEMP_PREFIX = ".tmp-"


def write_npz_atomic(path: str | os.PathLike, arrays: dict) -> None:
    """Write ``arrays`` to ``path`` (.npz) under a temporary name in the same folder, then rename.

    The temporary file is ``<TEMP_PREFIX><path stem>-<8 hex>.npz``; it is flushed to disk before
    it is renamed over ``path``, and removed if anything fails.
    """
    path = Path(path)
    tmp = path.with_name(f"{TEMP_PREFIX}{path.stem}-{uuid.uuid4().hex[:8]}.npz")
    try:
        with open(tmp, "wb") as handle:
            np.savez(handle, **arrays)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
