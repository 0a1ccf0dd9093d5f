"""The tracer-free ring start ray: straight on a plane, great circles on a sphere, intrinsic angles,
the same rays as potpourri3d's GeodesicTracer on a TOSCA mesh (in a child process), and no crash
(nor lost point) on irregular meshes where that tracer segfaults."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest
from conftest import REPO_ROOT, SHARED, icosphere
from scipy.spatial import ConvexHull
from test_rings import flat_disc, tangent_angles, wrap

from sirf_viewer.engine.geometry.geodesic_ray import trace_ray
from sirf_viewer.engine.geometry.mesh import load_mesh, mesh_from_arrays
from sirf_viewer.engine.geometry.patch import PatchError, center_frame, patch_index
from sirf_viewer.engine.rings import RingStatus, compute_rings

CRASH_MESH = SHARED / "data" / "crash_repro" / "shrec07_302.off"
TOSCA_MESH = SHARED / "data" / "tosca_isometric_5k" / "vtx_5k" / "cat0.off"
CRASH_VERTICES = [396, 608, 9293, 9529, 9869, 10784]


def angle_sum(V: np.ndarray, fan: np.ndarray, center: int) -> float:
    """Sum of the corner angles at ``center`` of the faces ``fan`` (radians)."""
    other = np.array([[c for c in face if c != center] for face in fan])
    p, q = V[other[:, 0]] - V[center], V[other[:, 1]] - V[center]
    return float(np.arctan2(np.linalg.norm(np.cross(p, q), axis=1), np.einsum("ij,ij->i", p, q)).sum())


def length_of(path: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())


@pytest.fixture(scope="module")
def disc():
    return mesh_from_arrays(*flat_disc())


@pytest.fixture(scope="module")
def sphere():
    return mesh_from_arrays(*icosphere(4))


def irregular_sphere(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(V, F) of a closed irregular mesh: valence-3 vertices, slivers, edge lengths varying > 20x.

    Points on the unit sphere, dense in one cap and sparse elsewhere (convex hull, outward
    faces); then random faces split at a point near one of their edges (valence-3 vertices and
    slivers), some of them twice.
    """
    rng = np.random.default_rng(seed)
    P = rng.normal(size=(400, 3))
    P /= np.linalg.norm(P, axis=1, keepdims=True)
    cap = rng.normal(size=(1200, 3)) * [0.15, 0.15, 1.0] + [0.0, 0.0, 3.0]
    P = np.vstack([P, cap / np.linalg.norm(cap, axis=1, keepdims=True)])
    hull = ConvexHull(P)
    F = hull.simplices.copy()
    flip = np.einsum("ij,ij->i", np.cross(P[F[:, 1]] - P[F[:, 0]], P[F[:, 2]] - P[F[:, 0]]), P[F].mean(axis=1)) < 0
    F[flip] = F[flip][:, ::-1]
    V = list(P)
    faces = [list(f) for f in F]
    for _ in range(2):
        for f in rng.choice(len(faces), size=len(faces) // 4, replace=False):
            a, b, c = faces[f]
            w = rng.uniform(0.001, 0.05)  # near edge a-b: a sliver
            t = rng.uniform(0.2, 0.8)
            point = (1 - w) * ((1 - t) * V[a] + t * V[b]) + w * V[c]
            V.append(point)
            v = len(V) - 1
            faces[f] = [a, b, v]
            faces.append([b, c, v])
            faces.append([c, a, v])
    return np.asarray(V), np.asarray(faces, dtype=np.int64)


@pytest.fixture(scope="module", params=[0, 1])
def irregular(request):
    return mesh_from_arrays(*irregular_sphere(request.param))


def test_ray_on_a_plane_is_a_straight_line_at_the_angle(disc):
    index = patch_index(disc)
    e1, e2, _ = center_frame(disc, index, 0)
    for angle in (0.0, 0.3, 1.0, 2.5, 4.0, 6.0, -1.0):
        path = trace_ray(disc, index, 0, angle, 0.6)
        chord = path[-1] - path[0]
        assert length_of(path) == pytest.approx(0.6, rel=1e-12)
        assert np.linalg.norm(chord) == pytest.approx(0.6, rel=1e-9)  # straight
        assert abs(wrap(np.arctan2(chord @ e2, chord @ e1) - angle)) < 1e-9


def test_ray_on_a_sphere_is_a_great_circle(sphere):
    index = patch_index(sphere)
    for center in (0, 100, 1000, 2000):
        for angle in (0.5, 2.0, 5.0):
            path = trace_ray(sphere, index, center, angle, 1.2)
            assert length_of(path) == pytest.approx(1.2, rel=1e-12)
            normal = np.cross(path[0], path[-1])
            normal /= np.linalg.norm(normal)
            assert np.abs(path @ normal).max() < 0.01  # in a plane through the centre
            arc = np.arccos(np.clip(path[0] @ path[-1] / np.linalg.norm(path[-1]), -1, 1))
            assert arc == pytest.approx(1.2, rel=0.01)


def test_ray_angle_is_intrinsic_under_bending(disc):
    """Rolling the flat disc onto a cylinder (an isometry) leaves the ray's unrolled path in place."""
    radius = 0.5
    x, y = disc.vertices[:, 0], disc.vertices[:, 1]
    rolled = mesh_from_arrays(np.c_[radius * np.sin(x / radius), y, radius * (1 - np.cos(x / radius))], disc.faces)
    flat_index, rolled_index = patch_index(disc), patch_index(rolled)
    for angle in (0.4, 1.9, 3.3):
        flat = trace_ray(disc, flat_index, 0, angle, 0.6)[-1]
        end = trace_ray(rolled, rolled_index, 0, angle, 0.6)[-1]
        unrolled = np.array([radius * np.arctan2(end[0], radius - end[2]), end[1]])
        assert np.linalg.norm(unrolled - flat[:2]) < 0.01


def test_angle_zero_leaves_beside_the_smallest_neighbour(irregular):
    """Polar angle 0 is the projected edge to the smallest neighbour carried by the least-squares
    tangent frame (on a flat fan that edge itself, see the plane test): on a curved irregular
    fan a little off the edge, so the ray passes beside the neighbour instead of through it."""
    index = patch_index(irregular)
    V = irregular.vertices
    off, through = [], []
    for center in range(0, irregular.n_vertices, 5):
        fan = irregular.faces[(irregular.faces == center).any(axis=1)]
        if abs(angle_sum(V, fan, center) - 2 * np.pi) < 1e-6:
            continue  # a flat fan (a vertex inserted in a face): angle 0 is the edge itself
        ring = np.unique(fan)
        smallest = int(ring[ring != center].min())
        e = V[smallest] - V[center]
        path = trace_ray(irregular, index, center, 0.0, 1.5 * float(np.linalg.norm(e)))
        chord = path[1] - path[0]
        off.append(np.degrees(np.arccos(np.clip(chord @ e / np.linalg.norm(chord) / np.linalg.norm(e), -1, 1))))
        through.append(np.linalg.norm(path - V[smallest], axis=1).min() < 1e-9 * np.linalg.norm(e))
    assert len(off) > 100
    assert np.mean(through) < 0.01
    assert np.percentile(off, 90) < 2.0  # by little: near the edge's own angle


def test_ray_refuses_bad_arguments(sphere):
    index = patch_index(sphere)
    with pytest.raises(PatchError):
        trace_ray(sphere, index, 0, np.nan, 1.0)
    with pytest.raises(PatchError):
        trace_ray(sphere, index, 0, 0.0, 0.0)


def test_irregular_meshes_rays_reach_full_length_everywhere(irregular):
    """Fuzz: every valence-3 vertex and every 4th one, random angles; a closed mesh never cuts a ray short."""
    index = patch_index(irregular)
    lengths = np.linalg.norm(
        irregular.vertices[irregular.faces[:, [1, 2, 0]]] - irregular.vertices[irregular.faces], axis=2
    )
    assert lengths.max() / lengths.min() > 20
    valence = np.bincount(irregular.faces.reshape(-1))
    assert (valence == 3).sum() > 50
    rng = np.random.default_rng(0)
    centers = np.union1d(np.flatnonzero(valence == 3), np.arange(0, irregular.n_vertices, 4))
    for center in centers:
        path = trace_ray(irregular, index, int(center), float(rng.uniform(-7, 7)), 0.3)
        assert np.isfinite(path).all()
        assert length_of(path) == pytest.approx(0.3, rel=1e-9)
        radii = np.linalg.norm(path, axis=1)
        assert radii.max() < 1 + 1e-9 and radii.min() > 0.9  # on the hull of the sphere


def test_irregular_meshes_rings_are_aligned_and_flag_failures(irregular):
    """Rings at 150 vertices, valence-3 ones first: no exception, statuses valid, the OK rings of a
    point start on one ray."""
    valence = np.bincount(irregular.faces.reshape(-1))
    centers = np.argsort(valence, kind="stable")[:150]
    assert (valence[centers] == 3).sum() > 50
    rings = compute_rings(irregular, centers, 0.25, processes=1)
    assert set(np.unique(rings.status)) <= {int(s) for s in RingStatus}
    assert rings.ok.mean() > 0.95
    angles = tangent_angles(irregular, rings)[rings.ok]  # (n_ok, Nr, Ns)
    between = np.abs(wrap(angles[:, 0, 0] - angles[:, -1, 0]))
    assert np.degrees(np.median(between)) < 3.0
    failed = rings.status == RingStatus.FAILED
    assert np.isnan(rings.positions[failed]).any(axis=(2, 3)).any(axis=1).all()


POTPOURRI3D_RAYS = """
import sys
import numpy as np
import potpourri3d as pp3d

data = np.load(sys.argv[1])
V, F, length = data["V"], data["F"], float(data["length"])
bx, by, _ = pp3d.MeshVectorHeatSolver(V, F).get_tangent_frames()  # the tracer's tangent frames
tracer = pp3d.GeodesicTracer(V, F)
ends = []
for c, e1, angle in zip(data["centers"], data["e1"], data["angles"]):
    turn = np.arctan2(e1 @ by[c], e1 @ bx[c]) + angle  # e1 as potpourri3d reads it, then rotated
    path = tracer.trace_geodesic_from_vertex(int(c), length * (np.cos(turn) * bx[c] + np.sin(turn) * by[c]))
    ends.append(np.asarray(path)[-1])
np.save(sys.argv[2], np.asarray(ends))
"""


@pytest.mark.shared
def test_rays_agree_with_potpourri3d_tracer_on_a_tosca_mesh(tmp_path):
    """The rays potpourri3d's GeodesicTracer traces on cat0 (where it works), run in a child
    process: polar angle 0 is ``center_frame``'s ``e1`` as that tracer reads a 3-D direction, and
    the ends of 300 rays (half at angle 0, half at random angles) of 5% of the bounding box
    diagonal agree to 1e-6 of their length (they took a different path at a vertex next to the
    centre at 7% of the points before)."""
    if not TOSCA_MESH.is_file():
        pytest.skip("../shared/data/tosca_isometric_5k is absent")
    mesh = load_mesh(TOSCA_MESH)
    index = patch_index(mesh)
    centers = np.arange(0, mesh.n_vertices, mesh.n_vertices // 150)[:150]
    centers = np.r_[centers, centers]
    angles = np.r_[np.zeros(150), np.random.default_rng(0).uniform(0, 2 * np.pi, 150)]
    length = 0.05 * float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
    e1 = np.stack([center_frame(mesh, index, int(c))[0] for c in centers])
    np.savez(tmp_path / "rays.npz", V=mesh.vertices, F=mesh.faces, centers=centers, e1=e1, angles=angles, length=length)
    done = subprocess.run(
        [sys.executable, "-c", POTPOURRI3D_RAYS, str(tmp_path / "rays.npz"), str(tmp_path / "ends.npy")],
        check=False,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    theirs = np.load(tmp_path / "ends.npy")
    ours = np.stack([trace_ray(mesh, index, int(c), float(a), length)[-1] for c, a in zip(centers, angles)])
    apart = np.linalg.norm(ours - theirs, axis=1) / length
    assert np.mean(apart[:150] < 1e-6) >= 0.99
    assert np.mean(apart[150:] < 1e-6) >= 0.99


@pytest.mark.shared
@pytest.mark.slow
def test_crash_mesh_rings_in_one_process():
    """The SHREC'07 mesh on which potpourri3d's tracer segfaults: rings at the crashing vertices
    and 300 FPS points, serially, in a child process (a crash would show as its exit status)."""
    if not CRASH_MESH.is_file():
        pytest.skip("../shared/data/crash_repro is absent")
    script = textwrap.dedent(f"""
        import numpy as np
        from sirf_viewer.engine.geometry.geodesic import GeodesicSolver
        from sirf_viewer.engine.geometry.mesh import load_mesh
        from sirf_viewer.engine.rings import compute_rings, ring_radius
        from sirf_viewer.engine.geometry.sampling import farthest_point_sampling
        mesh = load_mesh({str(CRASH_MESH)!r})
        solver = GeodesicSolver(mesh)
        points = np.r_[{CRASH_VERTICES!r}, farthest_point_sampling(mesh, 300, graph=solver.edge_graph)]
        rings = compute_rings(mesh, points, ring_radius(mesh, solver=solver), graph=solver.edge_graph,
                              processes=1)
        print(rings.ok[:6].sum(), rings.ok.mean())
    """)
    done = subprocess.run(
        [sys.executable, "-c", script], check=False, capture_output=True, text=True, timeout=600, cwd=REPO_ROOT
    )
    assert done.returncode == 0, done.stderr[-2000:]
    listed_ok, ok_fraction = done.stdout.split()
    assert int(listed_ok) == len(CRASH_VERTICES)
    assert float(ok_fraction) > 0.9
