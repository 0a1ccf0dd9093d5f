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
from typing import Optional, Sequence

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from sirf_viewer.engine.geometry.ops import face_areas, unique_rows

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
    _file_lookup: Optional[np.ndarray] = field(default=None, repr=False, compare=False)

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
        """(n_original,) int64: cleaned id of each file vertex, -1 where it was removed.

        A file vertex merged into another one (same position) maps to the merged vertex.
        """
        if self._file_lookup is not None:
            return self._file_lookup.copy()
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


def mesh_from_arrays(
    vertices: np.ndarray, faces: np.ndarray, source: str = "<memory>", repair_non_manifold: bool = False
) -> Mesh:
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
    _check_coordinate_range(V, source)
    repairs: list[str] = []
    n_file = int(V.shape[0])
    V, F, origin = _merge_duplicate_vertices(V, F, repairs)
    F = _drop_bad_faces(V, F, repairs)
    if F.shape[0] == 0:
        raise MeshError(f"{source}: every face is degenerate")
    F = _fix_non_manifold(F, V, source, repair_non_manifold, repairs)
    F, fan_origin = _split_non_manifold_vertices(F, V.shape[0], repairs)
    V, origin_of_clean = V[fan_origin], fan_origin
    F = _largest_component(F, V.shape[0], repairs)
    V_clean, F_clean, kept = _compact(V, F, repairs)
    merged_id = origin_of_clean[kept]  # merged-vertex id of each cleaned vertex
    lookup = np.full(fan_origin.size and int(fan_origin.max()) + 1, -1, dtype=np.int64)
    lookup[merged_id[::-1]] = np.arange(merged_id.size)[::-1]  # the first fan copy represents a vertex
    file_lookup = lookup[origin]
    original_ids = _first_file_id(origin, merged_id)
    for line in repairs:
        warnings.warn(f"{source}: {line}", MeshWarning, stacklevel=2)
    return Mesh(V_clean, F_clean, original_ids, n_file, source, tuple(repairs), _file_lookup=file_lookup)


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
        raise MeshError(
            f"{path}: unknown mesh format '{suffix or '(none)'}' (supported: {', '.join(SUPPORTED_SUFFIXES)})"
        )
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
    rows = [ln.split("#", 1)[0].split() for ln in text.splitlines()]
    rows = [r for r in rows if r]
    tokens = [t for r in rows for t in r]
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
    counts = tokens[pos : pos + 3]
    if not all(t.isdigit() for t in counts):
        raise MeshError(f"{path}: the OFF header counts {' '.join(counts)!r} are not whole numbers")
    n_v, n_f = int(counts[0]), int(counts[1])
    pos += 3
    per_vertex = 3 + (3 if "N" in head else 0)
    # COFF colours have 3 (RGB) or 4 (RGBA) components: take the layout whose face section parses
    candidates = (per_vertex + 3, per_vertex + 4) if head.startswith("C") else (per_vertex,)
    if len(tokens) < pos + n_v * candidates[0]:
        raise MeshError(f"{path}: truncated: the header promises {n_v} vertices")
    ends = np.cumsum([len(r) for r in rows])
    boundaries = {int(e): k + 1 for k, e in enumerate(ends)}  # token offset -> first row after it
    first_error: MeshError | None = None
    for per in candidates:
        need = n_v * per
        if len(tokens) < pos + need:
            break
        start_row = boundaries.get(pos + need)
        try:
            faces = _parse_off_faces(tokens[pos + need :], n_f, path, None if start_row is None else rows[start_row:])
        except MeshError as exc:
            first_error = first_error or exc
            continue
        try:
            V = np.array(tokens[pos : pos + need], dtype=np.float64).reshape(n_v, per)[:, :3]
        except ValueError as exc:
            raise MeshError(f"{path}: a vertex coordinate is not a number ({exc})") from exc
        return V, faces
    assert first_error is not None
    raise first_error


def _parse_off_faces(tokens: list[str], n_f: int, path: str, rows: list[list[str]] | None = None) -> list | np.ndarray:
    """Faces from the tokens after the vertices: ``count i1 .. icount`` each.

    ``rows``: the same tokens split by line, when the faces start on a line of their own;
    then a face line may end with a colour (3 or 4 numbers), which is ignored. Refuses indices
    that are not whole numbers and a face section longer than the header says.
    """
    if n_f == 0:
        if tokens:
            raise MeshError(f"{path}: the header promises 0 faces, but the file has {len(tokens)} more values")
        return np.zeros((0, 3), dtype=np.int64)
    if len(tokens) == 4 * n_f and all(t == "3" for t in tokens[0::4]):  # fast path: plain triangles
        return _face_integers(tokens, path, 0).reshape(n_f, 4)[:, 1:]
    if rows is not None and len(rows) >= n_f and _rows_are_faces(rows):
        if len(rows) > n_f:
            raise MeshError(
                f"{path}: the header promises {n_f} faces, but the file has {len(rows)} face lines; fix the face count"
            )
        return [_face_integers(r[1 : 1 + int(r[0])], path, k) for k, r in enumerate(rows)]
    faces, pos = [], 0
    for k in range(n_f):
        if pos >= len(tokens):
            raise MeshError(f"{path}: truncated: the header promises {n_f} faces, found {k}")
        count = int(_face_integers(tokens[pos : pos + 1], path, k)[0])
        if count < 3 or pos + 1 + count > len(tokens):
            raise MeshError(f"{path}: face {k} is malformed")
        faces.append(_face_integers(tokens[pos + 1 : pos + 1 + count], path, k))
        pos += 1 + count
    if pos < len(tokens):
        raise MeshError(
            f"{path}: the header promises {n_f} faces, but more data follows them "
            f"({len(tokens) - pos} values); fix the face count"
        )
    return faces


def _rows_are_faces(rows: list[list[str]]) -> bool:
    """Every line is ``count`` indices, optionally followed by a colour of 3 or 4 numbers."""
    for r in rows:
        if not r[0].isdigit():
            return False
        extra = len(r) - 1 - int(r[0])
        if int(r[0]) < 3 or extra not in (0, 3, 4):
            return False
    return True


def _face_integers(tokens: list[str], path: str, face: int) -> np.ndarray:
    bad = next((t for t in tokens if not t.lstrip("+-").isdigit()), None)
    if bad is not None:
        raise MeshError(f"{path}: face {face} has the index {bad!r}, which is not a whole number")
    return np.array(tokens, dtype=np.int64)


def _meshio_read(path: str):
    """``meshio``'s reader of the file's format, called directly.

    ``meshio.read`` prints the reader's error and calls ``sys.exit(1)`` when a file does not
    parse (an STL without facets, a PLY with a bad header): that would end the program past
    every error handler (and kill a Dask worker). The format's own reader raises instead;
    a ``SystemExit`` from anywhere inside meshio is turned into a :class:`MeshError` too.
    """
    import importlib

    suffix = os.path.splitext(path)[1].lower()
    module = importlib.import_module(f"meshio.{ {'.ply': 'ply', '.stl': 'stl', '.obj': 'obj'}[suffix] }")
    try:
        return module.read(path)
    except SystemExit as exc:
        raise MeshError(
            f"{path}: cannot read the file as {suffix[1:].upper()} (meshio gave up, status {exc.code})"
        ) from None


def _read_with_meshio(path: str) -> tuple[np.ndarray, list]:
    data = _meshio_read(path)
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
    unique, inverse = unique_rows(V, return_inverse=True)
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
    _, first = unique_rows(np.sort(F, axis=1), return_index=True)
    n_dup = F.shape[0] - first.size
    if n_dup:
        repairs.append(f"removed {n_dup} duplicate face(s)")
        F = F[np.sort(first)]
    return F


def face_edges(F: np.ndarray) -> np.ndarray:
    """(3 * n_faces, 2) int64 undirected edges (sorted pairs), face k owns rows k, m+k, 2m+k."""
    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    return np.sort(E, axis=1)


def _fix_non_manifold(F: np.ndarray, V: np.ndarray, source: str, repair: bool, repairs: list[str]) -> np.ndarray:
    E = face_edges(F)
    _, inverse, counts = unique_rows(E, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    over = counts[inverse] > 2
    if not over.any():
        return F
    n_edges = int((counts > 2).sum())
    if not repair:
        raise MeshError(
            f"{source}: {n_edges} non-manifold edge(s) (shared by more than two faces); "
            "repair the mesh first (or load it with repair_non_manifold=True)"
        )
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


#: the largest coordinate magnitude accepted: areas (squares) and the Laplacian's entries stay finite
MAX_COORDINATE = 1e30
#: fewest vertices a mesh needs for the per-vertex descriptors (100 Laplace-Beltrami eigenpairs)
MIN_VERTICES = 100
#: thinnest extent (fraction of the largest) of a shape whose shape diameter function can be measured
MIN_THICKNESS = 1e-6


def check_analysable(mesh: Mesh) -> None:
    """Raise :class:`MeshError` unless ``mesh`` can get the per-vertex descriptors.

    The descriptors need :data:`MIN_VERTICES` vertices (100 eigenpairs of the Laplacian) and
    a surface with some volume (the shape diameter function casts rays through the inside):
    a mesh thinner than :data:`MIN_THICKNESS` of its size in every direction is flat.
    """
    if mesh.n_vertices < MIN_VERTICES:
        raise MeshError(
            f"{mesh.source}: {mesh.n_vertices} vertices after cleaning; the descriptors need "
            f"at least {MIN_VERTICES} (100 Laplace-Beltrami eigenpairs)"
        )
    centred = mesh.vertices - mesh.vertices.mean(axis=0)
    extents = np.linalg.svd(centred[:: max(1, mesh.n_vertices // 20000)], compute_uv=False)
    if not extents[0] > 0 or extents[-1] < MIN_THICKNESS * extents[0]:
        ratio = extents[-1] / extents[0] if extents[0] > 0 else 0.0
        raise MeshError(
            f"{mesh.source}: the mesh is flat (thickness {ratio:.1e} of its size, limit "
            f"{MIN_THICKNESS:g}); the shape diameter function needs a surface around a volume"
        )


def _check_coordinate_range(V: np.ndarray, source: str) -> None:
    big = float(np.abs(V).max())
    if big > MAX_COORDINATE:
        raise MeshError(
            f"{source}: coordinates as large as {big:.1e} (limit {MAX_COORDINATE:.0e}): areas and "
            "distances would overflow; rescale the mesh"
        )
    extent = float(np.ptp(V, axis=0).max())
    if 0 < extent < 1 / MAX_COORDINATE:
        raise MeshError(
            f"{source}: the mesh spans only {extent:.1e} units (limit {1 / MAX_COORDINATE:.0e}): "
            "every coordinate difference underflows; rescale the mesh"
        )


def _merge_duplicate_vertices(
    V: np.ndarray, F: np.ndarray, repairs: list[str]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Merge vertices at exactly the same position, in order of first occurrence.

    Returns the merged vertices, the faces on them and ``origin`` ((n_file,) int64: the merged
    id of each file vertex). A file without duplicates comes back unchanged.
    """
    _, first, inverse = unique_rows(V, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    if first.size == V.shape[0]:
        return V, F, np.arange(V.shape[0], dtype=np.int64)
    order = np.argsort(first)  # merged ids in order of first occurrence
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    origin = rank[inverse].astype(np.int64)
    repairs.append(f"merged {V.shape[0] - first.size} duplicate vertex(es) (same position as another)")
    return V[np.sort(first)], origin[F], origin


def _split_non_manifold_vertices(F: np.ndarray, n_vertices: int, repairs: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Give each fan of faces around a non-manifold vertex (a bowtie) its own copy of the vertex.

    Returns the faces and ``origin`` ((n_new,) int64: the vertex each new vertex copies; the
    identity on the first ``n_vertices``). No face is removed.
    """
    m = F.shape[0]
    corner_vertex = F.reshape(-1)
    nxt, prv = F[:, [1, 2, 0]].reshape(-1), F[:, [2, 0, 1]].reshape(-1)
    keys = np.concatenate([np.c_[corner_vertex, nxt], np.c_[corner_vertex, prv]])
    _, key_id = unique_rows(keys, return_inverse=True)
    key_id = key_id.reshape(-1)
    corners = np.tile(np.arange(3 * m), 2)
    n_keys = int(key_id.max()) + 1
    incidence = sp.csr_matrix((np.ones(corners.size), (corners, 3 * m + key_id)), shape=(3 * m + n_keys,) * 2)
    _, labels = connected_components(incidence, directed=False)
    fans, fan_of_corner = unique_rows(np.c_[corner_vertex, labels[: 3 * m]], return_inverse=True)
    fan_of_corner = fan_of_corner.reshape(-1)
    extra = np.ones(fans.shape[0], dtype=bool)
    extra[np.unique(fans[:, 0], return_index=True)[1]] = False  # the first fan keeps the vertex
    if not extra.any():
        return F, np.arange(n_vertices, dtype=np.int64)
    new_id = fans[:, 0].copy()
    new_id[extra] = n_vertices + np.arange(int(extra.sum()))
    origin = np.concatenate([np.arange(n_vertices), fans[extra, 0]]).astype(np.int64)
    repairs.append(
        f"split {len(np.unique(fans[extra, 0]))} non-manifold vertex(es) where separate fans of "
        "faces meet (a bowtie); each fan got its own copy"
    )
    return new_id[fan_of_corner].reshape(m, 3), origin


def _first_file_id(origin: np.ndarray, merged_id: np.ndarray) -> np.ndarray:
    """(n_clean,) int64: the smallest file vertex id merged into each cleaned vertex."""
    first = np.full(int(origin.max()) + 1, -1, dtype=np.int64)
    first[origin[::-1]] = np.arange(origin.size, dtype=np.int64)[::-1]
    return first[merged_id]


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
    repairs.append(
        f"kept the largest of {int((counts > 0).sum())} connected components "
        f"({int(counts[best])} of {F.shape[0]} faces)"
    )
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
