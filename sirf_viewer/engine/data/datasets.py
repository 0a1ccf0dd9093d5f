"""Correspondence data sets in the TOSCA layout and their ``.vts`` ground truth.

Layout (Ren et al. 2018 release of TOSCA remeshed to ~5k vertices)::

    DATASET_DIR/
        test_pairs.txt          # one "A<TAB>B" pair of shape names per line
        vtx_5k/A.off, B.off     # the meshes
        vtx_5k/corres/A.vts     # one 1-based vertex id of A per line
        vtx_5k/corres/A.sym.vts # the same, for the left/right mirrored points

Line k of ``A.vts`` and line k of ``B.vts`` name the same point of the two
shapes, so ``(A.vts[k], B.vts[k])`` is one ground-truth pair. The lines are
points of a common template: a vertex of A may occur on several lines or on none.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
from scipy.spatial import cKDTree

from sirf_viewer.engine.geometry.mesh import Mesh

MESH_SUFFIXES = (".off", ".obj", ".ply")


class DatasetError(ValueError):
    """A data set file is missing or malformed; the message names the file."""


def load_vts(path: str | os.PathLike) -> np.ndarray:
    """Read a ``.vts`` file: one 1-based vertex id per line.

    Returns
    -------
    (k,) int64
        The ids, 0-based (file order kept).

    Raises
    ------
    DatasetError
        Missing or empty file, a line that is not an integer, or an id below 1.
    """
    return _read_id_column(path, _one_based_id)


def load_vertex_map(path: str | os.PathLike) -> np.ndarray:
    """Read a dense map file: line i holds the 0-based target vertex of source vertex i
    (pyFM's ``lion2cat``).

    Returns
    -------
    (n_source_vertices,) int64

    Raises
    ------
    DatasetError
        Missing or empty file, or a line that is not a non-negative integer.
    """
    return _read_id_column(path, _zero_based_id)


def _one_based_id(path: str, number: int, text: str) -> int:
    """The 0-based id of a ``.vts`` line holding a 1-based id (``12`` or ``12.0``)."""
    try:
        value = float(text.split()[0])
    except ValueError:
        raise DatasetError(f"{path}: line {number} is not a vertex id ({text[:30]!r})") from None
    if value != int(value) or value < 1:
        raise DatasetError(f"{path}: line {number}: {text[:30]!r} is not a 1-based vertex id")
    return int(value) - 1


def _zero_based_id(path: str, number: int, text: str) -> int:
    """The id of a map line holding a 0-based id."""
    try:
        value = int(text.split()[0])
    except ValueError:
        raise DatasetError(f"{path}: line {number} is not a vertex id ({text[:30]!r})") from None
    if value < 0:
        raise DatasetError(f"{path}: line {number}: negative vertex id {value}")
    return value


def _read_id_column(path: str | os.PathLike, parse) -> np.ndarray:
    """(k,) int64 ids, one per non-empty line of ``path``, each read by ``parse(path, line_number, text)``."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise DatasetError(f"{path}: no such file")
    ids: list[int] = []
    with open(path, "r", encoding="ascii", errors="replace") as handle:
        for number, line in enumerate(handle, start=1):
            text = line.strip()
            if text:
                ids.append(parse(path, number, text))
    if not ids:
        raise DatasetError(f"{path}: the file holds no vertex ids")
    return np.asarray(ids, dtype=np.int64)


def load_pairs(path: str | os.PathLike) -> list[tuple[str, str]]:
    """Read a pairs file: two shape names per line (tab or space separated); blank lines skipped."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise DatasetError(f"{path}: no such file")
    pairs: list[tuple[str, str]] = []
    with open(path, "r", encoding="utf-8") as handle:
        for number, line in enumerate(handle, start=1):
            parts = line.split()
            if not parts:
                continue
            if len(parts) != 2:
                raise DatasetError(f"{path}: line {number} should hold two shape names, got {len(parts)} fields")
            pairs.append((parts[0], parts[1]))
    if not pairs:
        raise DatasetError(f"{path}: no pairs")
    return pairs


@dataclass(frozen=True)
class TOSCADataset:
    """A data set folder in the TOSCA layout.

    Parameters
    ----------
    root : Path
        The folder holding ``vtx_5k/`` (the folder ``vtx_5k`` itself is accepted too).
    """

    root: Path

    @classmethod
    def open(cls, path: str | os.PathLike) -> "TOSCADataset":
        """Locate the layout under ``path``; a :class:`DatasetError` if it is not there."""
        path = Path(path)
        if not path.is_dir():
            raise DatasetError(f"{path}: no such folder")
        if (path / "vtx_5k").is_dir():
            return cls(path)
        if path.name == "vtx_5k" and (path / "corres").is_dir():
            return cls(path.parent)
        raise DatasetError(f"{path}: not a TOSCA-layout folder (expected vtx_5k/ with corres/ inside)")

    @property
    def mesh_dir(self) -> Path:
        return self.root / "vtx_5k"

    @property
    def corres_dir(self) -> Path:
        return self.mesh_dir / "corres"

    def names(self) -> list[str]:
        """Sorted shape names that have a mesh file."""
        return sorted(p.stem for p in self.mesh_dir.iterdir() if p.suffix.lower() in MESH_SUFFIXES)

    def mesh_path(self, name: str) -> Path:
        for suffix in MESH_SUFFIXES:
            candidate = self.mesh_dir / f"{name}{suffix}"
            if candidate.is_file():
                return candidate
        raise DatasetError(f"{self.mesh_dir}: no mesh file for shape {name!r}")

    def vts_path(self, name: str, symmetric: bool = False) -> Path:
        return self.corres_dir / (f"{name}.sym.vts" if symmetric else f"{name}.vts")

    def pairs(self, pairs_file: Optional[str | os.PathLike] = None) -> list[tuple[str, str]]:
        """Pairs of ``pairs_file`` (default ``root/test_pairs.txt``; a relative name is tried under root)."""
        path = Path(pairs_file) if pairs_file is not None else self.root / "test_pairs.txt"
        if not path.is_file() and not path.is_absolute() and (self.root / path).is_file():
            path = self.root / path
        return load_pairs(path)

    def ground_truth(
        self, source_name: str, target_name: str, source: Mesh, target: Mesh, symmetric: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """Ground-truth pairs in cleaned vertex ids.

        Parameters
        ----------
        source_name, target_name : str
        source, target : Mesh
            The loaded (cleaned) meshes of the two shapes.
        symmetric : bool
            Pair the source points with the *mirrored* target points (``target.sym.vts``).

        Returns
        -------
        source_ids, target_ids : (k,) int64 each
            Cleaned vertex ids, one pair per usable line (lines naming a removed vertex dropped).
        """
        src = load_vts(self.vts_path(source_name))
        tgt = load_vts(self.vts_path(target_name, symmetric))
        return vts_pairs_to_clean(
            src, tgt, source, target, f"{self.vts_path(source_name)} / {self.vts_path(target_name, symmetric)}"
        )


def vts_pairs_to_clean(
    source_vts: np.ndarray, target_vts: np.ndarray, source: Mesh, target: Mesh, name: str = "ground truth"
) -> tuple[np.ndarray, np.ndarray]:
    """Convert 0-based file ids of matching ``.vts`` lines to cleaned ids of the two meshes.

    Returns ``(source_ids, target_ids)``, (k,) int64 each; lines whose vertex was removed
    by cleaning are dropped. Raises :class:`DatasetError` when the files disagree in length
    or name a vertex the mesh file does not have.
    """
    source_vts = np.asarray(source_vts, dtype=np.int64)
    target_vts = np.asarray(target_vts, dtype=np.int64)
    if source_vts.shape != target_vts.shape:
        raise DatasetError(f"{name}: {source_vts.size} and {target_vts.size} lines; they must match")
    for ids, mesh in ((source_vts, source), (target_vts, target)):
        if ids.max() >= mesh.n_original:
            raise DatasetError(
                f"{name}: vertex id {int(ids.max()) + 1} (1-based) but {mesh.source} has {mesh.n_original} vertices"
            )
    src = source.original_to_clean()[source_vts]
    tgt = target.original_to_clean()[target_vts]
    keep = (src >= 0) & (tgt >= 0)
    return src[keep], tgt[keep]


def ground_truth_map(
    gt_source: np.ndarray,
    gt_target: np.ndarray,
    source_vertices: np.ndarray,
    source_positions: Optional[np.ndarray] = None,
) -> np.ndarray:
    """True target vertex of each source vertex.

    Parameters
    ----------
    gt_source, gt_target : (k,) int64
        Ground-truth pairs (same id space as ``source_vertices``; see
        :meth:`TOSCADataset.ground_truth`). Where a source vertex occurs on several
        lines, the first line is used.
    source_vertices : (n,) int64
        The source vertices to look up.
    source_positions : (n_source_vertices, 3) float64, optional
        Source mesh vertex positions. When given, a source vertex on no line takes the
        ground truth of the nearest (Euclidean) vertex that is on a line; TOSCA lines cover
        about 75% of the vertices, and the nearest covered one is typically one edge away.

    Returns
    -------
    (n,) int64
        Target vertex ids; -1 where unknown (only without ``source_positions``).
    """
    gt_source = np.asarray(gt_source, dtype=np.int64)
    gt_target = np.asarray(gt_target, dtype=np.int64)
    source_vertices = np.asarray(source_vertices, dtype=np.int64).reshape(-1)
    if gt_source.size == 0:
        raise DatasetError("ground truth is empty")
    size = int(max(gt_source.max(), source_vertices.max(initial=0))) + 1
    lookup = np.full(size, -1, dtype=np.int64)
    first = np.unique(gt_source, return_index=True)[1]
    lookup[gt_source[first]] = gt_target[first]
    result = lookup[source_vertices]
    missing = result < 0
    if missing.any() and source_positions is not None:
        known = gt_source[first]
        tree = cKDTree(np.asarray(source_positions)[known])
        _, nearest = tree.query(np.asarray(source_positions)[source_vertices[missing]])
        result[missing] = gt_target[first][nearest]
    return result
