"""Scene helpers of the viewer, off-screen (no Qt): surface picking, linked-camera poses, the colour-bar strip."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import icosphere

from sirf_viewer import scene
from sirf_viewer.engine.geometry.mesh import mesh_from_arrays
from sirf_viewer.scene.cameras import Frame, fit_pose, get_pose, set_pose, transfer_pose
from sirf_viewer.scene.colorbar import (
    STRIP_FRACTION,
    color_bar_title,
    color_bar_viewport,
    legend_labels,
)
from sirf_viewer.scene.picking import SurfacePicker, screen_bounds, world_to_display

pv = pytest.importorskip("pyvista")
scene.export.use_egl_if_headless()


@pytest.fixture
def plotter():
    p = pv.Plotter(off_screen=True, window_size=(300, 240))
    yield p
    p.close()


def two_spheres():
    """A front unit sphere and, right behind it on the camera axis, a bigger one (one mesh)."""
    V, F = icosphere(3)
    back = 1.5 * V + [0.0, 0.0, -5.0]
    return np.vstack([V, back]), np.vstack([F, F + len(V)])


def test_surface_picker_returns_the_front_surface(plotter):
    V, F = two_spheres()
    mesh = scene.ShapeLayer("shape", V, F)  # both spheres (engine cleaning would keep one)
    scene.draw_view(plotter, scene.ViewSpec(layers=[mesh]))
    plotter.camera_position = [(0.0, 0.0, 10.0), (0.0, 0.0, -2.0), (0.0, 1.0, 0.0)]
    plotter.render()
    picker = SurfacePicker(plotter.renderer, plotter.actors["shape"])
    hits = 0
    for v in np.flatnonzero(mesh.vertices[:, 2] > 0.5)[::7]:  # front cap of the front sphere
        x, y, _ = world_to_display(plotter.renderer, mesh.vertices[v])
        hit = picker.pick(x, y)
        assert hit is not None and hit.point[2] > 0.3  # never the sphere behind
        assert np.linalg.norm(mesh.vertices[hit.vertex] - mesh.vertices[v]) < 0.15
        assert hit.vertex in F[hit.face]
        hits += 1
    assert hits > 10
    assert picker.pick(2, 2) is None  # background


def test_transfer_pose_maps_a_fit_of_one_shape_to_a_fit_of_the_other():
    small, big = Frame(np.zeros(3), 2.0), Frame(np.array([100.0, -5.0, 3.0]), 80.0)
    pose = fit_pose(small, np.array([1.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    moved = transfer_pose(pose, small, big)
    assert np.allclose(moved.focal_point, big.centre)
    assert np.isclose(
        np.linalg.norm(moved.position - moved.focal_point), 40.0 * np.linalg.norm(pose.position - pose.focal_point)
    )
    direction = lambda p: (p.focal_point - p.position) / np.linalg.norm(p.focal_point - p.position)
    assert np.allclose(direction(moved), direction(pose)) and np.allclose(moved.view_up, pose.view_up)
    back = transfer_pose(moved, big, small)
    assert np.allclose(back.position, pose.position) and np.allclose(back.focal_point, pose.focal_point)


def test_fit_pose_shows_the_whole_shape(plotter):
    V, F = icosphere(2)
    mesh = mesh_from_arrays(40.0 * V + [300.0, 0.0, 0.0], F, "big")
    scene.draw_view(plotter, scene.ViewSpec(layers=[scene.shape_layer(mesh)]), camera=False)
    set_pose(
        plotter.camera,
        fit_pose(
            Frame.of(mesh.vertices),
            np.array([0.0, 0.0, 1.0]),
            np.array([0.0, 1.0, 0.0]),
            view_angle_deg=plotter.camera.view_angle,
        ),
    )
    plotter.renderer.ResetCameraClippingRange()
    plotter.render()
    x0, y0, x1, y1 = screen_bounds(plotter.renderer, mesh.vertices)
    assert x0 >= 0 and y0 >= 0 and x1 <= 300 and y1 <= 240 and (y1 - y0) > 0.3 * 240
    assert np.allclose(get_pose(plotter.camera).focal_point, Frame.of(mesh.vertices).centre)


def test_colour_bar_strip_is_below_the_view_and_goes_with_its_layer(plotter):
    V, F = icosphere(2)
    mesh = mesh_from_arrays(V, F, "s")
    count = plotter.render_window.GetRenderers().GetNumberOfItems
    before = count()
    view = scene.shape_view(mesh, scalars=mesh.vertices[:, 0], title="SDF (A)")
    scene.draw_view(plotter, view)
    assert color_bar_title(plotter) == "SDF (A)"
    assert color_bar_viewport(plotter) == pytest.approx((0.0, 0.0, 1.0, STRIP_FRACTION))
    assert plotter.renderer.GetViewport() == pytest.approx((0.0, STRIP_FRACTION, 1.0, 1.0))
    scene.draw_view(plotter, view)  # redraw: still exactly one strip
    assert count() == before + 1
    plain = scene.shape_view(mesh)
    scene.draw_layer(plotter, plain.layers[0])  # the layer without a bar: strip gone
    assert color_bar_title(plotter) is None and plotter.renderer.GetViewport() == pytest.approx((0, 0, 1, 1))
    assert count() == before


def test_correspondence_view_has_a_legend_and_the_selected_colour(plotter):
    V, F = icosphere(2)
    a, b = mesh_from_arrays(V, F, "a"), mesh_from_arrays(V, F, "b")
    src = np.arange(0, 40)
    view = scene.correspondence_view(a, b, src, src, errors=np.where(src % 2, 0.05, 0.5), highlight=2)
    scene.draw_view(plotter, view)
    labels = legend_labels(plotter)
    assert labels[0].startswith("correct") and labels[1].startswith("wrong") and labels[2] == "selected match"
    colours = np.asarray(plotter.actors["pick/line"].mapper.dataset.cell_data["colors"])
    assert (colours == np.round(np.array(scene.layers.SELECTED_COLOR) * 255)).all()
    assert scene.layers.SELECTED_COLOR not in (scene.CORRECT_COLOR, scene.WRONG_COLOR, scene.NEUTRAL_COLOR)
    plain = scene.correspondence_view(a, b, src, src)
    assert plain.layer("legend").entries[0][0] == "match (no ground truth)"
