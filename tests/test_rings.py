"""Iso-geodesic rings: radii, spacing, circles on a plane, orientation, alignment, status flags."""

from __future__ import annotations

import numpy as np
import potpourri3d as pp3d
import pytest
from scipy.spatial import Delaunay

from conftest import icosphere
from sirf_viewer.engine.geometry.geodesic import GeodesicSolver, edge_graph, geodesic_diameter
from sirf_viewer.engine.geometry.mesh import load_mesh, mesh_from_arrays
from sirf_viewer.engine.geometry.patch import center_frame, local_patch, patch_index
from sirf_viewer.engine.progress import Cancelled
from sirf_viewer.engine.rings.iso_rings import (
    RingParams,
    RingSet,
    RingStatus,
    _level_segments,
    compute_rings,
    explain_rings,
)
from sirf_viewer.engine.geometry.sampling import farthest_point_sampling

SPHERE_CENTERS = [0, 100, 1000, 2000, 2500]


def flat_disc(n: int = 40, seed: int = 0):
    """(V, F) of the unit disc in z = 0: a jittered grid, Delaunay, faces counter-clockwise about +z.

    Vertex 0 is the centre; spacing h = 1/n.
    """
    rng = np.random.default_rng(seed)
    g = np.linspace(-1, 1, 2 * n + 1)
    h = g[1] - g[0]
    P = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    P = P + rng.uniform(-0.25, 0.25, P.shape) * h
    P = P[(np.linalg.norm(P, axis=1) < 1 - 0.3 * h) & (np.linalg.norm(P, axis=1) > 0.3 * h)]
    t = np.linspace(0, 2 * np.pi, int(2 * np.pi / h), endpoint=False)
    P = np.vstack([[0.0, 0.0], P, np.c_[np.cos(t), np.sin(t)]])
    T = Delaunay(P).simplices
    a, b = P[T[:, 1]] - P[T[:, 0]], P[T[:, 2]] - P[T[:, 0]]
    clockwise = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0] < 0
    T[clockwise] = T[clockwise][:, [0, 2, 1]]
    return np.c_[P, np.zeros(len(P))], T


@pytest.fixture(scope="module")
def sphere():
    return mesh_from_arrays(*icosphere(4))  # unit sphere, 2562 vertices, mean edge 0.075


@pytest.fixture(scope="module")
def disc():
    return mesh_from_arrays(*flat_disc())  # ~5200 vertices, mean edge ~0.03


@pytest.fixture(scope="module")
def sphere_rings(sphere):
    return compute_rings(sphere, SPHERE_CENTERS, 0.6)


@pytest.fixture(scope="module")
def disc_rings(disc):
    return compute_rings(disc, [0], 0.6)


def mean_edge(mesh) -> float:
    return float(edge_graph(mesh).data.mean())


def tangent_angles(mesh, rings: RingSet) -> np.ndarray:
    """(n, Nr, Ns) angle of each sample about its centre in the frame of ``center_frame``."""
    index = patch_index(mesh)
    out = np.empty(rings.positions.shape[:3])
    for k, c in enumerate(rings.centers):
        e1, e2, _ = center_frame(mesh, index, int(c))
        rel = rings.positions[k] - mesh.vertices[c]
        out[k] = np.arctan2(rel @ e2, rel @ e1)
    return out


def wrap(angle):
    return np.angle(np.exp(1j * np.asarray(angle)))


# ----------------------------------------------------------------------- shape of the output


def test_fields_shapes_and_dtypes(sphere_rings):
    r = sphere_rings
    n, Nr, Ns = len(SPHERE_CENTERS), 4, 80
    assert r.centers.dtype == np.int64 and r.centers.shape == (n,)
    assert r.radii.shape == (Nr,)
    np.testing.assert_allclose(r.radii, 0.6 * np.arange(1, 5) / 4)
    assert r.positions.shape == (n, Nr, Ns, 3) and r.positions.dtype == np.float64
    assert r.faces.shape == (n, Nr, Ns) and r.faces.dtype == np.int64
    assert r.barycentric.shape == (n, Nr, Ns, 3)
    assert r.status.shape == (n,) and r.status.dtype == np.int8
    assert (r.status == RingStatus.OK).all() and r.ok.all()


def test_barycentric_weights_reproduce_positions(sphere, sphere_rings):
    r = sphere_rings
    assert (r.barycentric >= -1e-12).all()
    np.testing.assert_allclose(r.barycentric.sum(axis=-1), 1.0, atol=1e-12)
    corners = sphere.vertices[sphere.faces[r.faces]]  # (n, Nr, Ns, 3, 3)
    np.testing.assert_allclose(np.einsum("...c,...cx->...x", r.barycentric, corners), r.positions, atol=1e-12)


def test_interpolation_is_exact_for_linear_functions(sphere, sphere_rings):
    A = np.array([[1.0, -2.0], [0.5, 0.0], [3.0, 1.0]])
    values = sphere.vertices @ A + np.array([0.25, -1.0])
    out = sphere_rings.interpolate(sphere.faces, values)
    assert out.shape == (len(SPHERE_CENTERS), 4, 80, 2)
    np.testing.assert_allclose(out, sphere_rings.positions @ A + np.array([0.25, -1.0]), atol=1e-12)
    one = sphere_rings.interpolate(sphere.faces, values[:, 0])
    assert one.shape == (len(SPHERE_CENTERS), 4, 80)
    np.testing.assert_allclose(one, out[..., 0])
    with pytest.raises(ValueError, match="values has"):
        sphere_rings.interpolate(sphere.faces, values[:10])


# ----------------------------------------------------------------------------- geometry


def test_sphere_rings_lie_at_their_great_circle_distance(sphere, sphere_rings):
    """Fast marching is first order: |great-circle distance - d_i| < h/2 (h = mean edge)."""
    r = sphere_rings
    on_sphere = r.positions / np.linalg.norm(r.positions, axis=-1, keepdims=True)
    great_circle = np.arccos(np.clip(np.einsum("nrsx,nx->nrs", on_sphere, sphere.vertices[r.centers]), -1, 1))
    error = np.abs(great_circle - r.radii[None, :, None])
    assert error.max() < 0.5 * mean_edge(sphere)


def test_ring_samples_are_at_d_i_of_the_whole_mesh_fast_marching(sphere, sphere_rings):
    """Local distances equal whole-mesh ones, so the level is hit to rounding."""
    solver = GeodesicSolver(sphere)
    for k, c in enumerate(sphere_rings.centers):
        values = sphere_rings.interpolate(sphere.faces, solver.distance(int(c), "fmm"))[k]
        np.testing.assert_allclose(values, np.broadcast_to(sphere_rings.radii[:, None], values.shape), atol=1e-10)


def test_samples_equally_spaced_along_the_ring(sphere, disc):
    """Samples are equally spaced in arc length along the level-set polyline.

    With 400 samples many consecutive pairs fall in one face, where the ring is straight: their
    distance must be the common spacing (to 1e-9 relative); across a polyline corner the chord
    is shorter than the spacing, never longer. Ns times the spacing is the ring's length, which
    on the sphere is 2 pi sin(d_i) up to the FMM radius error and the polygonal chord deficit.
    """
    params = RingParams(n_samples=400)
    for mesh, centers in ((sphere, [0, 1000]), (disc, [0])):
        r = compute_rings(mesh, centers, 0.6, params)
        chord = np.linalg.norm(np.roll(r.positions, -1, axis=2) - r.positions, axis=-1)
        same_face = r.faces == np.roll(r.faces, -1, axis=2)
        for k in range(len(centers)):
            for i in range(4):
                straight = chord[k, i][same_face[k, i]]
                assert straight.size >= 20
                spacing = np.median(straight)
                np.testing.assert_allclose(straight, spacing, rtol=1e-9)
                assert (chord[k, i] <= spacing * (1 + 1e-9)).all()
                if mesh is sphere:
                    assert 400 * spacing == pytest.approx(2 * np.pi * np.sin(r.radii[i]), rel=0.06)
                else:
                    assert 400 * spacing == pytest.approx(2 * np.pi * r.radii[i], rel=0.06)


def test_rings_on_a_flat_disc_are_circles(disc, disc_rings):
    """Radius within one mean edge length of d_i (first-order FMM on an irregular mesh)."""
    r = disc_rings
    rho = np.linalg.norm(r.positions[0] - disc.vertices[0], axis=-1)  # (Nr, Ns)
    assert np.abs(rho - r.radii[:, None]).max() < mean_edge(disc)
    assert np.abs(r.positions[..., 2]).max() < 1e-12
    # and they go once around the centre
    angles = np.arctan2(r.positions[0, ..., 1], r.positions[0, ..., 0])
    turns = wrap(np.roll(angles, -1, axis=1) - angles).sum(axis=1) / (2 * np.pi)
    np.testing.assert_allclose(turns, 1.0, atol=1e-9)


def test_counter_clockwise_about_the_outward_normal(sphere, sphere_rings, disc, disc_rings):
    for mesh, r in ((sphere, sphere_rings), (disc, disc_rings)):
        angles = tangent_angles(mesh, r)
        step = wrap(np.roll(angles, -1, axis=2) - angles)
        assert (step > 0).all()  # every step turns counter-clockwise
        np.testing.assert_allclose(step.sum(axis=2), 2 * np.pi, atol=1e-9)
    # about +z on the disc (its faces are counter-clockwise seen from +z)
    rel = disc_rings.positions[0] - disc.vertices[0]
    area = np.cross(rel, np.roll(rel, -1, axis=1))[..., 2].sum(axis=1)
    assert (area > 0).all()


def test_orientation_follows_the_face_orientation(disc):
    """Faces flipped: outside is -z, so rings turn clockwise seen from +z."""
    flipped = mesh_from_arrays(disc.vertices, disc.faces[:, ::-1])
    rel = compute_rings(flipped, [0], 0.6).positions[0] - disc.vertices[0]
    area = np.cross(rel, np.roll(rel, -1, axis=1))[..., 2].sum(axis=1)
    assert (area < 0).all()


def test_rings_of_one_point_are_aligned(sphere, sphere_rings, disc, disc_rings):
    """Sample k of every ring lies near direction 2 pi k / Ns (within 4 degrees here)."""
    for mesh, r in ((sphere, sphere_rings), (disc, disc_rings)):
        angles = tangent_angles(mesh, r)
        expected = 2 * np.pi * np.arange(80) / 80
        deviation = np.abs(wrap(angles - expected))
        assert np.degrees(deviation.max()) < 4.0
        between = np.abs(wrap(angles[:, 0] - angles[:, -1]))
        assert np.degrees(between.max()) < 4.0


@pytest.mark.parametrize("start_angle", [0.7, np.pi / 2, np.pi, 4.0, -2.0])
def test_start_angle_rotates_the_start_point(sphere, disc, start_angle):
    for mesh, center, radius in ((sphere, 100, 0.6), (disc, 0, 0.6)):
        base = compute_rings(mesh, [center], radius)
        turned = compute_rings(mesh, [center], radius, start_angle=start_angle)
        a0 = tangent_angles(mesh, base)[0, :, 0]
        a1 = tangent_angles(mesh, turned)[0, :, 0]
        assert np.degrees(np.abs(wrap(a1 - a0 - start_angle)).max()) < 4.0
        # the same ring, only started elsewhere: rolling by the angle gives back the positions
        shift = int(round(wrap(start_angle) % (2 * np.pi) / (2 * np.pi) * 80)) % 80
        rolled = np.roll(base.positions, -shift, axis=2)
        gap = np.linalg.norm(rolled - turned.positions, axis=-1).max()
        spacing = np.linalg.norm(np.diff(base.positions[0, -1], axis=0), axis=-1).max()
        assert gap < 1.0 * spacing


def test_marching_matches_potpourri3d(sphere):
    """The vectorised marching triangles give the points of potpourri3d's MeshMarchingTrianglesSolver."""
    patch = local_patch(sphere, 100, 0.6)
    level = 0.45
    seg = _level_segments(patch, np.array([level]))
    ours = seg.start
    E = pp3d.edges(patch.vertices, patch.faces)
    theirs = []
    for component in pp3d.MeshMarchingTrianglesSolver(patch.vertices, patch.faces).marching_triangles(
        patch.distance, level
    ):
        for edge, t in component:
            a, b = E[edge]
            theirs.append((1 - t[0]) * patch.vertices[a] + t[0] * patch.vertices[b])
    theirs = np.unique(np.round(np.array(theirs), 12), axis=0)
    assert len(theirs) == len(ours)
    gap = np.linalg.norm(ours[:, None] - theirs[None], axis=-1)
    assert gap.min(axis=1).max() < 1e-9 and gap.min(axis=0).max() < 1e-9


# --------------------------------------------------------------------------- status flags


def test_boundary_flag_on_a_disc(disc):
    """Centre off-middle: the outer rings cross the rim (open arcs) or lie beyond it."""
    center = int(np.argmin(np.linalg.norm(disc.vertices - [0.5, 0.0, 0.0], axis=1)))
    r = compute_rings(disc, [0, center], 1.2)
    assert r.status[0] == RingStatus.BOUNDARY and r.status[1] == RingStatus.BOUNDARY
    assert not r.ok.any()
    rho = np.linalg.norm(r.positions[1] - disc.vertices[center], axis=-1)
    inner = r.radii < 0.5 - 2 * mean_edge(disc)  # these rings stay inside the disc
    assert np.isfinite(r.positions[:, inner]).all()
    np.testing.assert_allclose(
        rho[inner], np.broadcast_to(r.radii[inner, None], rho[inner].shape), atol=mean_edge(disc)
    )
    outer = r.radii > 1.0  # these cannot close
    assert np.isnan(r.positions[:, outer]).all() and (r.faces[:, outer] == -1).all()
    assert np.isnan(r.interpolate(disc.faces, disc.vertices[:, 0])[:, outer]).all()


def thin_torus(major: float = 1.5, minor: float = 0.15, n_around: int = 24):
    """(V, F) of a torus with a thin tube, near-equilateral triangles, faces oriented outward."""
    n_major = int(round(n_around * major / minor))
    u = 2 * np.pi * np.arange(n_major) / n_major
    v = 2 * np.pi * np.arange(n_around) / n_around
    U, W = np.meshgrid(u, v, indexing="ij")
    V = np.stack(
        [(major + minor * np.cos(W)) * np.cos(U), (major + minor * np.cos(W)) * np.sin(U), minor * np.sin(W)], axis=-1
    ).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n_major), np.arange(n_around), indexing="ij")
    a = i * n_around + j
    b = ((i + 1) % n_major) * n_around + j
    c = ((i + 1) % n_major) * n_around + (j + 1) % n_around
    d = i * n_around + (j + 1) % n_around
    F = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    tri = V[F]
    volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum()
    return V, (F if volume > 0 else F[:, ::-1])


def test_failed_when_the_level_set_wraps_around_a_thin_part():
    """Rings larger than half the tube's girth wrap around it: no piece encloses the centre."""
    torus = mesh_from_arrays(*thin_torus())
    side = int(np.argmax(torus.vertices[:, 0]))  # outer equator
    r = compute_rings(torus, [side], 0.8)
    assert r.status[0] == RingStatus.FAILED and not r.ok[0]
    lines = explain_rings(torus, side, 0.8)
    failed = np.array([line.endswith("FAILED") for line in lines])
    assert failed[-1] and all("2 leading to the rest of the surface" in line for line in np.array(lines)[failed])
    assert np.isnan(r.positions[0, failed]).all() and (r.faces[0, failed] == -1).all()
    assert not failed[0] and np.isfinite(r.positions[0, ~failed]).all()  # small rings still go around


def test_input_errors(sphere):
    with pytest.raises(ValueError, match="out of range"):
        compute_rings(sphere, [sphere.n_vertices], 0.5)
    with pytest.raises(ValueError, match="radius"):
        compute_rings(sphere, [0], -1.0)
    with pytest.raises(ValueError, match="integer"):
        compute_rings(sphere, [0.5], 0.5)
    with pytest.raises(ValueError, match="n_samples"):
        RingParams(n_samples=2)
    with pytest.raises(ValueError, match="n_rings"):
        RingParams(n_rings=0)
    with pytest.raises(ValueError, match="radius_fraction"):
        RingParams(radius_fraction=0.0)


def test_params_and_progress(sphere):
    seen = []
    r = compute_rings(
        sphere, [0, 1, 2], 0.4, RingParams(n_rings=3, n_samples=16), progress=lambda s, f: seen.append((s, f))
    )
    assert r.positions.shape == (3, 3, 16, 3)
    assert seen[-1] == ("rings", 1.0)

    def cancel(stage, fraction):
        raise Cancelled()

    with pytest.raises(Cancelled):
        compute_rings(sphere, [0, 1, 2], 0.4, progress=cancel)


# ------------------------------------------------------------------------------- TOSCA


def test_tosca_cat0_rings_at_1000_fps_points(tosca_dir):
    """Every point succeeds except where a level set wraps around a thin part (listed if not)."""
    mesh = load_mesh(tosca_dir / "vtx_5k" / "cat0.off")
    solver = GeodesicSolver(mesh)
    radius = RingParams().radius_fraction * geodesic_diameter(solver)
    points = farthest_point_sampling(mesh, 1000, graph=solver.edge_graph)
    rings = compute_rings(mesh, points, radius, graph=solver.edge_graph)
    counts = {s.name: int((rings.status == s).sum()) for s in RingStatus}
    unexplained = []
    for k in np.flatnonzero(~rings.ok):
        lines = explain_rings(mesh, int(points[k]), radius, graph=solver.edge_graph)
        bad = [line for line in lines if not (line.endswith("OK"))]
        if not all(
            "FAILED" in line
            and "leading to the rest of the surface" in line
            and not line.split(" closed, ")[1].startswith(("0 ", "1 "))
            for line in bad
        ):
            unexplained.append("; ".join(bad))
    assert not unexplained, f"status counts {counts}; failures that are not wraps:\n" + "\n".join(unexplained)
    assert counts["BOUNDARY"] == 0  # cat0 is closed
    assert (rings.status == RingStatus.FAILED).mean() < 0.1, counts
    # the start samples of ring 1 and ring 4 point the same way (where the surface is flat enough
    # for a tangent-plane angle to mean something: all rings project to loops around the centre)
    index = patch_index(mesh)
    gaps = []
    for k in np.flatnonzero(rings.ok):
        e1, e2, _ = center_frame(mesh, index, int(points[k]))
        rel = rings.positions[k] - mesh.vertices[points[k]]
        angle = np.arctan2(rel @ e2, rel @ e1)
        if np.allclose(wrap(np.roll(angle, -1, axis=1) - angle).sum(axis=1), 2 * np.pi):
            gaps.append(abs(wrap(angle[0, 0] - angle[-1, 0])))
    assert len(gaps) > 500
    assert np.degrees(np.median(gaps)) < 5.0
    # valid rings sit exactly on the whole-mesh fast-marching levels
    for k in np.flatnonzero(rings.ok)[:5]:
        values = rings.interpolate(mesh.faces, solver.distance(int(points[k]), "fmm"))[k]
        np.testing.assert_allclose(values, np.broadcast_to(rings.radii[:, None], values.shape), atol=1e-8)
