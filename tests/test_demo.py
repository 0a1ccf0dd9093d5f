"""The bundled demo pair (assets/) and the procedural figures of sirf_viewer.engine.data.demo."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from conftest import ASSETS
from sirf_viewer.engine.data import demo
from sirf_viewer.engine.geometry.ops import signed_volume
from sirf_viewer.engine.geometry.mesh import load_mesh, mesh_from_arrays
from sirf_viewer.engine.progress import Cancelled

# measured on the committed pair: mean 0.031, geodesic 0.009, rigid residual 0.47 of the diagonal
MAX_MEAN_EDGE_CHANGE = 0.05  # mean |l_B - l_A| / l_A over edges, under the map
MAX_GEODESIC_CHANGE = 0.02  # mean |d_B - d_A| / max d_A, heat-method distances from 8 sources
MIN_RIGID_RESIDUAL = 0.1  # some vertex is this far (fraction of the bbox diagonal) from any rigid fit


def _edges(F: np.ndarray) -> np.ndarray:
    return np.unique(np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1), axis=0)


def _canonical_faces(F: np.ndarray) -> set[tuple[int, int, int]]:
    """Faces as oriented triples rotated to start at their smallest vertex."""
    roll = np.argmin(F, axis=1)
    rows = np.arange(F.shape[0])[:, None]
    G = F[rows, (roll[:, None] + np.arange(3)) % 3]
    return set(map(tuple, G.tolist()))


@pytest.fixture(scope="module")
def pair():
    paths = [ASSETS / name for name in demo.DEMO_FILES]
    for path in paths:
        assert path.is_file(), f"missing demo asset {path}"
    A, B = load_mesh(paths[0]), load_mesh(paths[1])
    return A, B, demo.read_map(paths[2]), paths


def test_assets_are_small(pair):
    total = sum(p.stat().st_size for p in pair[3])
    assert total < 2 * 1024 * 1024
    assert all(p.read_bytes().isascii() for p in pair[3])


@pytest.mark.parametrize("which", [0, 1])
def test_demo_meshes_are_clean_closed_manifold_outward(pair, which):
    mesh = pair[which]
    assert mesh.repairs == ()
    assert mesh.n_vertices == mesh.n_original
    assert 4000 <= mesh.n_vertices <= 6000
    demo.check_closed_manifold(mesh.vertices, mesh.faces, mesh.source)  # one component, genus 0, outward
    assert signed_volume(mesh.vertices, mesh.faces) > 0
    assert demo.count_self_intersections(mesh.vertices, mesh.faces) == 0


def test_map_is_a_bijection_consistent_with_faces(pair):
    A, B, a_to_b, _ = pair
    assert a_to_b.shape == (A.n_vertices,)
    assert A.n_vertices == B.n_vertices and A.n_faces == B.n_faces
    assert np.array_equal(np.sort(a_to_b), np.arange(B.n_vertices))
    assert _canonical_faces(a_to_b[A.faces]) == _canonical_faces(B.faces)
    assert not np.array_equal(a_to_b, np.arange(A.n_vertices)), "B must be stored shuffled"


def test_poses_are_near_isometric(pair):
    A, B, a_to_b, _ = pair
    VB = B.vertices[a_to_b]  # B in A's vertex order
    E = _edges(A.faces)
    la = np.linalg.norm(A.vertices[E[:, 0]] - A.vertices[E[:, 1]], axis=1)
    lb = np.linalg.norm(VB[E[:, 0]] - VB[E[:, 1]], axis=1)
    assert np.mean(np.abs(lb - la) / la) < MAX_MEAN_EDGE_CHANGE
    import potpourri3d as pp3d

    solver_a = pp3d.MeshHeatMethodDistanceSolver(A.vertices, A.faces)
    solver_b = pp3d.MeshHeatMethodDistanceSolver(VB, A.faces)
    sources = np.random.default_rng(0).choice(A.n_vertices, 8, replace=False)
    changes = []
    for s in sources:
        da, db = solver_a.compute_distance(int(s)), solver_b.compute_distance(int(s))
        changes.append(np.abs(db - da).mean() / da.max())
    assert np.mean(changes) < MAX_GEODESIC_CHANGE


def test_poses_differ_by_more_than_a_rigid_motion(pair):
    A, B, a_to_b, _ = pair
    P, Q = A.vertices - A.vertices.mean(0), B.vertices[a_to_b] - B.vertices.mean(0)
    U, _, Wt = np.linalg.svd(P.T @ Q)
    R = U @ Wt  # best rotation (or reflection: still rigid in the wide sense) taking P to Q
    residual = np.linalg.norm(P @ R - Q, axis=1)
    diagonal = np.linalg.norm(np.ptp(A.vertices, axis=0))
    assert residual.max() > MIN_RIGID_RESIDUAL * diagonal


def test_demo_paths_finds_the_repository_assets():
    paths = demo.demo_paths(generate_if_missing=False)
    assert [p.resolve() for p in paths] == [(ASSETS / n).resolve() for n in demo.DEMO_FILES]


#: Regenerates the demo in a fresh interpreter: with no assets anywhere, demo_paths makes them in
#: the cache (XDG_CACHE_HOME) and prints their paths
_REGENERATE = """
import sys
from pathlib import Path
from sirf_viewer.engine.data import demo
demo._candidate_folders = lambda: [Path(sys.argv[1])]
try:
    demo.demo_paths(generate_if_missing=False)
    sys.exit("found assets where there are none")
except demo.DemoError as exc:
    assert "not found" in str(exc), exc
for path in demo.demo_paths():
    print(path)
"""


@pytest.mark.slow
def test_regeneration_is_byte_identical(tmp_path):
    """With no assets anywhere, demo_paths makes them in the cache: the same bytes as assets/.

    In a fresh process, as the app and the CLI make them: in a process that has run other
    pymeshlab filters before, the isotropic remeshing was once measured to give 10 other faces
    of 9422 (the full test suite, one run of two; its results then depend on the process's
    history, not on the inputs)."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path / "cache"))
    run = subprocess.run(
        [sys.executable, "-c", _REGENERATE, str(tmp_path / "nowhere")],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr
    made = [Path(line) for line in run.stdout.split()]
    assert len(made) == len(demo.DEMO_FILES)
    assert all(str(p).startswith(str(tmp_path / "cache")) for p in made)
    for path, name in zip(made, demo.DEMO_FILES):
        if path.read_bytes() == (ASSETS / name).read_bytes():
            continue
        # another platform or pymeshlab version may round differently: same surface then
        assert name.endswith(".off"), f"{name} differs from the committed file"
        got, ref = _read_off_arrays(path), _read_off_arrays(ASSETS / name)
        assert got[1].shape == ref[1].shape and (got[1] == ref[1]).all(), f"{name}: other faces"
        np.testing.assert_allclose(got[0], ref[0], atol=1e-4, err_msg=name)


def _read_off_arrays(path):
    from sirf_viewer.engine.geometry.mesh import load_mesh

    mesh = load_mesh(path)
    return mesh.vertices, mesh.faces


def test_marching_tetrahedra_sphere():
    step, radius = 0.1, 1.0
    axis = np.arange(-1.5, 1.5 + step / 2, step)
    X, Y, Z = np.meshgrid(axis, axis, axis, indexing="ij")
    values = np.sqrt(X**2 + Y**2 + Z**2) - radius
    V, F = demo.marching_tetrahedra(values, np.array([-1.5] * 3), step)
    demo.check_closed_manifold(V, F, "sphere")
    assert abs(signed_volume(V, F) - 4 / 3 * np.pi) < 0.03 * 4 / 3 * np.pi
    assert np.abs(np.linalg.norm(V, axis=1) - radius).max() < step
    with pytest.raises(demo.DemoError, match="border"):
        demo.marching_tetrahedra(values - 10.0, np.zeros(3), step)


@pytest.fixture(scope="module")
def training():
    return demo.make_training_shapes(n_shapes=2, seed=3)


@pytest.mark.slow
def test_training_shapes_are_valid(training):
    assert len(training) == 2
    for V, F in training:
        assert V.dtype == np.float64 and F.dtype == np.int64
        assert 3000 <= V.shape[0] <= 5000
        demo.check_closed_manifold(V, F, "training shape")
        assert mesh_from_arrays(V, F).repairs == ()
        assert demo.count_self_intersections(V, F) == 0
    # shape 0 is a quadruped, shape 1 a humanoid: the humanoid is taller than long
    extent0, extent1 = np.ptp(training[0][0], axis=0), np.ptp(training[1][0], axis=0)
    assert extent0[0] > extent0[1] and extent1[1] > extent1[0]


@pytest.mark.slow
def test_training_shapes_are_deterministic(training):
    again = demo.make_training_shapes(n_shapes=1, seed=3)
    assert np.array_equal(again[0][0], training[0][0]) and np.array_equal(again[0][1], training[0][1])
    other = demo.make_training_shapes(n_shapes=1, seed=4)
    assert other[0][0].shape != training[0][0].shape or not np.allclose(other[0][0], training[0][0])


def test_training_shapes_cancel_and_bad_count():
    def cancel(stage: str, fraction: float) -> None:
        raise Cancelled

    with pytest.raises(Cancelled):
        demo.make_training_shapes(3, progress=cancel)
    with pytest.raises(ValueError, match="n_shapes"):
        demo.make_training_shapes(-1)
