"""Geodesic distances on a mesh: fast marching (the paper's method) and the heat method.

Both solvers come from potpourri3d; each is built once per mesh and cached in
:class:`GeodesicSolver`. Distances are in the mesh's length units.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Optional

import numpy as np
import potpourri3d as pp3d
import scipy.sparse as sp

from sirf_viewer.engine.geometry.mesh import Mesh, face_edges
from sirf_viewer.engine.geometry.ops import unique_rows

Method = Literal["fmm", "heat"]


@dataclass(eq=False)
class GeodesicSolver:
    """Single-source geodesic distance fields on one mesh, with cached solvers.

    Parameters
    ----------
    mesh : Mesh
    """

    mesh: Mesh
    _fmm: object = field(default=None, repr=False)
    _heat: object = field(default=None, repr=False)
    _graph: Optional[sp.csr_matrix] = field(default=None, repr=False)

    def distance(self, source: int, method: Method = "fmm") -> np.ndarray:
        """(n_vertices,) float64 geodesic distance from vertex ``source`` to every vertex."""
        if method == "fmm":
            if self._fmm is None:
                self._fmm = pp3d.MeshFastMarchingDistanceSolver(self.mesh.vertices, self.mesh.faces)
            return np.asarray(self._fmm.compute_distance([[(int(source), [])]]), dtype=np.float64)
        if method == "heat":
            if self._heat is None:
                self._heat = pp3d.MeshHeatMethodDistanceSolver(self.mesh.vertices, self.mesh.faces)
            return np.asarray(self._heat.compute_distance(int(source)), dtype=np.float64)
        raise ValueError(f"unknown geodesic method {method!r} (use 'fmm' or 'heat')")

    @property
    def edge_graph(self) -> sp.csr_matrix:
        """(n_vertices, n_vertices) sparse symmetric matrix of edge lengths."""
        if self._graph is None:
            self._graph = edge_graph(self.mesh)
        return self._graph


def edge_graph(mesh: Mesh) -> sp.csr_matrix:
    """(n_vertices, n_vertices) CSR matrix of edge lengths, symmetric."""
    E = unique_rows(face_edges(mesh.faces))
    length = np.linalg.norm(mesh.vertices[E[:, 0]] - mesh.vertices[E[:, 1]], axis=1)
    n = mesh.n_vertices
    graph = sp.coo_matrix((np.r_[length, length], (np.r_[E[:, 0], E[:, 1]], np.r_[E[:, 1], E[:, 0]])), shape=(n, n))
    return graph.tocsr()


def geodesic_diameter(solver: GeodesicSolver, start: int = 0, sweeps: int = 3, method: Method = "heat") -> float:
    """Geodesic diameter by repeated double sweep (a lower bound, tight in practice).

    Starts at vertex ``start``, jumps to the farthest vertex ``sweeps`` times and
    returns the largest distance met, in mesh units.
    """
    best, source = 0.0, int(start)
    for _ in range(max(2, sweeps)):
        dist = solver.distance(source, method)
        far = int(np.argmax(dist))
        if dist[far] <= best + 1e-12 * max(best, 1.0):
            break
        best, source = float(dist[far]), far
    return best


def checked_graph(mesh: Mesh, graph: Optional[sp.spmatrix] = None) -> sp.csr_matrix:
    """``graph`` as a float64 CSR edge graph of ``mesh`` (built when None).

    Raises
    ------
    ValueError
        The graph's shape does not match the mesh.
    """
    n = mesh.n_vertices
    if graph is None:
        return edge_graph(mesh)
    if graph.shape != (n, n):
        raise ValueError(f"{mesh.source}: graph has shape {graph.shape}, expected ({n}, {n})")
    if not (sp.isspmatrix_csr(graph) and graph.dtype == np.float64):
        graph = sp.csr_matrix(graph, dtype=np.float64)
    return graph
