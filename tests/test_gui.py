"""The desktop app end to end under Xvfb, through real Qt events (QTest on widgets, mouse events at pixel
positions of the render windows), each test checking what the user sees.

Run with a display (pytest-xvfb starts Xvfb; QT_QPA_PLATFORM=xcb). Do not set PYVISTA_OFF_SCREEN here.
"""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

pytestmark = pytest.mark.gui

if not os.environ.get("DISPLAY"):
    pytest.skip("needs a display (run under Xvfb: pytest-xvfb)", allow_module_level=True)
os.environ.setdefault("QT_QPA_PLATFORM", "xcb")

pytest.importorskip("pytestqt")
from conftest import icosphere
from PySide6.QtCore import QPoint, QSettings, Qt
from PySide6.QtTest import QTest
from PySide6.QtWidgets import QApplication, QFileDialog, QMessageBox

from sirf_viewer.engine.api import viewer
from sirf_viewer.engine.data.demo import write_off
from sirf_viewer.gui.main_window import MainWindow
from sirf_viewer.scene.colorbar import (
    color_bar_title,
    color_bar_viewport,
    legend_labels,
)
from sirf_viewer.scene.layers import (
    CORRECT_COLOR,
    NEUTRAL_COLOR,
    SELECTED_COLOR,
    WRONG_COLOR,
)
from sirf_viewer.scene.picking import screen_bounds, world_to_display

WAIT = 90_000  # ms; the machine is shared, engine jobs can be slow


def rgb(color) -> np.ndarray:
    return np.round(np.array(color) * 255).astype(np.uint8)


@pytest.fixture(scope="module")
def mesh_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("meshes")
    V, F = icosphere(3)
    paths = {}
    for name, verts in (("a", V), ("b", V * [1.0, 0.8, 0.6]), ("big", 40.0 * V + [500.0, -80.0, 20.0])):
        write_off(folder / f"{name}.off", verts, F)
        paths[name] = str(folder / f"{name}.off")
    bad = folder / "broken.off"
    bad.write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n")  # truncated
    paths["bad"] = str(bad)
    return paths


@pytest.fixture
def dialogs(monkeypatch):
    """QMessageBox.critical recorded instead of shown (a modal dialog would block the test)."""
    shown: list[str] = []
    monkeypatch.setattr(QMessageBox, "critical", staticmethod(lambda parent, title, text, *a, **k: shown.append(text)))
    return shown


def make_window(qtbot, tmp_path, **kwargs) -> MainWindow:
    settings = QSettings(str(tmp_path / "settings.ini"), QSettings.IniFormat)
    window = MainWindow(settings=settings, cache_dir="", **kwargs)
    qtbot.addWidget(window)
    window.resize(1200, 700)
    window.show()
    qtbot.waitExposed(window)
    return window


def wait_loaded(qtbot, window, *keys, values=False):
    qtbot.waitUntil(lambda: all(window.shape(k) is not None for k in keys), timeout=WAIT)
    if values:
        qtbot.waitUntil(lambda: all(window.model.sides[k].values is not None for k in keys), timeout=WAIT)


@pytest.fixture
def pair(qtbot, tmp_path, mesh_files, dialogs):
    window = make_window(qtbot, tmp_path, auto_shading=False)
    window.open_pair(mesh_files["a"], mesh_files["b"])
    wait_loaded(qtbot, window, "A", "B")
    yield window
    window.close()


def widget_pos(plotter, point) -> QPoint:
    """Widget pixel of world ``point`` in ``plotter``."""
    x, y, _ = world_to_display(plotter.renderer, point)
    ratio = plotter.devicePixelRatioF()
    return QPoint(int(round(x / ratio)), int(round(plotter.height() - 1 - y / ratio)))


def front_vertex(plotter, vertices) -> int:
    cam = np.asarray(plotter.camera.position) - np.asarray(plotter.camera.focal_point)
    return int(np.argmax(vertices @ (cam / np.linalg.norm(cam))))


def click(qtbot, plotter, pos: QPoint) -> None:
    QTest.mouseClick(plotter, Qt.LeftButton, Qt.NoModifier, pos)


def _type_into(box, text: str) -> None:
    """Select a field's text, type ``text`` over it with real key events, then press Return."""
    box.setFocus()
    box.selectAll()
    QTest.keyClicks(box, text)
    QTest.keyClick(box, Qt.Key_Return)


def hover(widget, pos: QPoint) -> None:
    """A mouse-move event at ``pos`` with no button (QTest.mouseMove warps the X cursor, whose window
    offset is unreliable without a window manager)."""
    from PySide6.QtCore import QEvent, QPointF
    from PySide6.QtGui import QCursor, QMouseEvent

    screen = QApplication.primaryScreen().geometry()
    QCursor.setPos(screen.right() - 2, screen.bottom() - 2)  # the X cursor away from the window: no
    deadline = time.monotonic() + 0.2  # synthetic move of Qt's replaces this one
    while time.monotonic() < deadline:
        QApplication.processEvents()
    event = QMouseEvent(
        QEvent.MouseMove, QPointF(pos), QPointF(widget.mapToGlobal(pos)), Qt.NoButton, Qt.NoButton, Qt.NoModifier
    )
    QApplication.sendEvent(widget, event)


def first_hit(plotter, pos: QPoint, V, F):
    """The first intersection of the camera ray through widget pixel ``pos`` with triangles (V, F), or None."""
    ratio = plotter.devicePixelRatioF()
    x, y = pos.x() * ratio, (plotter.height() - 1 - pos.y()) * ratio
    ren = plotter.renderer
    ends = []
    for z in (0.0, 1.0):
        ren.SetDisplayPoint(x, y, z)
        ren.DisplayToWorld()
        w = np.array(ren.GetWorldPoint())
        ends.append(w[:3] / w[3])
    origin, direction = ends[0], ends[1] - ends[0]
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    e1, e2 = b - a, c - a
    p = np.cross(direction, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > 1e-14
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = origin - a
    u = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    v = (q @ direction) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    if not hit.any():
        return None
    return origin + direction * t[hit].min()


def on_screen_box(plotter, vertices):
    """The mesh's screen box (display pixels) and the 3D viewport's box."""
    box = screen_bounds(plotter.renderer, vertices)
    w, h = plotter.window_size
    x0, y0, x1, y1 = plotter.renderer.GetViewport()
    return box, (x0 * w, y0 * h, x1 * w, y1 * h)


def inside(box, viewport, slack=2.0) -> bool:
    return (
        box[0] >= viewport[0] - slack
        and box[1] >= viewport[1] - slack
        and box[2] <= viewport[2] + slack
        and box[3] <= viewport[3] + slack
    )


# ------------------------------------------------------------------------------------------ workflow


def test_demo_workflow_learn_match_correspondence_click_export(qtbot, tmp_path, dialogs, monkeypatch):
    """The real engine on the demo pair: Learn dictionary -> Match -> Correspondence -> click -> Export."""
    from sirf_viewer.gui.app import make_window as app_window
    from sirf_viewer.gui.export_dialog import ExportDialog

    settings = QSettings(str(tmp_path / "s.ini"), QSettings.IniFormat)
    window = app_window(settings=settings, cache_dir="")
    qtbot.addWidget(window)
    window.resize(1200, 700)
    window.show()
    wait_loaded(qtbot, window, "A", "B", values=True)
    assert window.ground_truth is not None  # the demo map is found
    window.learn_points, window.learn_options = 40, dict(n_bases=6, n_iter=2)
    p = window.panel
    qtbot.mouseClick(p.learn, Qt.LeftButton)
    assert not p.learn.isEnabled() and not p.match.isEnabled() and p.cancel.isEnabled()
    qtbot.waitUntil(lambda: "learned" in p.dictionary_label.text(), timeout=WAIT)
    assert not dialogs and p.bars["dictionary"].value() == 1000
    assert window.dictionary.atoms.shape[0] == 8 if hasattr(window.dictionary, "atoms") else True
    p.n_match_samples.setValue(120)
    qtbot.mouseClick(p.match, Qt.LeftButton)
    assert not p.learn.isEnabled()  # bug 13: Learn is off during a Match
    qtbot.waitUntil(lambda: window.model.match is not None, timeout=4 * WAIT)
    assert not dialogs and window.tabs.currentIndex() == 1
    assert p.stage_label.text() == "matched: SI-RF raw"  # the demo meshes are matched as they are
    mv = window.model.match
    assert mv.settings.dictionary.startswith("learned:") and mv.errors.shape == (120,)
    assert "lines" in window.corr_plotter.actors
    labels = legend_labels(window.corr_plotter)
    assert any("correct" in t for t in labels) and any("wrong" in t for t in labels)
    qtbot.waitUntil(lambda: mv.field is not None, timeout=WAIT)  # feature field computed once, in the background
    qtbot.wait(100)
    a = window.shape("A").mesh
    target = front_vertex(window.corr_plotter, a.vertices)
    click(qtbot, window.corr_plotter, widget_pos(window.corr_plotter, a.vertices[target]))
    qtbot.waitUntil(lambda: mv.distance_b is not None, timeout=10_000)
    assert mv.highlight is not None
    assert window.perf["distance_shading"] < 5.0
    colours = np.asarray(window.corr_plotter.actors["pick/line"].mapper.dataset.cell_data["colors"])
    assert (colours == rgb(SELECTED_COLOR)).all()  # bug 10: "selected", not red
    assert "selected match" in legend_labels(window.corr_plotter)  # ... and the legend says so
    shaded = window.corr_plotter.actors["shape/b"].mapper.dataset.point_data["values"]
    assert np.allclose(shaded, mv.distance_b)
    assert color_bar_title(window.corr_plotter, "shape/b") == "feature distance"

    def accept(dialog):
        dialog.path.setText(str(tmp_path / "out" / os.path.basename(dialog.path.text())))
        dialog.scale.setValue(1.5)
        return True

    os.makedirs(tmp_path / "out")
    monkeypatch.setattr(ExportDialog, "exec", accept)
    window.actions_by_text["Export figure..."].trigger()
    out = tmp_path / "out" / "demo_a_demo_b_correspondence.png"
    assert out.is_file(), os.listdir(tmp_path / "out")
    from PIL import Image

    with Image.open(out) as png:
        w, h = window.corr_plotter.window_size
        assert png.size == (int(round(1.5 * w)), int(round(1.5 * h)))
    assert settings.value("export/folder") == str(tmp_path / "out") and float(settings.value("export/scale")) == 1.5
    window.close()


# ---------------------------------------------------------------------------------------- picking


def test_click_on_the_front_picks_a_front_vertex(qtbot, tmp_path, dialogs):
    """Bug 2: a grid of clicks on the demo shape; each picked vertex lies on the visible surface (the
    first intersection of the camera ray with the mesh), never on the far side."""
    window = make_window(qtbot, tmp_path, auto_shading=False)
    demo_a, demo_b, _ = viewer.demo_files()
    window.open_pair(demo_a, demo_b)
    wait_loaded(qtbot, window, "A", "B")
    plotter, mesh = window.views["A"].plotter, window.shape("A").mesh
    plotter.render()
    box = screen_bounds(plotter.renderer, mesh.vertices)
    diagonal = np.linalg.norm(np.ptp(mesh.vertices, axis=0))
    checked = far = 0
    ratio = plotter.devicePixelRatioF()
    for fx in np.linspace(0.1, 0.9, 7):
        for fy in np.linspace(0.1, 0.9, 5):
            x, y = box[0] + fx * (box[2] - box[0]), box[1] + fy * (box[3] - box[1])
            pos = QPoint(int(x / ratio), int(plotter.height() - 1 - y / ratio))
            hit = first_hit(plotter, pos, mesh.vertices, mesh.faces)
            if hit is None:
                continue
            before = window.model.sides["A"].picked
            click(qtbot, plotter, pos)
            picked = window.model.sides["A"].picked
            assert picked is not None and (
                picked != before or before is None or np.linalg.norm(mesh.vertices[picked] - hit) < 0.05 * diagonal
            )
            checked += 1
            far += np.linalg.norm(mesh.vertices[picked] - hit) > 0.02 * diagonal
    assert checked >= 12 and far == 0
    window.close()


def test_click_draws_rings_and_typed_ring_count_applies_on_enter(qtbot, pair):
    window = pair
    plotter, mesh = window.views["A"].plotter, window.shape("A").mesh
    target = front_vertex(plotter, mesh.vertices)
    click(qtbot, plotter, widget_pos(plotter, mesh.vertices[target]))
    side = window.model.sides["A"]
    qtbot.waitUntil(lambda: side.rings is not None, timeout=WAIT)
    assert np.linalg.norm(mesh.vertices[side.picked] - mesh.vertices[target]) < 0.1
    assert sorted(n for n in plotter.actors if n.startswith("rings/click/")) == [f"rings/click/{i}" for i in range(4)]
    assert "pick" in plotter.actors and window.perf["click_to_rings"] > 0
    chord = 2 * np.sin(side.rings.radii[-1] / 2)  # unit sphere: geodesic -> straight distance
    tube = np.asarray(plotter.actors["rings/click/3"].mapper.dataset.points)
    assert abs(np.linalg.norm(tube - mesh.vertices[side.picked], axis=1).mean() - chord) < 0.1 * chord + 0.01
    box = window.panel.n_rings
    box.setFocus()
    box.selectAll()
    QTest.keyClicks(box, "3")
    qtbot.wait(400)  # typing alone applies nothing (no keyboard tracking)
    assert window.model.rings.n_rings == 4
    QTest.keyClick(box, Qt.Key_Return)
    qtbot.waitUntil(lambda: side.rings is not None and side.rings.radii.size == 3, timeout=WAIT)
    assert "rings/click/3" not in plotter.actors
    p = window.panel
    for box, text in ((p.radius, "0.05"), (p.n_samples, "40")):
        _type_into(box, text)
    p.flush()
    qtbot.waitUntil(lambda: side.rings is not None and side.rings.positions.shape[2] == 40, timeout=WAIT)
    assert side.rings.radii[-1] / side.rings.diameter == pytest.approx(0.05, rel=1e-6)


def test_hover_readout_shows_vertex_and_value(qtbot, pair):
    window = pair
    n = window.shape("A").mesh.n_vertices
    values = np.column_stack([np.arange(n) / n] * 8)
    window.model.set_values("A", window.shape("A"), values)
    plotter, mesh = window.views["A"].plotter, window.shape("A").mesh
    target = front_vertex(plotter, mesh.vertices)
    window.perf.pop("hover_readout", None)
    qtbot.wait(200)  # layout settled
    hover(plotter, widget_pos(plotter, mesh.vertices[target]))
    qtbot.waitUntil(lambda: "hover_readout" in window.perf, timeout=5000)
    qtbot.wait(100)
    text = window.readout.text()
    vid = int(mesh.clean_ids([int(text.split("vertex ")[1].split()[0])])[0])  # the readout shows file ids
    assert np.linalg.norm(mesh.vertices[vid] - mesh.vertices[target]) < 0.1
    assert f"SDF = {values[vid, 0]:.4g}" in text
    hover(plotter, QPoint(2, 2))  # off the shape: empty
    qtbot.waitUntil(lambda: window.readout.text() == "", timeout=5000)


# ---------------------------------------------------------------------------------------- cameras


def test_linked_cameras_show_both_meshes_of_different_scale(qtbot, tmp_path, mesh_files, dialogs):
    """Bug 3: A a unit sphere, B 40x larger and far away; both views show their whole mesh, linked or not,
    after a rotation by mouse drag and after a per-view reset."""
    window = make_window(qtbot, tmp_path, auto_shading=False)
    window.open_file("A", mesh_files["a"])
    wait_loaded(qtbot, window, "A")
    window.open_file("B", mesh_files["big"])
    wait_loaded(qtbot, window, "B")
    assert window.cameras_linked
    qtbot.wait(50)

    def both_whole():
        for key in "AB":
            plotter = window.views[key].plotter
            box, viewport = on_screen_box(plotter, window.shape(key).mesh.vertices)
            if not inside(box, viewport) or box[2] - box[0] < 0.2 * (viewport[2] - viewport[0]):
                return False
        return True

    assert both_whole()
    plotter_a = window.views["A"].plotter
    centre = plotter_a.rect().center()
    QTest.mousePress(plotter_a, Qt.LeftButton, Qt.NoModifier, centre)
    for dx in range(0, 80, 8):
        QTest.mouseMove(plotter_a, centre + QPoint(dx, dx // 3))
    QTest.mouseRelease(plotter_a, Qt.LeftButton, Qt.NoModifier, centre + QPoint(80, 26))
    qtbot.wait(50)
    dir_a = np.asarray(plotter_a.camera.direction)
    dir_b = np.asarray(window.views["B"].plotter.camera.direction)
    assert np.allclose(dir_a, dir_b, atol=1e-6)  # linked: same viewing direction
    assert both_whole()
    from PySide6.QtCore import QPointF
    from PySide6.QtGui import QWheelEvent

    distance, distance_b = plotter_a.camera.distance, window.views["B"].plotter.camera.distance
    wheel = QWheelEvent(
        QPointF(centre),
        QPointF(plotter_a.mapToGlobal(centre)),
        QPoint(0, 0),
        QPoint(0, 120),
        Qt.NoButton,
        Qt.NoModifier,
        Qt.NoScrollPhase,
        False,
    )
    QApplication.sendEvent(plotter_a, wheel)  # the mouse wheel zooms in ...
    qtbot.wait(50)
    ratio = plotter_a.camera.distance / distance
    assert ratio < 0.95  # ... and the linked view B by the same factor
    assert window.views["B"].plotter.camera.distance / distance_b == pytest.approx(ratio, rel=0.02)
    window.views["B"].plotter.camera.zoom(6.0)  # B zoomed far in ...
    qtbot.mouseClick(window.views["B"].reset, Qt.LeftButton)  # ... its Reset button fits it again
    assert both_whole()
    window.panel.link_cameras.setChecked(False)
    window.views["A"].plotter.camera.azimuth = 30
    assert not np.allclose(window.views["A"].plotter.camera.direction, window.views["B"].plotter.camera.direction)
    window.actions_by_text["Reset cameras"].trigger()
    assert both_whole()
    window.close()


# -------------------------------------------------------------------------------------- colour bar


def test_colour_bar_survives_a_reload_and_never_covers_the_mesh(qtbot, tmp_path, mesh_files, dialogs):
    """Bug 4: the bar is there after the mesh is replaced, below the 3D viewport, clear of the mesh's
    screen box -- in the window and in an exported figure."""
    from PIL import Image

    window = make_window(qtbot, tmp_path, auto_shading=True)
    window.open_pair(mesh_files["a"], mesh_files["b"])
    wait_loaded(qtbot, window, "A", "B", values=True)
    old = window.shape("A")
    window.open_file("A", mesh_files["b"])
    qtbot.waitUntil(lambda: window.shape("A") is not old and window.model.sides["A"].values is not None, timeout=WAIT)
    plotter = window.views["A"].plotter
    assert color_bar_title(plotter) == "SDF (A)"
    strip = color_bar_viewport(plotter)
    w, h = plotter.window_size
    box, viewport = on_screen_box(plotter, window.shape("A").mesh.vertices)
    assert strip[3] * h <= viewport[1] + 0.5 and inside(box, viewport)
    plotter.camera.zoom(3.0)  # zoomed in: the mesh is clipped, never covered
    plotter.render()
    assert color_bar_viewport(plotter) == strip
    tick = QPoint(8, window.panel.color_bar.height() // 2)  # on the box itself
    qtbot.mouseClick(window.panel.color_bar, Qt.LeftButton, pos=tick)  # off ...
    assert color_bar_title(plotter) is None and plotter.renderer.GetViewport()[1] == 0.0
    qtbot.mouseClick(window.panel.color_bar, Qt.LeftButton, pos=tick)  # ... and on again
    assert color_bar_title(plotter) == "SDF (A)"
    window.reset_camera("A")
    window.export_view("A", str(tmp_path / "a.png"), scale=2.0)
    with Image.open(tmp_path / "a.png") as png:
        pixels = np.asarray(png.convert("RGB")).astype(int)
    rows = pixels.shape[0]
    split = int(round(rows * (1 - strip[3])))  # image rows are top-down
    bar_part, mesh_part = pixels[split:], pixels[:split]
    colourful = lambda part: (part.max(axis=-1) - part.min(axis=-1) > 60).mean()
    assert colourful(bar_part) > 0.02 and colourful(mesh_part) > 0.02
    window.close()


def test_colour_range_shared_by_default_and_typed(qtbot, pair):
    window = pair
    for key, offset in (("A", 0.0), ("B", 10.0)):
        n = window.shape(key).mesh.n_vertices
        window.model.set_values(key, window.shape(key), np.column_stack([np.linspace(0, 1, n) + offset] * 8))
    ranges = [window.views[k].plotter.actors["shape"].mapper.scalar_range for k in "AB"]
    assert np.allclose(ranges[0], ranges[1]) and ranges[0][0] < 0.1 and ranges[0][1] > 10.9
    p = window.panel
    p.range_mode.setFocus()
    QTest.keyClick(p.range_mode, Qt.Key_End)  # shared -> manual
    assert window.model.shading.range_mode == "manual"
    for box, text in ((p.range_min, "0.25"), (p.range_max, "0.75")):
        _type_into(box, text)
    p.flush()
    for key in "AB":
        assert np.allclose(window.views[key].plotter.actors["shape"].mapper.scalar_range, (0.25, 0.75))
    p.range_mode.setFocus()
    QTest.keyClick(p.range_mode, Qt.Key_Up)  # manual -> auto
    ranges = [window.views[k].plotter.actors["shape"].mapper.scalar_range for k in "AB"]
    assert ranges[0][1] < 1.0 < ranges[1][0]


# ------------------------------------------------------------------------------- toolbar and menus


def test_view_toolbar_style_goto_and_copy(qtbot, pair):
    window = pair
    view = window.views["A"]
    smooth = mesh_pixels(view)
    view.style.setFocus()
    QTest.keyClick(view.style, Qt.Key_Down)
    QTest.keyClick(view.style, Qt.Key_Down)  # smooth -> flat -> wireframe, by keyboard
    assert window.views["A"].plotter.actors["shape"].prop.style == "Wireframe"
    assert mesh_pixels(view).mean() < 0.8 * smooth.mean()  # the background shows through
    QTest.keyClick(view.style, Qt.Key_Up)
    assert window.views["A"].plotter.actors["shape"].prop.interpolation.name.lower() == "flat"
    window.actions_by_text["Cycle surface (smooth/flat/wireframe)"].trigger()
    assert window.model.sides["B"].representation == "wireframe"
    view.goto.setFocus()
    QTest.keyClicks(view.goto, "17")
    QTest.keyClick(view.goto, Qt.Key_Return)
    assert window.model.sides["A"].picked == int(window.shape("A").mesh.clean_ids([17])[0])
    assert "vertex 17" in window.readout.text()
    qtbot.waitUntil(lambda: window.model.sides["A"].rings is not None, timeout=WAIT)
    QApplication.clipboard().clear()
    qtbot.mouseClick(view.copy, Qt.LeftButton)
    image = QApplication.clipboard().image()
    w, h = view.plotter.window_size
    assert (image.width(), image.height()) == (w, h)
    QApplication.clipboard().clear()
    window.actions_by_text["Copy view to clipboard"].trigger()
    assert not QApplication.clipboard().image().isNull()


def mesh_pixels(view) -> np.ndarray:
    """(h, w) bool: pixels of the rendered view that are not the white background."""
    image = view.grab_image()
    pixels = np.frombuffer(image.constBits(), np.uint8).reshape(image.height(), image.bytesPerLine())
    rgb_pixels = pixels[:, : 3 * image.width()].reshape(image.height(), image.width(), 3).astype(int)
    return (rgb_pixels < 235).any(axis=-1)


def test_correspondence_toolbar_style_goto_reset_and_copy(qtbot, pair):
    """Issue 12 item 11 in the correspondence view: smooth / flat / wireframe chosen with the keyboard
    (fewer drawn pixels in wireframe), go to vertex (A's file id, Enter) selects that point's match,
    Reset fits the view again after a zoom, Copy puts the view on the clipboard."""
    from sirf_viewer.engine.matching.pipeline import MatchResult
    from sirf_viewer.model import MatchState

    window = pair
    a, b = window.shape("A"), window.shape("B")
    every = np.arange(a.mesh.n_vertices)
    window.show_match(MatchState(window.match_settings(), MatchResult(every, every, "SI-RF", "raw"), shapes=(a, b)))
    view, plotter = window.corr_view, window.corr_plotter
    assert view.style.isVisible() and view.goto.isVisible()
    qtbot.wait(100)
    smooth = mesh_pixels(view)
    view.style.setFocus()
    QTest.keyClick(view.style, Qt.Key_Down)
    assert window.model.correspondence_representation == "flat"
    assert all(plotter.actors[n].prop.interpolation.name.lower() == "flat" for n in ("shape/a", "shape/b"))
    flat = mesh_pixels(view)
    QTest.keyClick(view.style, Qt.Key_Down)
    assert all(plotter.actors[n].prop.style == "Wireframe" for n in ("shape/a", "shape/b"))
    wire = mesh_pixels(view)
    assert abs(flat.mean() - smooth.mean()) < 0.02 * smooth.mean()  # the same silhouettes ...
    assert wire.mean() < 0.8 * smooth.mean()  # ... and the background shows through the wireframe
    window.actions_by_text["Cycle surface (smooth/flat/wireframe)"].trigger()  # W on this tab: this view
    assert window.model.correspondence_representation == "smooth" and view.style.currentText() == "smooth"
    assert window.model.sides["A"].representation == "smooth"  # the shape views keep theirs
    view.goto.setFocus()
    QTest.keyClicks(view.goto, "17")
    QTest.keyClick(view.goto, Qt.Key_Return)
    mv = window.model.match
    assert mv.highlight == int(a.mesh.clean_ids([17])[0]) and "pick/a" in plotter.actors
    assert window.readout.text().startswith("A: vertex 17")
    pick_a = np.asarray(plotter.actors["pick/a"].mapper.dataset.points).mean(axis=0)
    assert np.linalg.norm(pick_a - a.mesh.vertices[mv.highlight]) < 0.05
    view.goto.clear()
    QTest.keyClicks(view.goto, "99999")
    QTest.keyClick(view.goto, Qt.Key_Return)
    assert "out of range" in window.statusBar().currentMessage() and mv.highlight == 17
    before = mesh_pixels(view).mean()
    plotter.camera.zoom(5.0)
    plotter.render()
    assert mesh_pixels(view).mean() > 1.5 * before
    qtbot.mouseClick(view.reset, Qt.LeftButton)
    assert abs(mesh_pixels(view).mean() - before) < 0.05 * before
    QApplication.clipboard().clear()
    qtbot.mouseClick(view.copy, Qt.LeftButton)
    image = QApplication.clipboard().image()
    assert (image.width(), image.height()) == tuple(plotter.window_size)


def test_file_menu_open_recent_ground_truth_and_errors(qtbot, pair, mesh_files, dialogs, monkeypatch, tmp_path):
    window = pair
    answers = [mesh_files["b"], mesh_files["bad"]]
    monkeypatch.setattr(QFileDialog, "getOpenFileName", staticmethod(lambda *a, **k: (answers.pop(0), "")))
    old = window.shape("A")
    window.actions_by_text["Open A..."].trigger()
    qtbot.waitUntil(lambda: window.shape("A") is not old, timeout=WAIT)
    assert window.shape("A").path == mesh_files["b"]
    kept = window.shape("B")
    window.actions_by_text["Open B..."].trigger()
    qtbot.waitUntil(lambda: bool(dialogs), timeout=WAIT)
    assert "broken.off" in dialogs[-1] and window.shape("B") is kept and "shape" in window.views["B"].plotter.actors
    assert window.recent_files()[0] == mesh_files["b"]
    sub = window.recent_menu.actions()[0].menu()
    sub.actions()[1].trigger()  # recent file as shape B
    qtbot.waitUntil(lambda: window.shape("B") is not kept, timeout=WAIT)
    old_a = window.shape("A")
    window.recent_menu.actions()[1].menu().actions()[0].trigger()  # the one before, as shape A
    qtbot.waitUntil(lambda: window.shape("A") is not old_a, timeout=WAIT)
    assert window.shape("A").path == window.recent_files()[0]
    n = window.shape("A").mesh.n_vertices
    gt = tmp_path / "map.txt"
    np.savetxt(gt, np.column_stack([np.arange(n), np.arange(n)]), fmt="%d")
    monkeypatch.setattr(QFileDialog, "getOpenFileName", staticmethod(lambda *a, **k: (str(gt), "")))
    window.actions_by_text["Load ground truth (map file)..."].trigger()
    assert window.ground_truth is not None and window.ground_truth.source.size == n
    assert "map.txt" in window.panel.ground_truth.text()
    bad_dict = tmp_path / "bad.npz"
    bad_dict.write_bytes(b"not a dictionary")
    monkeypatch.setattr(QFileDialog, "getOpenFileName", staticmethod(lambda *a, **k: (str(bad_dict), "")))
    window.actions_by_text["Load dictionary..."].trigger()
    assert "bad.npz" in dialogs[-1] and window.dictionary is None
    good = viewer.default_dictionary_path()
    monkeypatch.setattr(QFileDialog, "getOpenFileName", staticmethod(lambda *a, **k: (good, "")))
    window.actions_by_text["Load dictionary..."].trigger()
    assert window.dictionary is not None and window.dictionary.atoms.ndim == 4
    assert window.panel.dictionary_label.text() == "dictionary: default_dictionary.npz"
    assert window.match_settings().dictionary == os.path.abspath(good)  # the match uses it


def test_view_menu_tabs_feature_points_and_link(qtbot, pair):
    window = pair
    p = window.panel
    _type_into(p.n_features, "6")
    p.flush()
    window.actions_by_text["Toggle feature points"].trigger()
    plotter = window.views["A"].plotter
    qtbot.waitUntil(lambda: "rings/fps/3" in plotter.actors and "fps" in plotter.actors, timeout=WAIT)
    counts = [int(plotter.actors[f"rings/fps/{i}"].mapper.dataset.field_data["ring_count"][0]) for i in range(4)]
    assert counts == [6] * 4
    tick = QPoint(8, p.show_features.height() // 2)
    qtbot.mouseClick(p.show_features, Qt.LeftButton, pos=tick)  # the checkbox: off
    assert not any(n.startswith("rings/fps/") or n == "fps" for n in plotter.actors)
    window.actions_by_text["Correspondence tab"].trigger()
    assert window.tabs.currentIndex() == 1
    window.actions_by_text["Shapes tab"].trigger()
    assert window.tabs.currentIndex() == 0
    window.actions_by_text["Link cameras"].trigger()
    assert not window.cameras_linked
    window.actions_by_text["Link cameras"].trigger()
    assert window.cameras_linked
    qtbot.mouseClick(p.link_cameras, Qt.LeftButton, pos=QPoint(8, p.link_cameras.height() // 2))
    assert not window.cameras_linked and not p.link_cameras.isChecked()
    qtbot.mouseClick(p.link_cameras, Qt.LeftButton, pos=QPoint(8, p.link_cameras.height() // 2))
    assert window.cameras_linked
    window.actions_by_text["Reset camera A"].trigger()
    window.actions_by_text["Reset camera B"].trigger()
    box, viewport = on_screen_box(window.views["B"].plotter, window.shape("B").mesh.vertices)
    assert inside(box, viewport)


# --------------------------------------------------------------------------------- compute wiring


def alive(pid: int | None) -> bool:
    """True while process ``pid`` runs (not a zombie)."""
    if pid is None:
        return False
    try:
        with open(f"/proc/{pid}/stat") as handle:
            return handle.read().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except OSError:
        return False


def start_real_match(qtbot, window, trigger) -> int:
    """Start a real Match (in the worker process) and wait until its first bar moves; returns the worker pid."""
    trigger()
    qtbot.waitUntil(lambda: any(bar.value() > 0 for bar in window.panel.bars.values()), timeout=WAIT)
    pid = window.compute.worker_pid()
    assert alive(pid)
    return pid


def test_match_progress_cancel_and_menu(qtbot, pair):
    """Compute > Match runs the engine in a worker process (no Qt in it); its progress moves the bars
    of the running stage only; Compute > Cancel stops it, resets the bars and ends the worker."""
    window = pair
    p = window.panel
    pid = start_real_match(qtbot, window, window.actions_by_text["Match"].trigger)
    with open(f"/proc/{pid}/maps") as handle:
        libraries = handle.read()
    assert "libQt6" not in libraries and "PySide6" not in libraries and "libvtk" not in libraries
    assert p.bars["matching"].value() == 0  # only the stages reached move
    assert not p.learn.isEnabled() and not window.learn_action.isEnabled() and p.cancel.isEnabled()
    assert not window.match_action.isEnabled()
    window.actions_by_text["Cancel"].trigger()
    qtbot.waitUntil(lambda: not window.compute_jobs, timeout=10_000)
    assert window.model.match is None and p.stage_label.text() == "cancelled"
    assert all(bar.value() == 0 for bar in p.bars.values())  # bug 13: no stale bars after Cancel
    assert p.learn.isEnabled() and p.match.isEnabled() and not p.cancel.isEnabled()
    qtbot.waitUntil(lambda: not alive(pid), timeout=10_000)
    pid = start_real_match(qtbot, window, lambda: qtbot.mouseClick(p.match, Qt.LeftButton))  # the buttons
    qtbot.mouseClick(p.cancel, Qt.LeftButton)
    qtbot.waitUntil(lambda: not window.compute_jobs, timeout=10_000)
    assert window.model.match is None and p.stage_label.text() == "cancelled" and p.match.isEnabled()
    qtbot.waitUntil(lambda: not alive(pid), timeout=10_000)


def test_a_load_cancels_a_match_that_no_longer_applies(qtbot, pair, mesh_files):
    """A load during a Match is not delayed by it (the Match runs in another process) and cancels it."""
    window = pair
    pid = start_real_match(qtbot, window, window.match)
    old = window.shape("B")
    start = time.monotonic()
    window.open_file("B", mesh_files["a"])
    qtbot.waitUntil(lambda: window.shape("B") is not old, timeout=10_000)
    assert time.monotonic() - start < 5.0  # did not wait behind the match
    assert "shape" in window.views["B"].plotter.actors
    qtbot.waitUntil(lambda: not window.compute_jobs, timeout=10_000)
    assert window.model.match is None and window.panel.stage_label.text() == "cancelled"
    qtbot.waitUntil(lambda: not alive(pid), timeout=10_000)


def test_correspondence_colours_threshold_and_selection(qtbot, pair):
    """A match with known wrong matches (antipodes) shown in the correspondence view: line colours,
    accuracy, a typed threshold that applies on Enter and recolours only the lines, a click that
    selects a match and shades B by feature distance; then Method > spectral re-matches for real."""
    from sirf_viewer.engine.matching.pipeline import MatchResult
    from sirf_viewer.model import MatchState

    window = pair
    a, b = window.shape("A"), window.shape("B")
    mesh = a.mesh
    src = np.arange(0, mesh.n_vertices, 23)
    far = np.argmin(mesh.vertices @ mesh.vertices[src].T, axis=0)  # antipodes: error ~ the diameter
    wrong = np.arange(src.size) % 3 == 0
    result = MatchResult(src, np.where(wrong, far, src), "SI-RF", "raw")
    gt = viewer.GroundTruth(np.arange(mesh.n_vertices), np.arange(mesh.n_vertices), "identity")
    window.set_ground_truth(gt)
    errors = viewer.match_errors(b, gt, result.source_vertices, result.target_vertices, mesh)
    p = window.panel
    for box, text in ((p.n_lines, "5000"), (p.n_match_samples, "120")):
        _type_into(box, text)
    p.flush()
    window.show_match(MatchState(window.match_settings(), result, errors, shapes=(a, b)))
    assert window.tabs.currentIndex() == 1
    lines = lambda: np.asarray(window.corr_plotter.actors["lines"].mapper.dataset.cell_data["colors"])
    assert (lines()[wrong] == rgb(WRONG_COLOR)).all() and (lines()[~wrong] == rgb(CORRECT_COLOR)).all()
    assert float(window.panel.accuracy.text()) == pytest.approx(1 - wrong.mean(), abs=1e-3)
    shape_actor = window.corr_plotter.actors["shape/a"]
    box = window.panel.threshold
    box.setFocus()
    box.selectAll()
    QTest.keyClicks(box, "1")
    assert (lines()[wrong] == rgb(WRONG_COLOR)).all()  # nothing applied while typing
    QTest.keyClick(box, Qt.Key_Return)
    window.panel.flush()
    green = (lines() == rgb(CORRECT_COLOR)).all(axis=1)
    assert (green == (window.model.match.errors <= 1.0)).all() and green[wrong].any()  # re-coloured ...
    assert window.corr_plotter.actors["shape/a"] is shape_actor  # ... without redrawing the shapes
    mv = window.model.match
    qtbot.waitUntil(lambda: mv.field is not None, timeout=WAIT)  # computed once, in the background
    target = front_vertex(window.corr_plotter, mesh.vertices)
    click(qtbot, window.corr_plotter, widget_pos(window.corr_plotter, mesh.vertices[target]))
    qtbot.waitUntil(lambda: mv.distance_b is not None, timeout=10_000)
    assert {"pick/a", "pick/b", "pick/line"} <= set(window.corr_plotter.actors)
    shaded = window.corr_plotter.actors["shape/b"].mapper.dataset.point_data["values"]
    assert np.allclose(shaded, mv.distance_b)
    mesh_b = b.mesh.vertices + (
        np.asarray(window.corr_plotter.actors["shape/b"].mapper.dataset.points) - b.mesh.vertices
    ).mean(axis=0)
    hover(window.corr_plotter, widget_pos(window.corr_plotter, mesh_b[front_vertex(window.corr_plotter, mesh_b)]))
    qtbot.waitUntil(lambda: window.readout.text().startswith("B: vertex"), timeout=5000)
    assert window.readout.text().startswith("B: vertex") and "feature distance" in window.readout.text()
    window.set_ground_truth(None)
    p.method.setFocus()
    QTest.keyClick(p.method, Qt.Key_Down)  # raw -> spectral: a real match, in the worker process
    qtbot.waitUntil(
        lambda: (
            window.model.match is not None
            and window.model.match.settings.method == "spectral"
            and window.model.match.errors is None
        ),
        timeout=4 * WAIT,
    )
    assert (lines() == rgb(NEUTRAL_COLOR)).all() and window.panel.accuracy.text() == "no ground truth"
    assert window.model.match.field is not None  # the field came with the match from the worker
    assert lines().shape[0] == window.model.match.result.source_vertices.size  # all of them (typed 5000)
    p.match_descriptor.setFocus()
    QTest.keyClick(p.match_descriptor, Qt.Key_Down)  # SI-RF -> SI-HKS: matched again
    qtbot.waitUntil(
        lambda: window.model.match is not None and window.model.match.settings.descriptor == "SI-HKS",
        timeout=4 * WAIT,
    )
    assert window.model.match.settings.method == "spectral" and window.model.match.settings.n_samples == 120


def test_learn_menu_runs_the_engine_learner(qtbot, pair):
    """Bug 1: Compute > Learn dictionary reaches the engine's learner with its options (a dictionary
    of 4 bases per dimension comes back); what the worker computed is kept by the app's shapes."""
    window = pair
    window.learn_points, window.learn_options = 30, dict(n_bases=4, n_iter=1)
    assert window.shape("A").analysis.cached_value("descriptors") is None  # no shading in this window
    window.actions_by_text["Learn dictionary"].trigger()
    assert not window.actions_by_text["Match"].isEnabled()
    qtbot.waitUntil(
        lambda: "learned" in window.panel.dictionary_label.text() or bool(window.errors_shown), timeout=4 * WAIT
    )
    assert not window.errors_shown and window.panel.stage_label.text() == "dictionary ready"
    assert window.dictionary.atoms.shape[:2] == (8, 4)
    assert window.shape("A").analysis.cached_value("descriptors").shape == (window.shape("A").mesh.n_vertices, 8)


def test_export_dialog_remembers_folder_size_and_transparency(qtbot, pair, tmp_path):
    from sirf_viewer.gui.export_dialog import ExportDialog

    settings = window_settings = pair.settings
    first = ExportDialog(pair, settings=settings, name_for=pair.default_export_name)
    assert first.path.text().endswith("a_shape.png")  # named after the shape, not figure.png
    first.what.setCurrentIndex(1)
    assert first.path.text().endswith("b_shape.png")
    os.makedirs(tmp_path / "figs")
    first.path.setText(str(tmp_path / "figs" / "x.png"))
    first.scale.setValue(3.0)
    first.transparent.setChecked(True)
    first.remember()
    second = ExportDialog(pair, settings=window_settings, name_for=pair.default_export_name)
    assert os.path.dirname(second.path.text()) == str(tmp_path / "figs")
    assert second.scale.value() == 3.0 and second.transparent.isChecked() and second.what.currentData() == "B"


def test_export_dialog_driven_by_keyboard_and_mouse(qtbot, pair, tmp_path, monkeypatch):
    """File > Export figure... with the real dialog: the view chosen by keyboard, the file by the
    "..." button, the resolution typed, transparency by a click, OK by a click -> a transparent PNG."""
    from PIL import Image
    from PySide6.QtCore import QTimer
    from PySide6.QtWidgets import QDialogButtonBox, QPushButton

    window = pair
    os.makedirs(tmp_path / "figs")
    monkeypatch.setattr(
        QFileDialog, "getSaveFileName", staticmethod(lambda *a, **k: (str(tmp_path / "figs" / "chosen"), ""))
    )
    steps = []

    def drive() -> None:
        dialog = QApplication.activeModalWidget()
        try:
            dialog.what.setFocus()
            QTest.keyClick(dialog.what, Qt.Key_Down)  # Shape A view -> Shape B view
            steps.append(dialog.what.currentData())
            browse = next(b for b in dialog.findChildren(QPushButton) if b.text() == "...")
            qtbot.mouseClick(browse, Qt.LeftButton)
            dialog.scale.setFocus()
            dialog.scale.selectAll()
            QTest.keyClicks(dialog.scale, "2")
            box = dialog.transparent
            qtbot.mouseClick(box, Qt.LeftButton, pos=QPoint(8, box.height() // 2))
            steps.append(box.isChecked())
            qtbot.mouseClick(dialog.findChild(QDialogButtonBox).button(QDialogButtonBox.Ok), Qt.LeftButton)
        finally:
            if dialog.isVisible():
                dialog.reject()

    QTimer.singleShot(300, drive)
    window.actions_by_text["Export figure..."].trigger()  # modal: returns when the dialog is closed
    assert steps == ["B", True]
    out = tmp_path / "figs" / "chosen.png"
    with Image.open(out) as png:
        w, h = window.views["B"].plotter.window_size
        assert png.size == (2 * w, 2 * h) and png.mode == "RGBA"
        alpha = np.asarray(png)[..., 3]
    assert (alpha == 0).mean() > 0.3 and (alpha == 255).mean() > 0.05  # background clear, mesh opaque
    assert window.settings.value("export/folder") == str(tmp_path / "figs")


def test_export_dialog_figure5_runs_four_matches_in_the_worker(qtbot, pair, tmp_path):
    """File > Export figure... > the 2x2 Fig. 5 choice: four real matches (SI-HKS / SI-RF x raw /
    spectral) queued for the worker process, then one PNG of 2x2 panels."""
    from PIL import Image
    from PySide6.QtCore import QTimer
    from PySide6.QtWidgets import QDialogButtonBox

    window = pair
    p = window.panel
    _type_into(p.n_match_samples, "80")
    out = tmp_path / "fig5.png"

    def drive() -> None:
        dialog = QApplication.activeModalWidget()
        try:
            dialog.what.setFocus()
            QTest.keyClick(dialog.what, Qt.Key_End)  # the 2x2 figure
            dialog.path.selectAll()
            dialog.path.setFocus()
            QTest.keyClicks(dialog.path, str(out))
            dialog.scale.setFocus()
            dialog.scale.selectAll()
            QTest.keyClicks(dialog.scale, "1")
            qtbot.mouseClick(dialog.findChild(QDialogButtonBox).button(QDialogButtonBox.Ok), Qt.LeftButton)
        finally:
            if dialog.isVisible():
                dialog.reject()

    QTimer.singleShot(300, drive)
    window.actions_by_text["Export figure..."].trigger()
    assert len(window.compute.pending()) == 4  # the four matches, one worker process at a time
    qtbot.waitUntil(out.exists, timeout=4 * WAIT)
    assert not window.errors_shown
    page = window.tabs.currentWidget()  # the correspondence tab was never shown: the page's size
    with Image.open(out) as png:
        assert abs(png.size[0] - page.width()) < 20 and abs(png.size[1] - page.height()) < 60
        pixels = np.asarray(png.convert("RGB")).astype(int)
    w, h = png.size[0] // 2, png.size[1] // 2  # four panels
    for rows in (slice(0, h), slice(h, 2 * h)):
        for cols in (slice(0, w), slice(w, 2 * w)):
            panel = pixels[rows, cols]
            assert (panel.max(axis=-1) - panel.min(axis=-1) > 60).mean() > 0.001  # coloured lines in each


def test_shading_controls_descriptor_and_colormap(qtbot, pair):
    window = pair
    for key in "AB":
        n = window.shape(key).mesh.n_vertices
        window.model.set_values(key, window.shape(key), np.column_stack([np.arange(n) * (c + 1.0) for c in range(8)]))
    combo = window.panel.descriptor
    combo.setFocus()
    QTest.keyClick(combo, Qt.Key_End)  # the last descriptor (AGD)
    assert combo.currentIndex() == combo.count() - 1
    plotter = window.views["A"].plotter
    shown = np.asarray(plotter.actors["shape"].mapper.dataset.point_data["values"])
    assert np.allclose(shown, np.arange(shown.size) * 8.0)
    assert color_bar_title(plotter) == f"{combo.currentText()} (A)"
    before = plotter.actors["shape"].mapper.lookup_table.GetTableValue(0)
    window.panel.colormap.setFocus()
    QTest.keyClick(window.panel.colormap, Qt.Key_Down)  # viridis -> plasma
    assert window.model.shading.cmap == "plasma"
    assert plotter.actors["shape"].mapper.lookup_table.GetTableValue(0) != before


def drop(window, target, paths) -> None:
    """A drag-enter and a drop of ``paths`` (file URLs) at the centre of widget ``target``."""
    from PySide6.QtCore import QMimeData, QPointF, QUrl
    from PySide6.QtGui import QDragEnterEvent, QDropEvent

    mime = QMimeData()
    mime.setUrls([QUrl.fromLocalFile(p) for p in paths])
    pos = window.mapFromGlobal(target.mapToGlobal(target.rect().center()))
    enter = QDragEnterEvent(QPointF(pos), Qt.CopyAction, mime, Qt.LeftButton, Qt.NoModifier)
    QApplication.sendEvent(window, enter)
    assert enter.isAccepted()
    QApplication.sendEvent(window, QDropEvent(QPointF(pos), Qt.CopyAction, mime, Qt.LeftButton, Qt.NoModifier))


def test_open_demo_vts_ground_truth_drop_and_quit(qtbot, tmp_path, dialogs, monkeypatch, mesh_files):
    window = make_window(qtbot, tmp_path, auto_shading=False)
    window.actions_by_text["Open demo pair"].trigger()
    wait_loaded(qtbot, window, "A", "B")
    assert os.path.basename(window.shape("A").path) == "demo_a.off" and window.ground_truth is not None
    n = window.shape("A").mesh.n_vertices
    for name in ("a.vts", "b.vts"):
        np.savetxt(tmp_path / name, np.arange(1, n + 1, 7), fmt="%d")  # .vts files are 1-based
    answers = [str(tmp_path / "a.vts"), str(tmp_path / "b.vts")]
    monkeypatch.setattr(QFileDialog, "getOpenFileName", staticmethod(lambda *a, **k: (answers.pop(0), "")))
    window.actions_by_text["Load ground truth (.vts pair)..."].trigger()
    assert window.ground_truth.source.size == len(range(1, n + 1, 7)) and "a.vts" in window.ground_truth.label
    old = window.shape("B")
    view_b = window.views["B"]
    drop(window, view_b, [mesh_files["a"]])  # a real drag-enter + drop over view B
    qtbot.waitUntil(lambda: window.shape("B") is not old, timeout=WAIT)
    assert window.shape("B").path == mesh_files["a"] and window.shape("A").path.endswith("demo_a.off")
    pid = start_real_match(qtbot, window, window.match)
    window.actions_by_text["Quit"].trigger()  # quitting during a Match
    qtbot.waitUntil(lambda: not window.isVisible(), timeout=5000)
    assert not window.interactive.running and not window.loader.running and not window.compute.busy
    qtbot.waitUntil(lambda: not alive(pid), timeout=5000)  # the worker process is gone with the window
