"""Shape diameter function: known diameters, rigid-motion and scale behaviour, ray rejection."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import icosphere
from sirf_viewer.engine.geometry.mesh import load_mesh, mesh_from_arrays
from sirf_viewer.engine.features.sdf import SDFError, cone_directions, sdf_normalized, shape_diameter
from sirf_viewer.engine.geometry.ops import total_area, vertex_areas


def expected_sphere_sdf(radius: float, n_rays: int = 30, cone_degrees: float = 30.0) -> float:
    """A ray at angle a from the inward normal crosses a sphere along the chord 2 r cos(a)."""
    _, angles = cone_directions(n_rays, cone_degrees)
    chords = 2 * radius * np.cos(angles)
    # one-std-of-median rejection on these chords, then 1/angle weights, as in shape_diameter
    keep = np.abs(chords - np.median(chords)) <= chords.std() * (1 + 1e-9)
    return float(np.sum(chords[keep] / angles[keep]) / np.sum(1 / angles[keep]))


def closed_cylinder(radius: float = 0.5, length: float = 10.0, n_around: int = 48, n_along: int = 160):
    """Closed tube along z (flat capped ends), outward oriented."""
    theta = np.linspace(0, 2 * np.pi, n_around, endpoint=False)
    z = np.linspace(-length / 2, length / 2, n_along)
    ring = np.column_stack([radius * np.cos(theta), radius * np.sin(theta)])
    V = np.vstack([np.column_stack([ring, np.full(n_around, zi)]) for zi in z] + [[[0, 0, z[0]]], [[0, 0, z[-1]]]])
    faces = []
    for i in range(n_along - 1):
        for j in range(n_around):
            a, b = i * n_around + j, i * n_around + (j + 1) % n_around
            c, d = a + n_around, b + n_around
            faces += [[a, b, d], [a, d, c]]
    bottom, top = len(V) - 2, len(V) - 1
    last = (n_along - 1) * n_around
    for j in range(n_around):
        faces.append([bottom, (j + 1) % n_around, j])
        faces.append([top, last + j, last + (j + 1) % n_around])
    return mesh_from_arrays(V, np.array(faces)), z


@pytest.fixture(scope="module")
def sphere():
    return mesh_from_arrays(*icosphere(4))


def test_unit_sphere_is_about_two(sphere):
    sdf = shape_diameter(sphere)
    assert sdf.shape == (sphere.n_vertices,) and sdf.dtype == np.float64
    # the ideal value for the ray pattern (1.966), within 0.5% (polygonal sphere)
    np.testing.assert_allclose(sdf, expected_sphere_sdf(1.0), rtol=5e-3)
    assert abs(sdf.mean() - 2.0) < 0.05


def test_long_cylinder_is_about_twice_the_radius():
    mesh, _ = closed_cylinder(radius=0.5, length=10.0)
    sdf = shape_diameter(mesh)
    z = mesh.vertices[:, 2]
    middle = np.abs(z) < 3.0  # more than 4 radii from the caps
    # a ray at angle a from the inward normal and azimuth p crosses the tube along
    # 2 r cos(a) / (cos^2 a + sin^2 a sin^2 p), between 2 r cos(a) and 2 r / cos(a): ~2 r within 1%
    np.testing.assert_allclose(sdf[middle], 2 * 0.5, rtol=0.01)
    assert sdf[middle].std() < 0.01 * sdf[middle].mean()


def test_rigid_motion_changes_nothing_and_scaling_scales(sphere):
    rng = np.random.default_rng(3)
    V, F = icosphere(3)
    V = V * (1 + 0.3 * np.sin(3 * V[:, [0]]) * np.cos(2 * V[:, [1]])) * [1.5, 1.0, 0.8]
    mesh = mesh_from_arrays(V, F)
    base = shape_diameter(mesh)
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    moved = shape_diameter(mesh_from_arrays(V @ q.T + [10.0, -4.0, 7.0], F))
    scaled = shape_diameter(mesh_from_arrays(V * 250.0, F))
    np.testing.assert_allclose(moved, base, rtol=1e-4)
    np.testing.assert_allclose(scaled / 250.0, base, rtol=1e-4)


def test_deterministic_given_seed_and_seed_matters():
    mesh = mesh_from_arrays(*icosphere(2))
    V = mesh.vertices * [2.0, 1.0, 0.6]
    mesh = mesh_from_arrays(V, mesh.faces)
    a, b = shape_diameter(mesh, seed=5), shape_diameter(mesh, seed=5)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, shape_diameter(mesh, seed=6))


def test_inward_oriented_mesh_gives_the_same_result(sphere):
    flipped = mesh_from_arrays(sphere.vertices, sphere.faces[:, ::-1])
    np.testing.assert_allclose(shape_diameter(flipped), shape_diameter(sphere), rtol=1e-6)


def test_rays_leaving_through_a_wrongly_oriented_face_are_dropped():
    """Two nested spheres, both oriented outwards (wrong for a cavity): rays from the outer shell
    hit the inner sphere's faces from outside (normal against the ray); those rays must be dropped
    (the inner sphere blocks all rays but those at 14.5-15 degrees, which are kept), and vertices
    with no valid ray get their neighbours' values, so the result has no NaN."""
    Vo, Fo = icosphere(3, radius=2.0)
    Vi, Fi = icosphere(3, radius=0.5)
    V = np.vstack([Vo, Vi])
    F = np.vstack([Fo, Fi + len(Vo)])
    # mesh_from_arrays keeps only the largest component, so cast on arrays through a Mesh-like object
    from sirf_viewer.engine.geometry.mesh import Mesh

    mesh = Mesh(V, F, np.arange(len(V)), len(V))
    sdf = shape_diameter(mesh)
    assert np.isfinite(sdf).all()
    outer = sdf[: len(Vo)]
    # without rejection the inner sphere would cut the rays to 2 - 0.5 = 1.5
    np.testing.assert_allclose(np.median(outer), expected_sphere_sdf(2.0), rtol=0.02)


def test_open_mesh_without_hits_is_a_clear_error():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float)
    mesh = mesh_from_arrays(V, np.array([[0, 1, 2], [1, 3, 2]]))
    with pytest.raises(SDFError, match="no ray"):
        shape_diameter(mesh)


def test_bad_parameters(sphere):
    with pytest.raises(ValueError, match="cone_degrees"):
        shape_diameter(sphere, cone_degrees=0.0)
    with pytest.raises(ValueError, match="n_rays"):
        shape_diameter(sphere, n_rays=0)


def test_normalized_sdf_is_scale_invariant(sphere):
    V = sphere.vertices * [1.8, 1.0, 0.7]
    mesh = mesh_from_arrays(V, sphere.faces)
    big = mesh_from_arrays(V * 40.0, sphere.faces)
    raw = shape_diameter(mesh)
    for normalization in ("area", "mean"):
        a = sdf_normalized(mesh, raw, normalization)
        b = sdf_normalized(big, normalization=normalization)
        np.testing.assert_allclose(a, b, rtol=1e-4)
    np.testing.assert_allclose(sdf_normalized(mesh, raw), raw / np.sqrt(total_area(mesh.vertices, mesh.faces)))
    weights = vertex_areas(mesh.vertices, mesh.faces)
    assert np.sum(weights * sdf_normalized(mesh, raw, "mean")) / weights.sum() == pytest.approx(1.0, abs=1e-12)


def test_tosca_sdf_is_plausible(tosca_dir):
    mesh = load_mesh(tosca_dir / "vtx_5k" / "cat0.off")
    sdf = shape_diameter(mesh)
    assert np.isfinite(sdf).all() and (sdf > 0).all()
    diagonal = np.linalg.norm(np.ptp(mesh.vertices, axis=0))
    assert sdf.max() < diagonal
    # thin parts (tail, legs) are thinner than the body: the value spreads over a decade
    assert np.percentile(sdf, 95) > 3 * np.percentile(sdf, 5)
