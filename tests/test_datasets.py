"""TOSCA layout, .vts files and ground-truth lookup."""

from __future__ import annotations

import numpy as np
import pytest

from sirf_viewer.engine.data.datasets import (
    DatasetError,
    TOSCADataset,
    ground_truth_map,
    load_pairs,
    load_vts,
    vts_pairs_to_clean,
)
from sirf_viewer.engine.geometry.mesh import mesh_from_arrays

from conftest import icosphere


def test_load_vts_is_zero_based(tmp_path):
    path = tmp_path / "a.vts"
    path.write_text("1\n5\n3\n\n")
    ids = load_vts(path)
    assert ids.dtype == np.int64
    assert ids.tolist() == [0, 4, 2]


@pytest.mark.parametrize(
    "text, message", [("", "no vertex ids"), ("1\nx\n", "line 2"), ("0\n", "1-based"), ("2.5\n", "1-based")]
)
def test_load_vts_rejects_bad_files(tmp_path, text, message):
    path = tmp_path / "bad.vts"
    path.write_text(text)
    with pytest.raises(DatasetError, match=message):
        load_vts(path)


def test_load_vts_missing_file_names_it(tmp_path):
    with pytest.raises(DatasetError, match="nothere.vts"):
        load_vts(tmp_path / "nothere.vts")


def test_load_pairs(tmp_path):
    path = tmp_path / "pairs.txt"
    path.write_text("cat0\tcat1\ncat0\tcat2\n\n")
    assert load_pairs(path) == [("cat0", "cat1"), ("cat0", "cat2")]
    path.write_text("cat0\tcat1\tcat2\n")
    with pytest.raises(DatasetError, match="line 1"):
        load_pairs(path)


def _layout(tmp_path):
    corres = tmp_path / "vtx_5k" / "corres"
    corres.mkdir(parents=True)
    (tmp_path / "vtx_5k" / "a.off").write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    (tmp_path / "test_pairs.txt").write_text("a\tb\n")
    return tmp_path


def test_dataset_open_and_paths(tmp_path):
    root = _layout(tmp_path)
    ds = TOSCADataset.open(root)
    assert TOSCADataset.open(root / "vtx_5k").root == ds.root
    assert ds.names() == ["a"]
    assert ds.mesh_path("a").name == "a.off"
    assert ds.vts_path("a", symmetric=True).name == "a.sym.vts"
    assert ds.pairs() == [("a", "b")]
    with pytest.raises(DatasetError, match="no mesh file"):
        ds.mesh_path("b")
    with pytest.raises(DatasetError, match="not a TOSCA-layout"):
        TOSCADataset.open(root / "vtx_5k" / "corres")


def test_vts_pairs_to_clean_drops_removed_vertices():
    V, F = icosphere(1)
    V = np.vstack([[9.0, 9.0, 9.0], V])  # file vertex 0 is unreferenced
    mesh = mesh_from_arrays(V, F + 1)
    src = np.array([0, 1, 2, 5])
    tgt = np.array([3, 4, 0, 6])
    s, t = vts_pairs_to_clean(src, tgt, mesh, mesh)
    # lines naming file vertex 0 (removed) are dropped; the others shift by one
    assert s.tolist() == [0, 4]
    assert t.tolist() == [3, 5]
    with pytest.raises(DatasetError, match="lines"):
        vts_pairs_to_clean(src, tgt[:2], mesh, mesh)
    with pytest.raises(DatasetError, match="1-based"):
        vts_pairs_to_clean(np.array([500]), np.array([1]), mesh, mesh)


def test_ground_truth_map_lookup_and_fill():
    gt_s = np.array([2, 0, 2, 5])
    gt_t = np.array([7, 8, 9, 1])
    out = ground_truth_map(gt_s, gt_t, np.array([0, 2, 5, 3]))
    assert out.tolist() == [8, 7, 1, -1]  # first line wins for vertex 2; 3 unknown
    positions = np.array([[0, 0, 0], [10, 0, 0], [1, 0, 0], [1.2, 0, 0], [5, 5, 5], [6, 6, 6.0]])
    filled = ground_truth_map(gt_s, gt_t, np.array([3, 1]), positions)
    assert filled.tolist() == [7, 7]  # 3 is nearest to 2; 1 is nearest to 2 as well


def test_tosca_ground_truth(tosca_dir):
    from sirf_viewer.engine.geometry.mesh import load_mesh

    ds = TOSCADataset.open(tosca_dir)
    a, b = ds.pairs()[0]
    A, B = load_mesh(ds.mesh_path(a)), load_mesh(ds.mesh_path(b))
    s, t = ds.ground_truth(a, b, A, B)
    s2, t2 = ds.ground_truth(a, b, A, B, symmetric=True)
    assert s.shape == t.shape and s.size > 0.9 * load_vts(ds.vts_path(a)).size
    assert np.array_equal(s, s2)  # the same source points, mirrored targets
    assert 0 <= t.min() and t.max() < B.n_vertices
    assert not np.array_equal(t, t2)


def test_dense_map_file(tmp_path):
    from sirf_viewer.engine.data.datasets import DatasetError, load_vertex_map

    path = tmp_path / "lion2cat"
    path.write_text("3\n0\n\n7\n")
    assert load_vertex_map(path).tolist() == [3, 0, 7]
    path.write_text("3\nx\n")
    with pytest.raises(DatasetError, match="line 2"):
        load_vertex_map(path)
    path.write_text("-1\n")
    with pytest.raises(DatasetError, match="negative"):
        load_vertex_map(path)
    with pytest.raises(DatasetError, match="no such file"):
        load_vertex_map(tmp_path / "missing")
