"""The desktop app under Xvfb: demo start-up, vertex clicks draw rings, load errors, worker + cancel,
correspondence colours, export from the window.

Run with a display (pytest-xvfb starts Xvfb; QT_QPA_PLATFORM=xcb). Do not set PYVISTA_OFF_SCREEN here.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

import numpy as np
import pytest

pytestmark = pytest.mark.gui

if not os.environ.get("DISPLAY"):
    pytest.skip("needs a display (run under Xvfb: pytest-xvfb)", allow_module_level=True)
os.environ.setdefault("QT_QPA_PLATFORM", "xcb")

pytest.importorskip("pytestqt")
from PySide6.QtCore import QPoint, QSettings, Qt  # noqa: E402
from PySide6.QtWidgets import QMessageBox  # noqa: E402

from conftest import icosphere  # noqa: E402
from sirf_viewer.engine.data.demo import write_off  # noqa: E402
from sirf_viewer.engine.progress import report  # noqa: E402
from sirf_viewer.engine.api import viewer as bridge  # noqa: E402
from sirf_viewer.gui.main_window import MainWindow  # noqa: E402
from sirf_viewer.scene.layers import CORRECT_COLOR, NEUTRAL_COLOR, WRONG_COLOR  # noqa: E402

WAIT = 60_000  # ms; the machine is shared, engine jobs can be slow


@dataclass
class FakeMatch:
    source_vertices: np.ndarray
    target_vertices: np.ndarray


@pytest.fixture(scope="module")
def sphere_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("meshes")
    V, F = icosphere(4)
    paths = []
    for name, scale in (("a.off", 1.0), ("b.off", 1.0)):
        write_off(folder / name, V * scale, F)
        paths.append(str(folder / name))
    bad = folder / "broken.off"
    bad.write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n")   # truncated
    return paths[0], paths[1], str(bad)


@pytest.fixture
def errors_dialogs(monkeypatch):
    """Replace QMessageBox.critical so no test blocks on a modal dialog; returns the messages shown."""
    shown: list[str] = []
    monkeypatch.setattr(QMessageBox, "critical", staticmethod(lambda parent, title, text, *a, **k: shown.append(text)))
    return shown


def _window(qtbot, tmp_path, **kwargs) -> MainWindow:
    settings = QSettings(str(tmp_path / "settings.ini"), QSettings.IniFormat)
    window = MainWindow(settings=settings, cache_dir=kwargs.pop("cache_dir", ""), **kwargs)
    qtbot.addWidget(window)
    window.resize(1200, 700)
    window.show()
    qtbot.waitExposed(window)
    return window


def _wait_loaded(qtbot, window, *keys):
    qtbot.waitUntil(lambda: all(window.slots[k].shape is not None for k in keys), timeout=WAIT)


@pytest.fixture
def pair_window(qtbot, tmp_path, sphere_files, errors_dialogs):
    window = _window(qtbot, tmp_path, auto_shading=False)
    window.open_pair(sphere_files[0], sphere_files[1])
    _wait_loaded(qtbot, window, "A", "B")
    yield window
    window.close()


def test_app_starts_on_the_demo_pair(qtbot, tmp_path, errors_dialogs):
    from sirf_viewer.gui.app import make_window

    window = make_window(settings=QSettings(str(tmp_path / "s.ini"), QSettings.IniFormat), cache_dir="",
                         auto_shading=False)
    qtbot.addWidget(window)
    window.show()
    _wait_loaded(qtbot, window, "A", "B")
    assert os.path.basename(window.slots["A"].shape.path) == "demo_a.off"
    assert os.path.basename(window.slots["B"].shape.path) == "demo_b.off"
    for key in "AB":
        assert "shape" in window.slots[key].plotter.actors
    gt = window.ground_truth                     # the demo pair's known map is picked up
    assert gt is not None and gt.source.size == window.slots["A"].shape.mesh.n_vertices
    assert window.recent_files()[:2] == [window.slots["B"].shape.path, window.slots["A"].shape.path]
    assert not errors_dialogs
    window.close()


def _screen_position(plotter, point) -> QPoint:
    renderer = plotter.renderer
    renderer.SetWorldPoint(*point, 1.0)
    renderer.WorldToDisplay()
    x, y, _ = renderer.GetDisplayPoint()
    ratio = plotter.devicePixelRatioF()
    return QPoint(int(round(x / ratio)), int(round(plotter.height() - y / ratio)))


def _front_vertex(plotter, vertices) -> int:
    cam = np.asarray(plotter.camera.position) - np.asarray(plotter.camera.focal_point)
    return int(np.argmax(vertices @ (cam / np.linalg.norm(cam))))


def test_click_on_a_vertex_draws_its_rings(qtbot, pair_window):
    window = pair_window
    slot = window.slots["A"]
    plotter = slot.plotter
    plotter.render()
    mesh = slot.shape.mesh
    target = _front_vertex(plotter, mesh.vertices)
    qtbot.mouseClick(plotter, Qt.LeftButton, pos=_screen_position(plotter, mesh.vertices[target]))
    qtbot.waitUntil(lambda: slot.rings is not None, timeout=WAIT)
    picked = slot.picked
    assert np.linalg.norm(mesh.vertices[picked] - mesh.vertices[target]) < 0.05   # the clicked vertex
    names = sorted(n for n in plotter.actors if n.startswith("rings/click/"))
    assert names == [f"rings/click/{i}" for i in range(4)]                      # Nr ring actors
    assert "pick" in plotter.actors
    diameter = slot.rings.diameter
    assert np.isclose(slot.rings.radii[-1], 0.08 * diameter, rtol=1e-6)
    centre = mesh.vertices[picked]
    for i, name in enumerate(names):
        tube = np.asarray(plotter.actors[name].mapper.dataset.points)
        chord = 2 * np.sin(slot.rings.radii[i] / 2)          # unit sphere: geodesic -> straight distance
        assert abs(np.linalg.norm(tube - centre, axis=1).mean() - chord) < 0.1 * chord + 0.01
    # changing Nr redraws at once with the new count
    window.panel.n_rings.setValue(3)
    qtbot.waitUntil(lambda: slot.rings is not None and slot.rings.radii.size == 3
                    and "rings/click/3" not in plotter.actors, timeout=WAIT)
    assert sorted(n for n in plotter.actors if n.startswith("rings/click/")) == [f"rings/click/{i}" for i in range(3)]


def test_broken_file_shows_the_error_and_keeps_the_mesh(qtbot, pair_window, sphere_files, errors_dialogs):
    window = pair_window
    before = window.slots["A"].shape
    window.open_file("A", sphere_files[2])
    qtbot.waitUntil(lambda: bool(errors_dialogs), timeout=WAIT)
    assert "broken.off" in errors_dialogs[-1] and "truncated" in errors_dialogs[-1]
    assert window.slots["A"].shape is before and "shape" in window.slots["A"].plotter.actors
    window.open_file("A", sphere_files[0] + ".missing.off")
    qtbot.waitUntil(lambda: len(errors_dialogs) == 2, timeout=WAIT)
    assert "no such file" in errors_dialogs[-1]
    assert window.slots["A"].shape is before and window.isVisible()


def _slow_match(calls: list, steps: int = 40, delay: float = 0.02):
    def run_match(a, b, settings, dictionary=None, progress=None):
        calls.append(settings)
        for stage in ("descriptors", "dictionary", "coding", "matching"):
            for k in range(steps + 1):
                report(progress, stage, k / steps)
                time.sleep(delay)
        src = np.arange(0, a.mesh.n_vertices, 50)
        return FakeMatch(src, src.copy())
    return run_match


def test_match_runs_in_the_worker_with_progress_and_cache(qtbot, pair_window, monkeypatch):
    window = pair_window
    calls: list = []
    monkeypatch.setattr(bridge, "run_match", _slow_match(calls, steps=10, delay=0.01))
    seen: list[int] = []
    window.panel.bars["coding"].valueChanged.connect(seen.append)
    qtbot.mouseClick(window.panel.match, Qt.LeftButton)
    assert window.match_view is None and window.compute_jobs   # returned at once: the work is in the thread
    qtbot.waitUntil(lambda: window.match_view is not None, timeout=WAIT)
    assert len(calls) == 1 and max(seen) == 1000 and 0 < min(seen) < 1000  # the bar moved
    assert all(window.panel.bars[s].value() == 1000 for s in ("descriptors", "dictionary", "coding", "matching"))
    assert "lines" in window.corr_plotter.actors and window.tabs.currentIndex() == 1
    assert window.match() is None and len(calls) == 1            # same pair + settings: from the cache
    window.panel.method.setCurrentText("spectral")
    qtbot.waitUntil(lambda: len(calls) == 2 and not window.compute_jobs, timeout=WAIT)  # new settings: computed


def test_cancel_stops_the_match(qtbot, pair_window, monkeypatch):
    window = pair_window
    calls: list = []
    monkeypatch.setattr(bridge, "run_match", _slow_match(calls, steps=400, delay=0.02))
    window.match()
    qtbot.waitUntil(lambda: window.panel.bars["descriptors"].value() > 0, timeout=WAIT)
    assert window.panel.cancel.isEnabled()
    qtbot.mouseClick(window.panel.cancel, Qt.LeftButton)
    qtbot.waitUntil(lambda: not window.compute_jobs, timeout=10_000)   # stopped long before its ~32 s
    assert window.match_view is None and window.panel.stage_label.text() == "cancelled"
    assert window.panel.bars["matching"].value() == 0 and not window.panel.cancel.isEnabled()


def test_correspondence_lines_coloured_by_ground_truth(qtbot, pair_window, monkeypatch):
    window = pair_window
    mesh = window.slots["A"].shape.mesh
    src = np.arange(0, mesh.n_vertices, 97)
    far = np.argmin(mesh.vertices @ mesh.vertices[src].T, axis=0)     # antipodes: error ~ the diameter
    wrong = np.arange(src.size) % 3 == 0
    tgt = np.where(wrong, far, src)
    monkeypatch.setattr(bridge, "run_match", lambda a, b, s, d=None, progress=None: FakeMatch(src, tgt))
    window.set_ground_truth(bridge.GroundTruth(np.arange(mesh.n_vertices), np.arange(mesh.n_vertices), "identity"))
    window.panel.n_lines.setValue(5000)
    window.match("SI-HKS", "raw")
    qtbot.waitUntil(lambda: window.match_view is not None, timeout=WAIT)
    colors = np.asarray(window.corr_plotter.actors["lines"].mapper.dataset.cell_data["colors"])
    rgb = lambda c: np.round(np.array(c) * 255).astype(np.uint8)  # noqa: E731
    assert colors.shape == (src.size, 3)
    assert (colors[wrong] == rgb(WRONG_COLOR)).all() and (colors[~wrong] == rgb(CORRECT_COLOR)).all()
    assert float(window.panel.accuracy.text()) == pytest.approx(1 - wrong.mean(), abs=1e-3)
    errors = window.match_view.errors
    assert (errors[~wrong] < 0.01).all() and (errors[wrong] > 0.5).all()
    window.panel.threshold.setValue(float(np.ceil(np.median(errors[wrong]) * 1000) / 1000))
    colors = np.asarray(window.corr_plotter.actors["lines"].mapper.dataset.cell_data["colors"])
    green = (colors == rgb(CORRECT_COLOR)).all(axis=1)
    assert green[wrong].mean() >= 0.5 and green[~wrong].all()   # lines re-coloured at once
    assert float(window.panel.accuracy.text()) == pytest.approx(green.mean(), abs=1e-3)
    window.panel.n_lines.setValue(10)
    assert window.corr_plotter.actors["lines"].mapper.dataset.n_cells == 10
    # a click on A highlights its match on B and shades B by feature distance (engine call faked: fast)
    asked = []
    monkeypatch.setattr(bridge, "feature_distance_field",
                        lambda a, b, settings, vertex, *rest, **kw: asked.append(vertex) or
                        np.linalg.norm(b.mesh.vertices - b.mesh.vertices[vertex], axis=1))
    window.highlight_source_vertex(int(src[4]))
    assert window.match_view.highlight == 4 and {"pick/a", "pick/b"} <= set(window.corr_plotter.actors)
    qtbot.waitUntil(lambda: window.match_view.distance_b is not None, timeout=WAIT)
    assert asked == [int(src[4])]
    shaded = window.corr_plotter.actors["shape/b"].mapper.dataset
    assert np.allclose(shaded.point_data["values"], window.match_view.distance_b)
    # no ground truth: one neutral colour
    window.set_ground_truth(None)
    window.match("SI-RF", "raw")
    qtbot.waitUntil(lambda: window.match_view is not None and window.match_view.settings.descriptor == "SI-RF",
                    timeout=WAIT)
    colors = np.asarray(window.corr_plotter.actors["lines"].mapper.dataset.cell_data["colors"])
    assert (colors == rgb(NEUTRAL_COLOR)).all() and window.panel.accuracy.text() == "no ground truth"


def test_export_from_the_window(qtbot, pair_window, tmp_path):
    from PIL import Image

    window = pair_window
    width, height = (int(v) for v in window.slots["A"].plotter.window_size)
    out = tmp_path / "a.png"
    assert window.export_view("A", str(out), scale=2.0) == (2 * width, 2 * height)
    with Image.open(out) as png:
        pixels = np.asarray(png.convert("RGB"))
    assert pixels.shape[:2] == (2 * height, 2 * width)
    assert 0.02 < (pixels < 250).any(axis=-1).mean() < 0.98      # the shape and a background
    window.export_view("B", str(tmp_path / "b.png"), scale=1.0, transparent=True)
    with Image.open(tmp_path / "b.png") as png:
        alpha = np.asarray(png)[..., 3]
    assert alpha[0, 0] == 0 and alpha[alpha.shape[0] // 2, alpha.shape[1] // 2] == 255
    with pytest.raises(ValueError, match="Match"):
        window.export_view("correspondence", str(tmp_path / "c.png"))


def test_cameras_link_and_unlink(qtbot, pair_window):
    window = pair_window
    assert window.cameras_linked
    window.panel.link_cameras.setChecked(False)
    assert not window.cameras_linked
    window.slots["A"].plotter.camera.azimuth = 40
    assert window.slots["B"].plotter.camera.azimuth != 40 or not window.cameras_linked
    window.panel.link_cameras.setChecked(True)
    assert window.cameras_linked


def test_drop_a_file_on_view_b(qtbot, pair_window, sphere_files):
    window = pair_window
    old = window.slots["B"].shape
    plotter_b = window.slots["B"].plotter
    window.drop_files([sphere_files[0]], plotter_b.mapToGlobal(plotter_b.rect().center()))
    qtbot.waitUntil(lambda: window.slots["B"].shape is not old, timeout=WAIT)
    assert window.slots["B"].shape.path == sphere_files[0]


def test_feature_points_toggle_shows_fps_rings(qtbot, pair_window):
    pytest.importorskip("sirf_viewer.engine.geometry.sampling")
    window = pair_window
    slot = window.slots["A"]
    window.panel.n_features.setValue(6)
    window.panel.show_features.setChecked(True)
    qtbot.waitUntil(lambda: "rings/fps/3" in slot.plotter.actors and "fps" in slot.plotter.actors, timeout=WAIT)
    counts = [int(slot.plotter.actors[f"rings/fps/{i}"].mapper.dataset.field_data["ring_count"][0])
              for i in range(4)]
    assert counts == [6] * 4            # every FPS point of a sphere has its 4 rings
    window.panel.show_features.setChecked(False)
    assert not any(n.startswith("rings/fps/") or n == "fps" for n in slot.plotter.actors)


def test_real_engine_match_completes_in_the_worker(qtbot, tmp_path, errors_dialogs):
    """No fakes: the engine's pipeline matches two small shapes, errors come from engine.evaluation."""
    pytest.importorskip("sirf_viewer.engine.matching.pipeline")
    V, F = icosphere(3)
    squash = V * [1.0, 0.8, 0.6]                       # an ellipsoid: SI-HKS is not constant on it
    write_off(tmp_path / "e1.off", squash, F)
    write_off(tmp_path / "e2.off", squash * 1.3, F)    # scaled copy: SI-HKS is scale invariant
    window = _window(qtbot, tmp_path, auto_shading=False)
    window.open_pair(str(tmp_path / "e1.off"), str(tmp_path / "e2.off"))
    _wait_loaded(qtbot, window, "A", "B")
    n = window.slots["A"].shape.mesh.n_vertices
    window.set_ground_truth(bridge.GroundTruth(np.arange(n), np.arange(n), "identity"))
    window.panel.n_match_samples.setValue(60)
    window.panel.n_lines.setValue(1000)
    window.match("SI-HKS", "raw")
    qtbot.waitUntil(lambda: window.match_view is not None, timeout=120_000)
    assert not errors_dialogs
    mv = window.match_view
    assert mv.result.source_vertices.size == 60 and mv.errors.shape == (60,)
    colors = np.asarray(window.corr_plotter.actors["lines"].mapper.dataset.cell_data["colors"])
    green = (colors == np.round(np.array(CORRECT_COLOR) * 255).astype(np.uint8)).all(axis=1)
    assert (green == (mv.errors <= 0.15)).all()
    assert float(window.panel.accuracy.text()) == pytest.approx(green.mean(), abs=1e-3)
    window.close()


def test_learned_dictionary_is_used_by_match(qtbot, pair_window, monkeypatch):
    window = pair_window
    learned = object()
    monkeypatch.setattr(bridge, "run_learn", lambda a, b, seed=0, progress=None: (
        [report(progress, "dictionary l=1", k / 5) for k in range(6)], learned)[1])
    used = []

    def run_match(a, b, settings, dictionary=None, progress=None):
        used.append((dictionary, settings.dictionary))
        src = np.arange(0, a.mesh.n_vertices, 200)
        return FakeMatch(src, src)

    monkeypatch.setattr(bridge, "run_match", run_match)
    qtbot.mouseClick(window.panel.learn, Qt.LeftButton)
    qtbot.waitUntil(lambda: window.dictionary is learned, timeout=WAIT)
    assert window.panel.bars["dictionary"].value() == 1000 and "learned" in window.panel.dictionary_label.text()
    window.match("SI-RF", "raw")
    qtbot.waitUntil(lambda: window.match_view is not None, timeout=WAIT)
    assert used[0][0] is learned and used[0][1].startswith("learned:")   # part of the cache key
