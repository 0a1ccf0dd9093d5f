"""Mesh loading, validation and cleaning: every bad input gets its own clear error."""

from __future__ import annotations

import struct
import warnings

import numpy as np
import pytest

from conftest import icosphere
from sirf_viewer.engine.geometry.mesh import Mesh, MeshError, MeshWarning, load_mesh, mesh_from_arrays

TETRA_V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
TETRA_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])


def write_off(path, V, faces, header="OFF"):
    lines = [header, f"{len(V)} {len(faces)} 0"]
    lines += [" ".join(repr(float(x)) for x in v) for v in V]
    lines += [" ".join(str(int(i)) for i in [len(f), *f]) for f in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


def quiet_load(path, **kw) -> Mesh:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MeshWarning)
        return load_mesh(path, **kw)


# ----------------------------------------------------------------- formats


def test_off_roundtrip_keeps_arrays(tmp_path):
    V, F = icosphere(2)
    mesh = load_mesh(write_off(tmp_path / "s.off", V, F))
    assert mesh.vertices.dtype == np.float64 and mesh.faces.dtype == np.int64
    assert mesh.vertices.shape == V.shape and mesh.faces.shape == F.shape
    np.testing.assert_allclose(mesh.vertices, V)
    np.testing.assert_array_equal(mesh.faces, F)
    assert mesh.repairs == ()
    np.testing.assert_array_equal(mesh.original_ids, np.arange(len(V)))


def test_quads_and_polygons_are_triangulated(tmp_path):
    # a closed cube with quad faces: 6 quads -> 12 triangles
    V = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    quads = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]
    mesh = load_mesh(write_off(tmp_path / "cube.off", V, quads))
    assert mesh.n_faces == 12
    pentagon = [[0, 1, 2, 3, 4]]
    Vp = np.array([[np.cos(a), np.sin(a), 0] for a in np.linspace(0, 2 * np.pi, 5, endpoint=False)])
    mesh = load_mesh(write_off(tmp_path / "pent.off", Vp, pentagon))
    assert mesh.n_faces == 3


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".stl"])
def test_other_formats_load_the_same_surface(tmp_path, suffix):
    import meshio

    V, F = icosphere(2)
    path = tmp_path / f"s{suffix}"
    meshio.write(str(path), meshio.Mesh(V, [("triangle", F)]))
    mesh = load_mesh(path)
    assert mesh.n_faces == len(F)
    assert mesh.n_vertices == len(V)  # STL corners are merged back
    area = lambda m: np.linalg.norm(
        np.cross(
            m.vertices[m.faces[:, 1]] - m.vertices[m.faces[:, 0]], m.vertices[m.faces[:, 2]] - m.vertices[m.faces[:, 0]]
        ),
        axis=1,
    ).sum()
    ref = mesh_from_arrays(V, F)
    assert area(mesh) == pytest.approx(area(ref), rel=1e-5)


def test_obj_quads_are_triangulated(tmp_path):
    path = tmp_path / "q.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n")
    assert load_mesh(path).n_faces == 2


def test_binary_stl_is_read(tmp_path):
    V, F = TETRA_V, TETRA_F
    body = b"".join(struct.pack("<12fH", 0, 0, 0, *V[f].reshape(-1), 0) for f in F)
    path = tmp_path / "t.stl"
    path.write_bytes(b"\0" * 80 + struct.pack("<I", len(F)) + body)
    mesh = load_mesh(path)
    assert mesh.n_vertices == 4 and mesh.n_faces == 4


# -------------------------------------------------------------- bad input


def test_missing_file(tmp_path):
    with pytest.raises(MeshError, match="no such file"):
        load_mesh(tmp_path / "absent.off")


def test_unknown_format(tmp_path):
    path = tmp_path / "shape.xyz"
    path.write_text("1 2 3\n")
    with pytest.raises(MeshError, match=r"shape\.xyz.*unknown mesh format"):
        load_mesh(path)


def test_empty_file(tmp_path):
    path = tmp_path / "empty.off"
    path.write_text("")
    with pytest.raises(MeshError, match=r"empty\.off.*empty"):
        load_mesh(path)


@pytest.mark.parametrize(
    "text, problem",
    [
        ("OFF\n4 4 0\n0 0 0\n1 0 0\n", "truncated"),
        ("OFF\nfour four zero\n", "not whole numbers"),
        ("\x00\x01\x02garbage", "not an OFF file"),
    ],
)
def test_unreadable_off(tmp_path, text, problem):
    path = tmp_path / "bad.off"
    path.write_text(text)
    with pytest.raises(MeshError, match=rf"bad\.off.*({problem})"):
        load_mesh(path)


def test_unreadable_ply(tmp_path):
    path = tmp_path / "bad.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1\n")
    with pytest.raises(MeshError, match=r"bad\.ply"):
        load_mesh(path)


def test_nan_coordinates(tmp_path):
    V = TETRA_V.copy()
    V[2, 1] = np.nan
    with pytest.raises(MeshError, match=r"nan\.off.*vertex 2.*NaN or infinite"):
        load_mesh(write_off(tmp_path / "nan.off", V, TETRA_F))
    V[2, 1] = np.inf
    with pytest.raises(MeshError, match="NaN or infinite"):
        mesh_from_arrays(V, TETRA_F)


def test_index_out_of_range(tmp_path):
    F = TETRA_F.copy()
    F[1, 2] = 7
    with pytest.raises(MeshError, match=r"range\.off.*vertex 7.*4 vertices"):
        load_mesh(write_off(tmp_path / "range.off", TETRA_V, F))


def test_point_cloud_has_no_faces(tmp_path):
    with pytest.raises(MeshError, match=r"cloud\.off.*no faces"):
        load_mesh(write_off(tmp_path / "cloud.off", TETRA_V, []))


def test_degenerate_and_duplicate_faces_are_removed_with_warning(tmp_path):
    F = np.vstack([TETRA_F, [[0, 0, 1]], [[1, 3, 0]], [[3, 2, 1]]])  # repeated index, 2 duplicates
    with pytest.warns(MeshWarning, match="degenerate"):
        mesh = load_mesh(write_off(tmp_path / "dup.off", TETRA_V, F))
    assert mesh.n_faces == 4
    assert any("1 degenerate" in r for r in mesh.repairs)
    assert any("2 duplicate" in r for r in mesh.repairs)


def test_zero_area_face_is_degenerate():
    V = np.vstack([TETRA_V, [[0.5, 0, 0]]])  # vertex 4 on edge 0-1
    F = np.vstack([TETRA_F, [[0, 1, 4]]])
    with pytest.warns(MeshWarning):
        mesh = mesh_from_arrays(V, F)
    assert mesh.n_faces == 4 and mesh.n_vertices == 4


def test_unreferenced_vertices_removed_and_ids_kept(tmp_path):
    V = np.vstack([[[9, 9, 9]], TETRA_V, [[5, 5, 5]]])  # file ids 0 and 5 unused
    with pytest.warns(MeshWarning, match="unreferenced"):
        mesh = load_mesh(write_off(tmp_path / "unref.off", V, TETRA_F + 1))
    assert mesh.n_vertices == 4 and mesh.n_original == 6
    np.testing.assert_array_equal(mesh.original_ids, [1, 2, 3, 4])
    np.testing.assert_allclose(mesh.vertices, V[mesh.original_ids])
    np.testing.assert_array_equal(mesh.clean_ids([4, 1]), [3, 0])
    with pytest.raises(MeshError, match="vertex 5 was removed"):
        mesh.clean_ids([5])
    with pytest.raises(MeshError, match="out of range"):
        mesh.clean_ids([6])


def test_non_manifold_edge_is_refused_or_repaired(tmp_path):
    # a fin: a third triangle on edge 0-1 of the tetrahedron
    V = np.vstack([TETRA_V, [[0.5, -1, 0.2]]])
    F = np.vstack([TETRA_F, [[0, 1, 4]]])
    path = write_off(tmp_path / "fin.off", V, F)
    with pytest.raises(MeshError, match=r"fin\.off.*1 non-manifold edge"):
        load_mesh(path)
    mesh = quiet_load(path, repair_non_manifold=True)
    assert mesh.n_faces == 4 and mesh.n_vertices == 4
    assert any("non-manifold" in r for r in mesh.repairs)


def test_several_components_keep_the_largest_with_map(tmp_path):
    Vs, Fs = icosphere(1)
    V = np.vstack([TETRA_V + 10, Vs])
    F = np.vstack([TETRA_F, Fs + 4])
    with pytest.warns(MeshWarning, match="largest of 2 connected components"):
        mesh = load_mesh(write_off(tmp_path / "two.off", V, F))
    assert mesh.n_vertices == len(Vs)
    np.testing.assert_array_equal(mesh.original_ids, np.arange(4, 4 + len(Vs)))


def test_content_hash_is_a_stable_cache_key():
    V, F = icosphere(2)
    a, b = mesh_from_arrays(V, F), mesh_from_arrays(V.copy(), F.copy())
    assert a.content_hash == b.content_hash and len(a.content_hash) == 20
    moved = V.copy()
    moved[0, 0] += 1e-9
    assert mesh_from_arrays(moved, F).content_hash != a.content_hash
