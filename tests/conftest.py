"""Shared fixtures: small synthetic meshes and the optional ../shared data."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("SIRF_SHARED", REPO_ROOT.parent / "shared"))
TOSCA = SHARED / "data" / "tosca_isometric_5k"
ASSETS = REPO_ROOT / "sirf_viewer" / "assets"


def pytest_collection_modifyitems(items: list) -> None:
    """Tests that read ../shared/data (through ``tosca_dir``) carry the ``shared`` marker."""
    for item in items:
        if "tosca_dir" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.shared)


@pytest.fixture(scope="session")
def tosca_dir() -> Path:
    """The TOSCA 5k folder of ../shared; the test is skipped when it is absent."""
    if not (TOSCA / "vtx_5k").is_dir():
        pytest.skip("../shared/data/tosca_isometric_5k is absent")
    return TOSCA


def icosphere(subdivisions: int = 4, radius: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(V, F) of an icosphere: 10 * 4**subdivisions + 2 vertices."""
    t = (1.0 + 5**0.5) / 2.0
    V = np.array(
        [
            [-1, t, 0],
            [1, t, 0],
            [-1, -t, 0],
            [1, -t, 0],
            [0, -1, t],
            [0, 1, t],
            [0, -1, -t],
            [0, 1, -t],
            [t, 0, -1],
            [t, 0, 1],
            [-t, 0, -1],
            [-t, 0, 1],
        ],
        float,
    )
    F = np.array(
        [
            [0, 11, 5],
            [0, 5, 1],
            [0, 1, 7],
            [0, 7, 10],
            [0, 10, 11],
            [1, 5, 9],
            [5, 11, 4],
            [11, 10, 2],
            [10, 7, 6],
            [7, 1, 8],
            [3, 9, 4],
            [3, 4, 2],
            [3, 2, 6],
            [3, 6, 8],
            [3, 8, 9],
            [4, 9, 5],
            [2, 4, 11],
            [6, 2, 10],
            [8, 6, 7],
            [9, 8, 1],
        ]
    )
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    for _ in range(subdivisions):
        edges = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        inv = inv.reshape(3, -1).T + len(V)
        mids = V[uniq].mean(axis=1)
        V = np.vstack([V, mids / np.linalg.norm(mids, axis=1, keepdims=True)])
        a, b, c = F.T
        ab, bc, ca = inv.T
        F = np.vstack([np.c_[a, ab, ca], np.c_[b, bc, ab], np.c_[c, ca, bc], np.c_[ab, bc, ca]])
    return V * radius, F.astype(np.int64)


@pytest.fixture(scope="session")
def sphere_arrays() -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere with 2562 vertices."""
    return icosphere(4)
