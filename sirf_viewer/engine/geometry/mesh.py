"""Triangle meshes: loading, validation, cleaning and content hashing.

A :class:`Mesh` is the cleaned, single-component, manifold triangle mesh that
every other engine step works on. It remembers which vertex of the user's file
each cleaned vertex came from (``original_ids``), so results can always be
reported in the user's vertex ids.
"""

from __future__ import annotations

import hashlib
import os
import warnings
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from sirf_viewer.engine.geometry.ops import face_areas

SUPPORTED_SUFFIXES = (".off", ".obj", ".ply", ".stl")


class MeshError(ValueError):
    """A mesh file cannot be used; the message names the file and the problem."""


class MeshWarning(UserWarning):
    """A mesh was repaired on load (faces or vertices removed)."""


@dataclass(frozen=True, eq=False)
class Mesh:
    """A cleaned triangle mesh.

    Attributes
    ----------
    vertices : (n_vertices, 3) float64
        Vertex positions (units of the file).
    faces : (n_faces, 3) int64
        Vertex indices of each triangle.
    original_ids : (n_vertices,) int64
        For each vertex, its 0-based id in the file as given.
    n_original : int
        Number of vertices in the file as given.
    source : str
        Path of the file, or a short name for meshes made in memory.
    repairs : tuple of str
        One line for each repair made on load (empty when none).
    """

    vertices: np.ndarray
    faces: np.ndarray
    original_ids: np.ndarray
    n_original: int
    source: str = "<memory>"
    repairs: tuple[str, ...] = ()
    _hash: list = field(default_factory=list, repr=False, compare=False)

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def content_hash(self) -> str:
        """SHA-256 (hex, 20 characters) of the cleaned vertices and faces: a cache key."""
        if not self._hash:
            digest = hashlib.sha256()
            digest.update(np.ascontiguousarray(self.vertices, dtype="<f8").tobytes())
            digest.update(np.ascontiguousarray(self.faces, dtype="<i8").tobytes())
            self._hash.append(digest.hexdigest()[:20])
        return self._hash[0]

    def original_to_clean(self) -> np.ndarray:
        """(n_original,) int64: cleaned id of each file vertex, -1 where it was removed."""
        lookup = np.full(self.n_original, -1, dtype=np.int64)
        lookup[self.original_ids] = np.arange(self.n_vertices)
        return lookup

    def clean_ids(self, file_ids: Sequence[int] | np.ndarray) -> np.ndarray:
        """Map 0-based file vertex ids to cleaned ids; a :class:`MeshError` if any was removed."""
        ids = np.asarray(file_ids, dtype=np.int64).reshape(-1)
        bad = ids[(ids < 0) | (ids >= self.n_original)]
        if bad.size:
            raise MeshError(f"{self.source}: vertex id {int(bad[0])} is out of range 0..{self.n_original - 1}")
        clean = self.original_to_clean()[ids]
        if (clean < 0).any():
            first = int(ids[np.argmax(clean < 0)])
            raise MeshError(f"{self.source}: vertex {first} was removed when the mesh was cleaned")
        return clean


def mesh_from_arrays(vertices: np.ndarray, faces: np.ndarray, source: str = "<memory>",
                     repair_non_manifold: bool = False) -> Mesh:
    """Validate and clean a mesh given as arrays.

    Parameters
    ----------
    vertices : (n, 3) array_like of float
    faces : (m, 3) array_like of int, or a sequence of polygons (lists of ints)
        Polygons with more than 3 corners are triangulated as fans.
    source : str
        Name used in error messages.
    repair_non_manifold : bool
        Drop the extra faces at non-manifold edges instead of refusing the mesh.

    Raises
    ------
    MeshError
        With the source name and the problem.
    """
    V = np.asarray(vertices, dtype=np.float64)
    if V.ndim != 2 or V.shape[1] != 3 or V.shape[0] == 0:
        raise MeshError(f"{source}: no vertices (expected an (n, 3) array, got shape {V.shape})")
    if not np.isfinite(V).all():
        bad = int(np.argmax(~np.isfinite(V).all(axis=1)))
        raise MeshError(f"{source}: vertex {bad} has a NaN or infinite coordinate")
    F = _triangulate(faces, source)
    if F.shape[0] == 0:
        raise MeshError(f"{source}: the file has no faces (a point cloud?); a triangle mesh is needed")
    if F.min() < 0 or F.max() >= V.shape[0]:
        bad = int(F.max()) if F.max() >= V.shape[0] else int(F.min())
        raise MeshError(f"{source}: a face refers to vertex {bad}, but the file has {V.shape[0]} vertices")
    repairs: list[str] = []
    F = _drop_bad_faces(V, F, repairs)
    if F.shape[0] == 0:
        raise MeshError(f"{source}: every face is degenerate")
    F = _fix_non_manifold(F, V, source, repair_non_manifold, repairs)
    F = _largest_component(F, V.shape[0], repairs)
    V_clean, F_clean, original_ids = _compact(V, F, repairs)
    for line in repairs:
        warnings.warn(f"{source}: {line}", MeshWarning, stacklevel=2)
    return Mesh(V_clean, F_clean, original_ids, int(V.shape[0]), source, tuple(repairs))


def load_mesh(path: str | os.PathLike, repair_non_manifold: bool = False) -> Mesh:
    """Load an OFF, OBJ, PLY or STL file into a cleaned :class:`Mesh`.

    Raises
    ------
    MeshError
        The file is missing, empty, unreadable, of an unknown format or not a usable mesh.
    """
    path = os.fspath(path)
    name = os.path.basename(path) or path
    suffix = os.path.splitext(path)[1].lower()
    if suffix not in SUPPORTED_SUFFIXES:
        raise MeshError(f"{path}: unknown mesh format '{suffix or '(none)'}' "
                        f"(supported: {', '.join(SUPPORTED_SUFFIXES)})")
    if not os.path.isfile(path):
        raise MeshError(f"{path}: no such file")
    if os.path.getsize(path) == 0:
        raise MeshError(f"{path}: the file is empty")
    try:
        if suffix == ".off":
            V, faces = _read_off(path)
        else:
            V, faces = _read_with_meshio(path)
    except MeshError:
        raise
    except Exception as exc:  # parsers raise many types; the user needs one message
        raise MeshError(f"{path}: cannot read the file as {suffix[1:].upper()} ({exc})") from exc
    del name
    return mesh_from_arrays(V, faces, source=path, repair_non_manifold=repair_non_manifold)


# --------------------------------------------------------------------- readers


def _read_off(path: str) -> tuple[np.ndarray, list | np.ndarray]:
    with open(path, "rb") as handle:
        raw = handle.read()
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError as exc:
        raise MeshError(f"{path}: not an ASCII OFF file (binary OFF is not supported)") from exc
    lines = [ln.split("#", 1)[0].strip() for ln in text.splitlines()]
    tokens = " ".join(ln for ln in lines if ln).split()
    if not tokens:
        raise MeshError(f"{path}: the file is empty")
    head = tokens[0].upper()
    pos = 0
    if head.endswith("OFF"):
        if head not in ("OFF", "COFF", "NOFF", "CNOFF"):
            raise MeshError(f"{path}: unsupported OFF variant '{tokens[0]}'")
        pos = 1
    elif not tokens[0].lstrip("+-").isdigit():
        raise MeshError(f"{path}: not an OFF file (it does not start with an OFF header)")
    if len(tokens) < pos + 3:
        raise MeshError(f"{path}: the OFF header is truncated")
    n_v, n_f = int(tokens[pos]), int(tokens[pos + 1])
    pos += 3
    per_vertex = 3 + (3 if "N" in head else 0) + (3 if head.startswith("C") else 0)
    # COFF colours may have 3 or 4 components; infer from the token count when colours exist
    if head.startswith("C"):
        remaining = len(tokens) - pos
        for cand in (per_vertex, per_vertex + 1):
            if remaining >= n_v * cand:
                per_vertex = cand
                break
    need = n_v * per_vertex
    if len(tokens) < pos + need:
        raise MeshError(f"{path}: truncated: the header promises {n_v} vertices")
    V = np.array(tokens[pos:pos + need], dtype=np.float64).reshape(n_v, per_vertex)[:, :3]
    pos += need
    rest = np.array(tokens[pos:], dtype=np.float64) if pos < len(tokens) else np.zeros(0)
    faces = _parse_off_faces(rest, n_f, path)
    return V, faces


def _parse_off_faces(rest: np.ndarray, n_f: int, path: str) -> list | np.ndarray:
    if n_f == 0:
        return np.zeros((0, 3), dtype=np.int64)
    # fast path: all triangles without colour
    if rest.size == 4 * n_f and np.all(rest[0::4] == 3):
        return rest.reshape(n_f, 4)[:, 1:].astype(np.int64)
    faces, pos = [], 0
    for k in range(n_f):
        if pos >= rest.size:
            raise MeshError(f"{path}: truncated: the header promises {n_f} faces, found {k}")
        count = int(rest[pos])
        if count < 3 or pos + 1 + count > rest.size:
            raise MeshError(f"{path}: face {k} is malformed")
        faces.append(rest[pos + 1:pos + 1 + count].astype(np.int64))
        pos += 1 + count
        # skip optional per-face colour: anything until the next plausible count is ambiguous,
        # so colours are supported only when every face has the same number of extra values
    return faces


def _read_with_meshio(path: str) -> tuple[np.ndarray, list]:
    import meshio

    data = meshio.read(path)
    V = np.asarray(data.points, dtype=np.float64)
    if V.ndim == 2 and V.shape[1] == 2:
        V = np.column_stack([V, np.zeros(len(V))])
    faces: list = []
    for block in data.cells:
        if block.type in ("triangle", "quad") or block.type.startswith("polygon"):
            faces.extend(np.asarray(block.data, dtype=np.int64))
    if path.lower().endswith(".stl") and len(V):
        V, faces = _merge_stl_vertices(V, faces)
    return V, faces


def _merge_stl_vertices(V: np.ndarray, faces: list) -> tuple[np.ndarray, list]:
    """STL stores each triangle's corners separately: merge identical positions."""
    unique, inverse = np.unique(V, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    return unique, [inverse[f] for f in faces]


# ------------------------------------------------------------------- cleaning


def _triangulate(faces, source: str) -> np.ndarray:
    if isinstance(faces, np.ndarray) and faces.ndim == 2:
        if faces.shape[1] == 3:
            return faces.astype(np.int64)
        if faces.shape[1] > 3:
            faces = list(faces)
        elif faces.shape[0] == 0:
            return np.zeros((0, 3), dtype=np.int64)
        else:
            raise MeshError(f"{source}: faces must have at least 3 corners")
    tris = []
    for poly in faces:
        poly = np.asarray(poly, dtype=np.int64)
        if poly.size < 3:
            raise MeshError(f"{source}: a face has fewer than 3 corners")
        for k in range(1, poly.size - 1):
            tris.append((poly[0], poly[k], poly[k + 1]))
    return np.array(tris, dtype=np.int64).reshape(-1, 3)


def _drop_bad_faces(V: np.ndarray, F: np.ndarray, repairs: list[str]) -> np.ndarray:
    repeated = (F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 0] == F[:, 2])
    area = face_areas(V, F)
    scale = max(float(np.ptp(V, axis=0).max()), 1e-300)
    degenerate = repeated | (area <= 1e-14 * scale * scale)
    if degenerate.any():
        repairs.append(f"removed {int(degenerate.sum())} degenerate face(s)")
    F = F[~degenerate]
    _, first = np.unique(np.sort(F, axis=1), axis=0, return_index=True)
    n_dup = F.shape[0] - first.size
    if n_dup:
        repairs.append(f"removed {n_dup} duplicate face(s)")
        F = F[np.sort(first)]
    return F


def face_edges(F: np.ndarray) -> np.ndarray:
    """(3 * n_faces, 2) int64 undirected edges (sorted pairs), face k owns rows k, m+k, 2m+k."""
    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    return np.sort(E, axis=1)


def _fix_non_manifold(F: np.ndarray, V: np.ndarray, source: str, repair: bool,
                      repairs: list[str]) -> np.ndarray:
    E = face_edges(F)
    _, inverse, counts = np.unique(E, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    over = counts[inverse] > 2
    if not over.any():
        return F
    n_edges = int((counts > 2).sum())
    if not repair:
        raise MeshError(f"{source}: {n_edges} non-manifold edge(s) (shared by more than two faces); "
                        "repair the mesh first (or load it with repair_non_manifold=True)")
    m = F.shape[0]
    area = face_areas(V, F)
    keep = np.ones(m, dtype=bool)
    face_of_edge = np.arange(3 * m) % m
    # at each non-manifold edge keep the two faces best embedded in the surface:
    # most manifold neighbours first (a dangling fin has none), then the largest
    manifold_neighbours = (counts[inverse] == 2).reshape(3, m).sum(axis=0)
    order = np.lexsort((-area[face_of_edge], -manifold_neighbours[face_of_edge], inverse))
    seen: dict[int, int] = {}
    for row in order:
        edge = int(inverse[row])
        if counts[edge] <= 2:
            continue
        seen[edge] = seen.get(edge, 0) + 1
        if seen[edge] > 2:
            keep[face_of_edge[row]] = False
    repairs.append(f"removed {int((~keep).sum())} face(s) at {n_edges} non-manifold edge(s)")
    return F[keep]


def _largest_component(F: np.ndarray, n_vertices: int, repairs: list[str]) -> np.ndarray:
    rows = np.repeat(np.arange(F.shape[0]), 3)
    incidence = sp.csr_matrix((np.ones(rows.size), (rows, F.reshape(-1))), shape=(F.shape[0], n_vertices))
    adjacency = incidence.T @ incidence
    n_comp, labels = connected_components(adjacency, directed=False)
    face_label = labels[F[:, 0]]
    counts = np.bincount(face_label, minlength=n_comp)
    if (counts > 0).sum() <= 1:
        return F
    best = int(np.argmax(counts))
    repairs.append(f"kept the largest of {int((counts > 0).sum())} connected components "
                   f"({int(counts[best])} of {F.shape[0]} faces)")
    return F[face_label == best]


def _compact(V: np.ndarray, F: np.ndarray, repairs: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    used = np.zeros(V.shape[0], dtype=bool)
    used[F.reshape(-1)] = True
    original_ids = np.flatnonzero(used).astype(np.int64)
    n_removed = V.shape[0] - original_ids.size
    if n_removed:
        repairs.append(f"removed {n_removed} unreferenced vertex(es); results keep the file's vertex ids")
    remap = np.full(V.shape[0], -1, dtype=np.int64)
    remap[original_ids] = np.arange(original_ids.size)
    return np.ascontiguousarray(V[original_ids]), remap[F], original_ids
