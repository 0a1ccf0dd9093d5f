"""Scene layer: layers built from engine-like data, drawn into a plain off-screen pyvista.Plotter."""

from __future__ import annotations


import numpy as np
import pytest

from conftest import icosphere
from sirf_viewer import scene
from sirf_viewer.engine.geometry.mesh import mesh_from_arrays
from sirf_viewer.scene.build import choose_lines, tube_radius_for
from sirf_viewer.scene.layers import CORRECT_COLOR, NEUTRAL_COLOR, WRONG_COLOR

pv = pytest.importorskip("pyvista")
scene.export.use_egl_if_headless()


def _rgb(color) -> np.ndarray:
    return np.round(np.array(color) * 255).astype(np.uint8)


@pytest.fixture(scope="module")
def spheres():
    V, F = icosphere(3)
    return mesh_from_arrays(V, F, "a"), mesh_from_arrays(1.5 * V + [0.0, 2.0, 0.0], F, "b")


def _circle_rings(n_points=2, n_rings=3, n_samples=40) -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, n_samples, endpoint=False)
    P = np.zeros((n_points, n_rings, n_samples, 3))
    for i in range(n_rings):
        r = 0.1 * (i + 1)
        P[:, i, :, 0], P[:, i, :, 1] = r * np.cos(t), r * np.sin(t)
    P[:, :, :, 2] = np.arange(n_points)[:, None, None]
    return P


def test_correspondence_colors_follow_the_threshold():
    errors = np.array([0.0, 0.15, 0.151, 0.9, np.nan])
    colors = scene.correspondence_colors(errors, 0.15, 5)
    assert colors.dtype == np.uint8 and colors.shape == (5, 3)
    assert (colors[0] == _rgb(CORRECT_COLOR)).all() and (colors[1] == _rgb(CORRECT_COLOR)).all()
    assert (colors[2] == _rgb(WRONG_COLOR)).all() and (colors[3] == _rgb(WRONG_COLOR)).all()
    assert (colors[4] == _rgb(NEUTRAL_COLOR)).all()  # unknown error: neutral
    assert (scene.correspondence_colors(None, 0.15, 3) == _rgb(NEUTRAL_COLOR)).all()
    with pytest.raises(ValueError):
        scene.correspondence_colors(errors, 0.15, 4)


def test_side_by_side_offset_separates_the_shapes(spheres):
    a, b = spheres
    offset = scene.side_by_side_offset(a.vertices, b.vertices)
    moved = b.vertices + offset
    assert moved[:, 0].min() > a.vertices[:, 0].max()
    centre_a = (a.vertices.max(0) + a.vertices.min(0)) / 2
    centre_b = (moved.max(0) + moved.min(0)) / 2
    assert np.allclose(centre_a[1:], centre_b[1:])


def test_pair_layout_fits_the_viewport():
    V, F = icosphere(2)
    long_shape = V * [3.0, 1.0, 0.3]  # a long animal: length x, height y, thin z
    toward, up = scene.build.natural_axes(long_shape)
    assert np.allclose(toward, [0, 0, 1]) and np.allclose(up, [0, 1, 0])
    stacked = scene.side_by_side_offset(long_shape, long_shape, aspect=1.6, toward=toward, up=up)
    assert stacked[1] < -2.0 and abs(stacked[0]) < 1e-9  # below A in a wide window
    compact = V * [1.0, 1.1, 0.3]  # about as wide as high on screen
    toward, up = scene.build.natural_axes(compact)
    assert np.allclose(up, [1, 0, 0])  # the shorter remaining axis is taken as up
    right = np.cross(up, toward)
    beside = scene.side_by_side_offset(compact, compact, aspect=1.6, toward=toward, up=up)
    assert beside @ right > 2.0 * 1.1 and abs(beside @ up) < 1e-9  # to the right in a wide window
    tall = scene.side_by_side_offset(compact, compact, aspect=0.5, toward=toward, up=up)
    assert tall @ up < -2.0 and abs(tall @ right) < 1e-9  # below in a tall window
    assert np.allclose(
        scene.side_by_side_offset(long_shape, long_shape),
        [6.0 + 0.25 * np.linalg.norm(np.ptp(long_shape, axis=0)), 0, 0],
    )  # no aspect: always to the right (+x seen from +z)


def test_rings_layers_one_per_level_and_failed_points_dropped():
    P = _circle_rings(n_points=3, n_rings=4)
    layers = scene.rings_layers(P, np.array([True, False, True]), 0.01, prefix="r")
    assert [layer.name for layer in layers] == ["r/0", "r/1", "r/2", "r/3"]
    assert all(layer.polylines.shape == (2, 40, 3) for layer in layers)
    assert np.allclose(layers[1].polylines, P[[0, 2], 1])
    with pytest.raises(ValueError):
        scene.rings_layers(P[0], None, 0.01)


def test_choose_lines_is_a_deterministic_subset():
    chosen = choose_lines(100, 10, seed=3)
    assert chosen.size == 10 and np.unique(chosen).size == 10 and chosen.max() < 100
    assert (choose_lines(100, 10, seed=3) == chosen).all()
    assert (choose_lines(5, 10) == np.arange(5)).all()
    assert choose_lines(5, 0).size == 0


def test_view_spec_put_replaces_and_drop_removes():
    view = scene.ViewSpec()
    view.put(scene.TextLayer("t", "one"))
    view.put(scene.TextLayer("rings/0", "x"))
    view.put(scene.TextLayer("t", "two"))
    assert [layer.name for layer in view.layers] == ["t", "rings/0"] and view.layer("t").text == "two"
    assert view.drop("rings/") == ["rings/0"] and view.layer("rings/0") is None


def test_draw_view_puts_every_layer_into_a_plain_plotter(spheres):
    a, b = spheres
    view = scene.shape_view(a, scalars=a.vertices[:, 2], title="SDF")
    for layer in scene.rings_layers(_circle_rings(1, 3), None, tube_radius_for(a.vertices)):
        view.put(layer)
    view.put(scene.point_layer(a.vertices[0], "pick", radius=0.02))
    plotter = pv.Plotter(off_screen=True, window_size=(120, 90))
    try:
        scene.draw_view(plotter, view)
        assert {"shape", "pick", "rings/0", "rings/1", "rings/2"} <= set(plotter.actors)
        tubes = plotter.actors["rings/2"].mapper.dataset
        radial = np.linalg.norm(tubes.points[:, :2], axis=1)
        # tube surface around a circle of radius 0.3 with the given tube radius
        assert abs(radial.mean() - 0.3) < tube_radius_for(a.vertices)
        from sirf_viewer.scene.colorbar import color_bar_title

        assert color_bar_title(plotter, "shape") == "SDF"
        scene.draw_view(plotter, scene.shape_view(a))  # re-drawing clears the old layers
        assert "rings/0" not in plotter.actors
    finally:
        plotter.close()


def test_correspondence_view_lines_and_colours(spheres):
    a, b = spheres
    src = np.arange(0, 40)
    errors = np.where(src % 2 == 0, 0.05, 0.5)
    view = scene.correspondence_view(a, b, src, src, errors=errors, threshold=0.15, n_lines=100, highlight=3)
    lines = view.layer("lines")
    offset = view.offset_b
    assert np.allclose(view.layer("shape/b").offset, offset)
    assert abs(offset @ view.toward) < 1e-9  # beside A on screen, not behind it
    assert np.allclose(lines.starts, a.vertices[src]) and np.allclose(lines.ends, b.vertices[src] + offset)
    assert (lines.colors[0::2] == _rgb(CORRECT_COLOR)).all() and (lines.colors[1::2] == _rgb(WRONG_COLOR)).all()
    assert view.layer("pick/a") is not None and view.layer("pick/b") is not None
    plotter = pv.Plotter(off_screen=True, window_size=(160, 90))
    try:
        scene.draw_view(plotter, view)
        drawn = plotter.actors["lines"].mapper.dataset
        assert drawn.n_cells == 40
        assert (np.asarray(drawn.cell_data["colors"]) == lines.colors).all()
    finally:
        plotter.close()
    few = scene.correspondence_view(a, b, src, src, errors=errors, n_lines=7)
    assert len(few.layer("lines").starts) == 7
    with pytest.raises(ValueError):
        scene.correspondence_view(a, b, src, src[:-1])
