"""Hostile mesh and dictionary files for the CLI fuzz suite (``tests/test_fuzz_cli.py``).

Each generator writes one file that stands for a class of bad input a user can hand the
``sirf`` command line. :data:`REFUSED` lists the files every command must refuse (exit 2,
one stderr line naming the file); :data:`ACCEPTED` the odd but valid files every command
must read like any other mesh.
"""

from __future__ import annotations

import io
import struct
import zipfile
from pathlib import Path
from typing import Callable

import numpy as np

from conftest import icosphere

GENERATORS: dict[str, Callable[[Path], Path]] = {}


def generator(name: str):
    def register(func):
        GENERATORS[name] = func
        return func

    return register


def write_off(
    path: Path, V, F, header: str = "OFF", counts: tuple[int, int] | None = None, colours=None, fmt: str = "%.17g"
) -> Path:
    n_v, n_f = counts if counts is not None else (len(V), len(F))
    lines = [header, f"{n_v} {n_f} 0"]
    for k, v in enumerate(np.asarray(V)):
        row = " ".join(fmt % x for x in v)
        if colours is not None:
            row += " " + " ".join(str(c) for c in colours[k])
        lines.append(row)
    for f in F:
        lines.append(f"{len(f)} " + " ".join(str(i) for i in f))
    path.write_text("\n".join(lines) + "\n")
    return path


def sphere(subdivisions: int = 3):
    return icosphere(subdivisions)


# ------------------------------------------------------------------ topology


@generator("bowtie.off")
def bowtie(folder: Path) -> Path:
    """Two spheres glued at one vertex: a non-manifold vertex (each sphere is a 2-manifold)."""
    V, F = sphere(2)
    top = int(np.argmax(V[:, 2]))
    V2 = V.copy()
    V2[:, 2] = -V2[:, 2] + 2 * V[top, 2]  # mirror so the spheres touch at the top vertex
    bottom2 = int(np.argmin(V2[:, 2]))
    remap = np.arange(len(V)) + len(V)
    remap[bottom2] = top  # share the vertex
    F2 = remap[F][:, ::-1]
    VV = np.vstack([V, V2])
    return write_off(folder / "bowtie.off", VV, np.vstack([F, F2]))


@generator("doubled_vertices.off")
def doubled_vertices(folder: Path) -> Path:
    """Every vertex written twice; faces use either copy (an STL-like soup in OFF)."""
    V, F = sphere(3)
    rng = np.random.default_rng(0)
    copy = rng.integers(0, 2, size=F.shape) * len(V)
    return write_off(folder / "doubled_vertices.off", np.vstack([V, V]), F + copy)


@generator("fewer_faces_in_header.off")
def fewer_faces_in_header(folder: Path) -> Path:
    """The header promises half the faces the file holds."""
    V, F = sphere(3)
    return write_off(folder / "fewer_faces_in_header.off", V, F, counts=(len(V), len(F) // 2))


@generator("non_manifold_edge.off")
def non_manifold_edge(folder: Path) -> Path:
    """A fin: one edge of a sphere shared by a third face."""
    V, F = sphere(2)
    a, b = F[0, 0], F[0, 1]
    V2 = np.vstack([V, 3 * (V[a] + V[b]) / 2])
    return write_off(folder / "non_manifold_edge.off", V2, np.vstack([F, [[a, b, len(V)]]]))


# ------------------------------------------------------------ too small / flat


@generator("tetrahedron.off")
def tetrahedron(folder: Path) -> Path:
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return write_off(folder / "tetrahedron.off", V, F)


@generator("one_triangle.off")
def one_triangle(folder: Path) -> Path:
    return write_off(folder / "one_triangle.off", np.eye(3), [[0, 1, 2]])


@generator("open_disc.off")
def open_disc(folder: Path) -> Path:
    """A flat fan of 12 triangles."""
    t = np.linspace(0, 2 * np.pi, 13)[:-1]
    V = np.vstack([[0, 0, 0], np.c_[np.cos(t), np.sin(t), np.zeros(12)]])
    F = [[0, 1 + k, 1 + (k + 1) % 12] for k in range(12)]
    return write_off(folder / "open_disc.off", V, F)


@generator("sliver.off")
def sliver(folder: Path) -> Path:
    """A closed surface a 1e-9 thin: a sphere squashed flat."""
    V, F = sphere(2)
    V = V * np.array([1.0, 1.0, 1e-9])
    return write_off(folder / "sliver.off", V, F)


@generator("huge_coordinates.off")
def huge_coordinates(folder: Path) -> Path:
    V, F = sphere(3)
    return write_off(folder / "huge_coordinates.off", V * 1e200, F)


@generator("tiny_coordinates.off")
def tiny_coordinates(folder: Path) -> Path:
    V, F = sphere(3)
    return write_off(folder / "tiny_coordinates.off", V * 1e-200, F)


# --------------------------------------------------------------- bad numbers


@generator("fractional_index.off")
def fractional_index(folder: Path) -> Path:
    V, F = sphere(3)
    path = write_off(folder / "fractional_index.off", V, F)
    text = path.read_text().splitlines()
    head = len(V) + 2
    a, b, c = F[0]
    text[head] = f"3 1.7 {b} {c}"
    path.write_text("\n".join(text) + "\n")
    return path


@generator("nan_vertex.off")
def nan_vertex(folder: Path) -> Path:
    V, F = sphere(3)
    V = V.copy()
    V[5, 1] = np.nan
    return write_off(folder / "nan_vertex.off", V, F)


@generator("inf_vertex.off")
def inf_vertex(folder: Path) -> Path:
    V, F = sphere(3)
    V = V.copy()
    V[7, 0] = np.inf
    return write_off(folder / "inf_vertex.off", V, F)


@generator("index_out_of_range.off")
def index_out_of_range(folder: Path) -> Path:
    V, F = sphere(3)
    F = F.copy()
    F[3, 2] = len(V) + 10
    return write_off(folder / "index_out_of_range.off", V, F)


@generator("negative_index.off")
def negative_index(folder: Path) -> Path:
    V, F = sphere(3)
    F = F.copy()
    F[3, 2] = -1
    return write_off(folder / "negative_index.off", V, F)


@generator("huge_header.off")
def huge_header(folder: Path) -> Path:
    V, F = sphere(2)
    return write_off(folder / "huge_header.off", V, F, counts=(10**12, 10**12))


# ------------------------------------------------------------ broken files


@generator("empty.off")
def empty(folder: Path) -> Path:
    path = folder / "empty.off"
    path.write_bytes(b"")
    return path


@generator("truncated.off")
def truncated(folder: Path) -> Path:
    V, F = sphere(3)
    path = write_off(folder / "truncated.off", V, F)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return path


@generator("binary_garbage.off")
def binary_garbage(folder: Path) -> Path:
    path = folder / "binary_garbage.off"
    path.write_bytes(np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    return path


@generator("point_cloud.off")
def point_cloud(folder: Path) -> Path:
    V, _ = sphere(3)
    return write_off(folder / "point_cloud.off", V, [])


@generator("all_degenerate.off")
def all_degenerate(folder: Path) -> Path:
    V = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], float)
    return write_off(folder / "all_degenerate.off", V, [[0, 1, 2], [1, 2, 3]])


@generator("stl_without_facets.stl")
def stl_without_facets(folder: Path) -> Path:
    path = folder / "stl_without_facets.stl"
    path.write_text("solid empty\nendsolid empty\n")
    return path


@generator("bad_header.ply")
def bad_header(folder: Path) -> Path:
    path = folder / "bad_header.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex three\nproperty float x\nend_header\n0 0 0\n")
    return path


@generator("binary_stl_wrong_count.stl")
def binary_stl_wrong_count(folder: Path) -> Path:
    path = folder / "binary_stl_wrong_count.stl"
    path.write_bytes(b"\0" * 80 + struct.pack("<I", 1000) + b"\0" * 50)
    return path


@generator("unknown_suffix.xyz")
def unknown_suffix(folder: Path) -> Path:
    path = folder / "unknown_suffix.xyz"
    path.write_text("0 0 0\n")
    return path


# ------------------------------------------------------------- valid oddities


@generator("coff_rgba.off")
def coff_rgba(folder: Path) -> Path:
    """A valid COFF with RGBA colours (4 components) on every vertex."""
    V, F = sphere(3)
    colours = np.tile([200, 100, 50, 255], (len(V), 1))
    return write_off(folder / "coff_rgba.off", V, F, header="COFF", colours=colours)


#: file -> words the error line must hold (besides the file name)
REFUSED = {
    "fewer_faces_in_header.off": "fix the face count",
    "non_manifold_edge.off": "non-manifold edge",
    "tetrahedron.off": "at least 100",
    "one_triangle.off": "at least 100",
    "open_disc.off": "at least 100",
    "sliver.off": "flat",
    "huge_coordinates.off": "rescale",
    "tiny_coordinates.off": "rescale",
    "fractional_index.off": "'1.7', which is not a whole number",
    "nan_vertex.off": "NaN",
    "inf_vertex.off": "infinite",
    "index_out_of_range.off": "refers to vertex",
    "negative_index.off": "refers to vertex -1",
    "huge_header.off": "header promises",
    "empty.off": "empty",
    "truncated.off": "truncated",
    "binary_garbage.off": "not an ASCII OFF",
    "point_cloud.off": "no faces",
    "all_degenerate.off": "degenerate",
    "stl_without_facets.stl": "no vertices",
    "bad_header.ply": "cannot read",
    "binary_stl_wrong_count.stl": "no vertices",
    "unknown_suffix.xyz": "unknown mesh format",
}

#: odd but valid files that every command reads like a clean mesh (with a warning at most):
#: a bowtie vertex is split, doubled vertices are merged, RGBA colours are skipped
ACCEPTED = ("bowtie.off", "coff_rgba.off", "doubled_vertices.off")


def write_all(folder: Path) -> dict[str, Path]:
    folder.mkdir(parents=True, exist_ok=True)
    return {name: make(folder) for name, make in GENERATORS.items()}


# ------------------------------------------------------------- dictionaries


def zip_bomb_dictionary(path: Path, n_bytes: int = 64 * 1024**2, metadata: str | None = None) -> Path:
    """A small .npz whose ``atoms`` array inflates to ``n_bytes`` of zeros (deflate, streamed).

    ``metadata`` (JSON text) defaults to a dictionary header that agrees with the array's shape,
    so only a size check can refuse the file.
    """
    n_bases = max(1, n_bytes // (8 * 8 * 16 * 4))
    shape = (8, n_bases, 16, 4)
    if metadata is None:
        import json

        metadata = json.dumps(
            {
                "format": "sirf-dictionary",
                "format_version": 1,
                "lam": 0.1,
                "rho": 1.0,
                "n_samples": 80,
                "n_dims": 8,
                "n_bases": n_bases,
                "q": 16,
                "n_rings": 4,
            }
        )
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": shape})
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        with zf.open("atoms.npy", "w", force_zip64=True) as handle:
            handle.write(header.getvalue())
            chunk = bytes(1 << 22)
            left = 8 * int(np.prod(shape))
            while left > 0:
                handle.write(chunk[: min(left, len(chunk))])
                left -= len(chunk)
        for name in ("mean", "scale"):
            zf.writestr(f"{name}.npy", _npy_bytes(np.ones(8)))
        zf.writestr("history.npy", _npy_bytes(np.zeros((8, 1))))
        zf.writestr("metadata.npy", _npy_bytes(np.array(metadata)))
    return path


def _npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()
