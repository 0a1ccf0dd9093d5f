"""Benchmark meshes: a TOSCA 5k mesh subdivided to about 20k or 80k vertices.

Midpoint subdivision (pymeshlab ``meshing_surface_subdivision_midpoint``, every edge split:
threshold 0) keeps the surface exactly as it is (same geodesics, same diameter) and multiplies
the vertex count by about 4 per iteration; Loop subdivision smooths it a little.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from sirf_viewer.engine.geometry.mesh import Mesh, load_mesh, mesh_from_arrays

SHARED = Path(os.environ.get("SIRF_SHARED", Path(__file__).resolve().parents[2] / "shared"))
TOSCA_5K = SHARED / "data" / "tosca_isometric_5k" / "vtx_5k"


def subdivide_arrays(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One midpoint subdivision of ``(n, 3)`` vertices and ``(m, 3)`` faces: every triangle into four
    (vertices: n + n_edges; the surface, its geodesics and the original vertex ids unchanged)."""
    edges = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    uniq, inv = np.unique(edges, axis=0, return_inverse=True)
    inv = inv.reshape(3, -1).T + len(V)
    V = np.vstack([V, V[uniq].mean(axis=1)])
    a, b, c = F.T
    ab, bc, ca = inv.T
    return V, np.vstack([np.c_[a, ab, ca], np.c_[b, bc, ab], np.c_[c, ca, bc], np.c_[ab, bc, ca]])


def subdivide(mesh: Mesh, iterations: int, method: str = "midpoint") -> Mesh:
    """``mesh`` subdivided ``iterations`` times (each about x4 vertices); method 'midpoint' or 'loop'."""
    if iterations <= 0:
        return mesh
    import pymeshlab

    filters = {"midpoint": "meshing_surface_subdivision_midpoint", "loop": "meshing_surface_subdivision_loop"}
    if method not in filters:
        raise ValueError(f"unknown subdivision method {method!r} (use 'midpoint' or 'loop')")
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(mesh.vertices, mesh.faces))
    getattr(ms, filters[method])(iterations=int(iterations), threshold=pymeshlab.PercentageValue(0.0))
    out = ms.current_mesh()
    V = np.asarray(out.vertex_matrix(), dtype=np.float64)
    F = np.asarray(out.face_matrix(), dtype=np.int64)
    return mesh_from_arrays(V, F, source=f"{mesh.source} ({method} x{iterations})")


def subdivided_mesh(path: str | os.PathLike, target_vertices: int, method: str = "midpoint") -> Mesh:
    """Load ``path`` and subdivide it until it has about ``target_vertices`` vertices.

    The number of iterations is the power of 4 nearest to ``target_vertices / n_vertices``
    (a 5k mesh gives ~20k after 1 and ~80k after 2).
    """
    mesh = load_mesh(path)
    iterations = max(0, int(round(math.log(max(target_vertices, 1) / mesh.n_vertices, 4))))
    return subdivide(mesh, iterations, method)


def tosca_path(name: str) -> Path:
    """Path of a TOSCA 5k shape, e.g. ``tosca_path("cat0")``."""
    return TOSCA_5K / f"{name}.off"
