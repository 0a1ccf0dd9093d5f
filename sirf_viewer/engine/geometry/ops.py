"""Mesh quantities every stage uses: face normals and areas, vertex areas and normals, signed volume.

One rule each, shared by the SDF (paper section 2.2), the orientation terms of matching and
the handedness fields, mesh cleaning and the demo figures. Arrays: ``vertices`` (n_vertices, 3)
float64, ``faces`` (n_faces, 3) int64; lengths in mesh units.
"""

from __future__ import annotations

import numpy as np


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n_faces, 3) float64 un-normalised face normals (length = 2 * area), in the faces' orientation."""
    V, F = np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)
    return np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n_faces,) float64 triangle areas, mesh units squared."""
    return 0.5 * np.linalg.norm(face_normals(vertices, faces), axis=1)


def total_area(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Surface area, mesh units squared."""
    return float(face_areas(vertices, faces).sum())


def vertex_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n_vertices,) float64 barycentric vertex areas (a third of each incident face), units squared."""
    F = np.asarray(faces, dtype=np.int64)
    area = face_areas(vertices, F)
    out = np.zeros(np.asarray(vertices).shape[0])
    for corner in range(3):
        np.add.at(out, F[:, corner], area / 3.0)
    return out


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Signed enclosed volume, mesh units cubed: positive when the faces of a closed mesh point outwards.

    Computed about the vertex centroid (the same value for a closed mesh, better conditioned
    far from the origin).
    """
    V, F = np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)
    a, b, c = (V[F[:, i]] - V.mean(axis=0) for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def outward_sign(vertices: np.ndarray, faces: np.ndarray) -> float:
    """1.0 when the faces point outwards (signed volume >= 0), else -1.0."""
    return 1.0 if signed_volume(vertices, faces) >= 0 else -1.0


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n_vertices, 3) float64 unit area-weighted vertex normals, pointing outwards.

    The sum of the incident face normals, turned over when the faces point inwards (negative
    signed volume), so the result does not depend on the file's face orientation. Vertices
    without faces get (0, 0, 0).
    """
    V, F = np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)
    fn = face_normals(V, F)
    normals = np.zeros_like(V)
    for corner in range(3):
        np.add.at(normals, F[:, corner], fn)
    if outward_sign(V, F) < 0:
        normals = -normals
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return normals / np.where(length > 0, length, 1.0)


def unique_rows(
    rows: np.ndarray, return_index: bool = False, return_inverse: bool = False, return_counts: bool = False
):
    """``numpy.unique(rows, axis=0, ...)`` by one stable lexicographic sort of the columns.

    The same values, first indices, inverse and counts as numpy's (rows in numeric
    lexicographic order; -0.0 equals 0.0), ~50-100x faster on ``(n, 2)`` and ``(n, 3)`` arrays:
    numpy sorts rows as a structured dtype with a generic comparison (3.3 s of loading an
    80k-vertex mesh went there).

    Parameters
    ----------
    rows : (n, k) array without NaN
    return_index, return_inverse, return_counts : bool
        As for :func:`numpy.unique`.

    Returns
    -------
    unique : (u, k) array
        And, as requested, ``index`` ((u,) int64, first occurrence), ``inverse`` ((n,) int64),
        ``counts`` ((u,) int64), in numpy's order.
    """
    rows = np.asarray(rows)
    if rows.ndim != 2:
        raise ValueError(f"unique_rows: expected a 2-D array, got shape {rows.shape}")
    n = rows.shape[0]
    order = _row_order(rows)
    ordered = rows[order]
    new = np.ones(n, dtype=bool)
    if n > 1:
        new[1:] = (ordered[1:] != ordered[:-1]).any(axis=1)
    starts = np.flatnonzero(new)
    out: list = [ordered[starts]]
    if return_index:
        out.append(order[starts].astype(np.int64))
    if return_inverse:
        inverse = np.empty(n, dtype=np.int64)
        inverse[order] = np.cumsum(new) - 1
        out.append(inverse)
    if return_counts:
        out.append(np.diff(np.append(starts, n)).astype(np.int64))
    return out[0] if len(out) == 1 else tuple(out)


def _row_order(rows: np.ndarray) -> np.ndarray:
    """(n,) int64 stable lexicographic order of the rows (one 1-D key for small non-negative ints)."""
    n, k = rows.shape
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    if rows.dtype.kind in "iu" and k and int(rows.min()) >= 0:
        base = int(rows.max()) + 1
        if base**k < 2**62:
            key = np.zeros(n, dtype=np.int64)
            for column in range(k):
                key = key * base + rows[:, column].astype(np.int64)
            return np.argsort(key, kind="stable")
    return np.lexsort(rows.T[::-1])
