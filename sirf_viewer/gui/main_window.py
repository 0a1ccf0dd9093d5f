"""The sirf-viewer main window: two shape views, a correspondence view, controls, status bar.

Threads: engine work runs on two :class:`~sirf_viewer.gui.worker.TaskRunner` threads
(``compute`` for loading, descriptors, learning and matching; ``rings`` for the quick
ring requests of clicks, so a click never waits behind a long match). Results come back
by signal; only this (GUI) thread touches a plotter.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any, Callable, Optional

import numpy as np
from PySide6.QtCore import QSettings, QStandardPaths, Qt
from PySide6.QtGui import QAction, QKeySequence
from PySide6.QtWidgets import (QDockWidget, QFileDialog, QMainWindow, QMessageBox, QScrollArea, QSplitter,
                               QTabWidget, QWidget, QVBoxLayout, QLabel)
from pyvistaqt import QtInteractor

from sirf_viewer import scene
from sirf_viewer.scene.build import bbox_diagonal, tube_radius_for

from sirf_viewer.engine.api import viewer as bridge
from .cache import ResultCache, cache_key
from .panel import ControlPanel, stage_bar
from .worker import TaskRunner

MESH_FILTER = "Meshes (*.off *.obj *.ply *.stl);;All files (*)"
MAX_RECENT = 8
FIG5_PANELS = (("SI-HKS", "raw"), ("SI-RF", "raw"), ("SI-HKS", "spectral"), ("SI-RF", "spectral"))


@dataclass
class ShapeSlot:
    """One side (A or B): its data, its view and what is drawn there."""

    key: str
    plotter: Any
    shape: Optional[bridge.LoadedShape] = None
    values: Optional[np.ndarray] = None          # (n_vertices, 8) per-vertex descriptors
    view: scene.ViewSpec = field(default_factory=scene.ViewSpec)
    picked: Optional[int] = None                 # clicked cleaned vertex id
    ring_job: int = 0
    fps_job: int = 0
    rings: Optional[bridge.RingResult] = None


@dataclass
class MatchView:
    """The match shown in the correspondence view."""

    settings: bridge.MatchSettings
    result: Any
    errors: Optional[np.ndarray]
    highlight: Optional[int] = None
    distance_b: Optional[np.ndarray] = None
    memo: dict = field(default_factory=dict)     # B's candidate features, kept between clicks


def _nearest_vertex(vertices: np.ndarray, point) -> int:
    return int(np.argmin(np.einsum("ij,ij->i", vertices - point, vertices - point)))


class MainWindow(QMainWindow):
    """The viewer window.

    Parameters
    ----------
    settings : QSettings or None
        Where the recent-files list lives (tests pass a temporary INI file).
    cache_dir : str or None
        Disk cache of results; default: the user's cache location. ``""`` keeps the cache in memory.
    auto_shading : bool
        Compute the per-vertex descriptors of each loaded shape in the background (SDF shading).
    """

    def __init__(self, settings: Optional[QSettings] = None, cache_dir: Optional[str] = None,
                 auto_shading: bool = True) -> None:
        super().__init__()
        self.auto_shading = auto_shading
        self.setWindowTitle("sirf-viewer")
        self.resize(1400, 820)
        self.settings = settings or QSettings("sirf-viewer", "sirf-viewer")
        if cache_dir is None:
            cache_dir = os.path.join(QStandardPaths.writableLocation(QStandardPaths.CacheLocation), "results")
        self.cache = ResultCache(cache_dir or None)
        self.compute = TaskRunner("sirf-compute", self)
        self.ring_runner = TaskRunner("sirf-rings", self)
        self.demo = bridge.demo_files()
        self.ground_truth: Optional[bridge.GroundTruth] = None
        self.dictionary: Any = None
        self.dictionary_name = ""              # "" = the shipped default (if any); else a path or "learned:..."
        self.match_view: Optional[MatchView] = None
        self.compute_jobs: list[int] = []
        self.errors_shown: list[str] = []       # every error message shown (for tests and the log)
        self._build_ui()
        self._build_menus()
        self._connect()
        self.setAcceptDrops(True)

    # ------------------------------------------------------------------ UI

    def _make_plotter(self, parent) -> QtInteractor:
        plotter = QtInteractor(parent)
        plotter.set_background("white")
        plotter.enable_lightkit()
        plotter.add_axes(interactive=False, line_width=2)
        return plotter

    def _build_ui(self) -> None:
        self.tabs = QTabWidget()
        pair = QSplitter(Qt.Horizontal)
        self.slots: dict[str, ShapeSlot] = {}
        for key in ("A", "B"):
            holder = QWidget()
            box = QVBoxLayout(holder)
            box.setContentsMargins(0, 0, 0, 0)
            title = QLabel(f"Shape {key}")
            title.setAlignment(Qt.AlignCenter)
            box.addWidget(title)
            plotter = self._make_plotter(holder)
            box.addWidget(plotter.interactor if hasattr(plotter, "interactor") else plotter, 1)
            pair.addWidget(holder)
            self.slots[key] = ShapeSlot(key, plotter)
            self.slots[key].title = title  # type: ignore[attr-defined]
        self.tabs.addTab(pair, "Shapes")
        self.corr_plotter = self._make_plotter(self)
        self.tabs.addTab(self.corr_plotter, "Correspondence")
        self.setCentralWidget(self.tabs)
        self.panel = ControlPanel(bridge.descriptor_names())
        if bridge.default_dictionary_path():
            self.panel.dictionary_label.setText("dictionary: shipped default (default_dictionary.npz)")
        scroll = QScrollArea()
        scroll.setWidget(self.panel)
        scroll.setWidgetResizable(True)
        dock = QDockWidget("Controls", self)
        dock.setObjectName("controls")
        dock.setWidget(scroll)
        dock.setFeatures(QDockWidget.DockWidgetMovable | QDockWidget.DockWidgetFloatable)
        self.addDockWidget(Qt.RightDockWidgetArea, dock)
        self.statusBar().showMessage("Open two shapes (File > Open A / Open B) or drop files on the views")
        for key, slot in self.slots.items():
            slot.plotter.enable_point_picking(callback=lambda point, k=key: self._on_pick(k, point),
                                              left_clicking=True, picker="point", show_message=False,
                                              show_point=False, tolerance=0.01)
        self.corr_plotter.enable_point_picking(callback=self._on_corr_pick, left_clicking=True, picker="point",
                                               show_message=False, show_point=False, tolerance=0.01)
        self._camera_observers: list = []
        self._set_cameras_linked(True)

    def _action(self, menu, text: str, slot: Callable, shortcut=None) -> QAction:
        action = QAction(text, self)
        if shortcut is not None:
            action.setShortcut(QKeySequence(shortcut))
        action.triggered.connect(slot)
        menu.addAction(action)
        return action

    def _build_menus(self) -> None:
        bar = self.menuBar()
        file_menu = bar.addMenu("&File")
        self._action(file_menu, "Open &A...", lambda: self.choose_file("A"), QKeySequence.Open)
        self._action(file_menu, "Open &B...", lambda: self.choose_file("B"), "Ctrl+Shift+O")
        self._action(file_menu, "Open &demo pair", self.open_demo, "Ctrl+D")
        self.recent_menu = file_menu.addMenu("Open &recent")
        self._refresh_recent()
        file_menu.addSeparator()
        self._action(file_menu, "Load &ground truth (map file)...", self.choose_ground_truth_map, "Ctrl+G")
        self._action(file_menu, "Load ground truth (.vts pair)...", self.choose_ground_truth_vts)
        self._action(file_menu, "Load dictionary...", self.choose_dictionary)
        file_menu.addSeparator()
        self._action(file_menu, "&Export figure...", self.show_export_dialog, "Ctrl+E")
        file_menu.addSeparator()
        self._action(file_menu, "&Quit", self.close, QKeySequence.Quit)
        view_menu = bar.addMenu("&View")
        self._action(view_menu, "&Reset cameras", self.reset_cameras, "R")
        self._action(view_menu, "&Link cameras", lambda: self.panel.link_cameras.toggle(), "Ctrl+L")
        self._action(view_menu, "Toggle &feature points", lambda: self.panel.show_features.toggle(), "F")
        self._action(view_menu, "Shapes tab", lambda: self.tabs.setCurrentIndex(0), "Ctrl+1")
        self._action(view_menu, "Correspondence tab", lambda: self.tabs.setCurrentIndex(1), "Ctrl+2")
        compute_menu = bar.addMenu("&Compute")
        self._action(compute_menu, "&Learn dictionary", self.learn_dictionary, "Ctrl+Shift+L")
        self._action(compute_menu, "&Match", self.match, "Ctrl+M")
        self._action(compute_menu, "&Cancel", self.cancel, "Esc")

    def _connect(self) -> None:
        p = self.panel
        p.descriptor.currentIndexChanged.connect(lambda *_: self.redraw_shading())
        p.colormap.currentIndexChanged.connect(lambda *_: self.redraw_shading())
        p.color_bar.toggled.connect(lambda *_: self.redraw_shading())
        p.link_cameras.toggled.connect(self._set_cameras_linked)
        for box in (p.radius, p.n_rings, p.n_samples):
            box.valueChanged.connect(lambda *_: self.refresh_rings())
        p.show_features.toggled.connect(lambda *_: self.refresh_feature_rings())
        p.n_features.valueChanged.connect(lambda *_: self.refresh_feature_rings())
        p.learn.clicked.connect(self.learn_dictionary)
        p.match.clicked.connect(self.match)
        p.cancel.clicked.connect(self.cancel)
        p.threshold.valueChanged.connect(lambda *_: self.redraw_correspondence(keep_camera=True))
        p.n_lines.valueChanged.connect(lambda *_: self.redraw_correspondence(keep_camera=True))
        p.match_descriptor.currentIndexChanged.connect(lambda *_: self._rematch())
        p.method.currentIndexChanged.connect(lambda *_: self._rematch())
        self.compute.job_ended.connect(self._on_compute_ended)

    def _rematch(self) -> None:
        """A different feature or method while a match is shown: show that one (cached or computed)."""
        if self.match_view is not None and not self.compute_jobs:
            self.match()

    # ------------------------------------------------------------- errors

    def show_error(self, title: str, message: str) -> None:
        """A modal error dialog (the app keeps running); also logged in :attr:`errors_shown`."""
        self.errors_shown.append(message)
        self.statusBar().showMessage(f"{title}: {message.splitlines()[0]}", 10000)
        QMessageBox.critical(self, title, message)

    # ------------------------------------------------------------ loading

    def choose_file(self, key: str) -> None:
        start = self.settings.value("last_dir", os.getcwd())
        path, _ = QFileDialog.getOpenFileName(self, f"Open shape {key}", str(start), MESH_FILTER)
        if path:
            self.open_file(key, path)

    def open_demo(self) -> None:
        if not self.demo:
            self.show_error("Demo pair", "the demo pair (sirf_viewer/assets/demo_a.off, demo_b.off) is not available")
            return
        self.open_pair(self.demo[0], self.demo[1])

    def open_pair(self, path_a: Optional[str], path_b: Optional[str]) -> None:
        if path_a:
            self.open_file("A", path_a)
        if path_b:
            self.open_file("B", path_b)

    def open_file(self, key: str, path: str) -> int:
        """Load ``path`` as shape ``key`` in the background; returns the job id."""
        path = os.path.abspath(os.fspath(path))
        self.statusBar().showMessage(f"Loading {os.path.basename(path)} as shape {key}...")
        return self.compute.submit(lambda progress: bridge.load_shape(path),
                                   done=lambda shape: self._on_loaded(key, shape),
                                   error=lambda msg: self._on_load_failed(key, path, msg))

    def _on_load_failed(self, key: str, path: str, message: str) -> None:
        kept = self.slots[key].shape
        tail = f"\n\nShape {key} still shows {os.path.basename(kept.path)}." if kept else ""
        self.show_error("Cannot open mesh", f"{os.path.basename(path)} could not be loaded:\n{message}{tail}")

    def _on_loaded(self, key: str, shape: bridge.LoadedShape) -> None:
        slot = self.slots[key]
        slot.shape, slot.values, slot.picked, slot.rings = shape, None, None, None
        slot.ring_job = slot.fps_job = 0
        slot.title.setText(f"Shape {key}: {os.path.basename(shape.path)}  ({shape.mesh.n_vertices} vertices)")
        self.match_view = None
        self.corr_plotter.clear_actors()
        self.panel.accuracy.setText("-")
        self._add_recent(shape.path)
        self.settings.setValue("last_dir", os.path.dirname(shape.path))
        slot.view = scene.shape_view(shape.mesh)
        scene.draw_view(slot.plotter, slot.view, camera=True)
        slot.plotter.render()
        self._update_ground_truth()
        self._update_status()
        cached = self.cache.get(cache_key("values", shape.mesh.content_hash))
        if not self.auto_shading:
            pass
        elif cached is not None:
            self._on_values(key, shape, cached)
        else:
            self._track(self.compute.submit(lambda progress: bridge.shading_values(shape, progress),
                                            done=lambda values: self._on_values(key, shape, values),
                                            error=lambda msg: self._on_values_failed(key, msg),
                                            progress=self._on_progress, cancelled=self._on_cancelled))
        self.ring_runner.submit(lambda progress: bridge.warm_up_rings(shape),
                                error=lambda msg: None)  # a failure here shows again on the first click
        self.refresh_feature_rings(only=key)

    def _on_values(self, key: str, shape, values: np.ndarray) -> None:
        slot = self.slots[key]
        self.cache.put(cache_key("values", shape.mesh.content_hash), values)
        if slot.shape is shape:
            slot.values = np.asarray(values)
            self.redraw_shading(only=key)

    def _on_values_failed(self, key: str, message: str) -> None:
        self.statusBar().showMessage(f"Descriptors of shape {key} unavailable: {message.splitlines()[0]}", 10000)

    def _update_status(self) -> None:
        parts = []
        for key, slot in self.slots.items():
            if slot.shape:
                m = slot.shape.mesh
                parts.append(f"{key}: {os.path.basename(slot.shape.path)} ({m.n_vertices} v, {m.n_faces} f)")
        gt = f" | ground truth: {self.ground_truth.label}" if self.ground_truth else ""
        self.statusBar().showMessage("  ".join(parts) + gt)

    # -------------------------------------------------------- drag & drop

    def dragEnterEvent(self, event) -> None:  # noqa: N802 (Qt name)
        if event.mimeData().hasUrls():
            event.acceptProposedAction()

    def dropEvent(self, event) -> None:  # noqa: N802
        paths = [u.toLocalFile() for u in event.mimeData().urls() if u.isLocalFile()]
        self.drop_files(paths, self.mapToGlobal(event.position().toPoint()))
        event.acceptProposedAction()

    def drop_files(self, paths: list[str], global_pos=None) -> None:
        """Two files: A and B. One file: the view under ``global_pos`` (B if over the right view, else A)."""
        if not paths:
            return
        if len(paths) >= 2:
            self.open_pair(paths[0], paths[1])
            return
        key = "A"
        if global_pos is not None:
            widget_b = self.slots["B"].plotter
            local = widget_b.mapFromGlobal(global_pos)
            if widget_b.rect().contains(local):
                key = "B"
        self.open_file(key, paths[0])

    # ------------------------------------------------------------ recent

    def recent_files(self) -> list[str]:
        value = self.settings.value("recent", [])
        if isinstance(value, str):
            value = [value]
        return [str(v) for v in (value or [])]

    def _add_recent(self, path: str) -> None:
        recent = [path] + [p for p in self.recent_files() if p != path]
        self.settings.setValue("recent", recent[:MAX_RECENT])
        self._refresh_recent()

    def _refresh_recent(self) -> None:
        self.recent_menu.clear()
        for path in self.recent_files():
            sub = self.recent_menu.addMenu(os.path.basename(path))
            sub.setToolTip(path)
            for key in ("A", "B"):
                action = QAction(f"as shape {key}", self)
                action.triggered.connect(lambda _=False, k=key, p=path: self.open_file(k, p))
                sub.addAction(action)
        self.recent_menu.setEnabled(bool(self.recent_files()))

    # ------------------------------------------------------------ cameras

    def _set_cameras_linked(self, linked: bool) -> None:
        a, b = self.slots["A"].plotter, self.slots["B"].plotter
        for iren, tag in self._camera_observers:
            iren.RemoveObserver(tag)
        self._camera_observers = []
        if linked:
            b.renderer.camera = a.renderer.camera
            for src, dst in ((a, b), (b, a)):
                iren = src.iren.interactor
                tag = iren.AddObserver("InteractionEvent", lambda *_, d=dst: d.render())
                self._camera_observers.append((iren, tag))
            b.render()
        else:
            camera = a.renderer.camera.copy() if hasattr(a.renderer.camera, "copy") else None
            if camera is not None:
                b.renderer.camera = camera
            b.render()

    @property
    def cameras_linked(self) -> bool:
        return self.slots["A"].plotter.renderer.camera is self.slots["B"].plotter.renderer.camera

    def reset_cameras(self) -> None:
        from sirf_viewer.scene.draw import apply_camera

        for slot in self.slots.values():
            if slot.shape is not None:
                apply_camera(slot.plotter, scene.shape_view(slot.shape.mesh))
            slot.plotter.render()
        if self.match_view is not None:
            apply_camera(self.corr_plotter, self.correspondence_spec())
        self.corr_plotter.render()

    # ------------------------------------------------------------ shading

    def shading_index(self) -> int:
        return self.panel.descriptor.currentIndex()

    def redraw_shading(self, only: Optional[str] = None) -> None:
        """Re-shade the shapes with the chosen descriptor, colormap and colour bar."""
        index = self.shading_index()
        name = self.panel.descriptor.currentText()
        for key, slot in self.slots.items():
            if (only and key != only) or slot.shape is None:
                continue
            values = None if slot.values is None else slot.values[:, index]
            old = slot.view.layer("shape")
            if old is not None and old.scalar_bar_title and old.scalar_bar_title in slot.plotter.scalar_bars:
                slot.plotter.remove_scalar_bar(old.scalar_bar_title, render=False)
            layer = scene.shape_layer(slot.shape.mesh, scalars=values,
                                      title=name if self.panel.color_bar.isChecked() else None,
                                      cmap=self.panel.colormap.currentText())
            layer.scalar_bar_title = f"{name} ({key})" if layer.scalar_bar_title else None
            slot.view.put(layer)
            scene.draw_layer(slot.plotter, layer)
            slot.plotter.render()

    # -------------------------------------------------------------- rings

    def ring_params(self):
        p = self.panel
        return bridge.ring_params(p.n_rings.value(), p.n_samples.value(), p.radius.value())

    def _on_pick(self, key: str, point) -> None:
        slot = self.slots[key]
        if slot.shape is None or point is None:
            return
        self.pick_vertex(key, _nearest_vertex(slot.shape.mesh.vertices, np.asarray(point, dtype=float)))

    def pick_vertex(self, key: str, vertex: int) -> None:
        """Draw the rings of cleaned vertex ``vertex`` on shape ``key`` (computed on the ring thread)."""
        slot = self.slots[key]
        slot.picked = int(vertex)
        shape = slot.shape
        radius = 0.006 * bbox_diagonal(shape.mesh.vertices)
        layer = scene.point_layer(shape.mesh.vertices[vertex], "pick", radius=radius)
        slot.view.put(layer)
        scene.draw_layer(slot.plotter, layer)
        slot.plotter.render()
        self._request_rings(key)

    def _request_rings(self, key: str) -> None:
        slot = self.slots[key]
        if slot.shape is None or slot.picked is None:
            return
        try:
            params = self.ring_params()
        except (ValueError, ImportError) as exc:
            self.statusBar().showMessage(f"rings unavailable: {exc}", 8000)
            return
        shape, vertex = slot.shape, slot.picked
        self.ring_runner.cancel(slot.ring_job) if slot.ring_job else None
        job = self.ring_runner.submit(
            lambda progress: bridge.compute_ring_set(shape, np.array([vertex]), params, progress),
            done=lambda rings: self._on_rings(key, shape, job, rings, "rings/click"),
            error=lambda msg: self.statusBar().showMessage(f"rings: {msg.splitlines()[0]}", 8000))
        slot.ring_job = job

    def _on_rings(self, key: str, shape, job: int, rings: bridge.RingResult, prefix: str) -> None:
        slot = self.slots[key]
        current = slot.ring_job if prefix == "rings/click" else slot.fps_job
        if slot.shape is not shape or job != current:
            return  # stale: the user clicked again or loaded another shape
        if prefix == "rings/click":
            slot.rings = rings
        for name in slot.view.drop(prefix + "/"):
            scene.remove_layer(slot.plotter, name)
        layers = scene.rings_layers(rings.positions, rings.ok, tube_radius_for(shape.mesh.vertices), prefix=prefix)
        for layer in layers:
            slot.view.put(layer)
            scene.draw_layer(slot.plotter, layer)
        if prefix == "rings/click" and not rings.ok.all():
            self.statusBar().showMessage(f"shape {key}: the rings of vertex {slot.picked} could not be traced "
                                         "(boundary or too large a radius)", 8000)
        elif prefix == "rings/click":
            self.statusBar().showMessage(
                f"shape {key}: vertex {slot.picked}, ring radii " +
                ", ".join(f"{r / rings.diameter:.3f}" for r in rings.radii) + " of the geodesic diameter", 8000)
        slot.plotter.render()

    def refresh_rings(self) -> None:
        for key in self.slots:
            self._request_rings(key)
        self.refresh_feature_rings()

    def refresh_feature_rings(self, only: Optional[str] = None) -> None:
        """Show (or hide) the FPS feature points of both shapes with their rings."""
        show = self.panel.show_features.isChecked()
        for key, slot in self.slots.items():
            if (only and key != only) or slot.shape is None:
                continue
            if not show:
                slot.fps_job = 0
                for name in slot.view.drop("rings/fps/") + slot.view.drop("fps"):
                    scene.remove_layer(slot.plotter, name)
                slot.plotter.render()
                continue
            try:
                params = self.ring_params()
            except (ValueError, ImportError) as exc:
                self.statusBar().showMessage(f"rings unavailable: {exc}", 8000)
                return
            shape, n = slot.shape, self.panel.n_features.value()
            job = self.ring_runner.submit(
                lambda progress, s=shape: bridge.feature_rings(s, n, params, 0, progress),
                done=lambda rings, k=key, s=shape: self._on_feature_rings(k, s, rings),
                error=lambda msg: self.statusBar().showMessage(f"feature points: {msg.splitlines()[0]}", 8000))
            slot.fps_job = job

    def _on_feature_rings(self, key: str, shape, rings: bridge.RingResult) -> None:
        slot = self.slots[key]
        if slot.shape is not shape or not self.panel.show_features.isChecked():
            return
        layer = scene.point_layer(shape.mesh.vertices[rings.centers], "fps", radius=0.005 * bbox_diagonal(
            shape.mesh.vertices))
        slot.view.put(layer)
        scene.draw_layer(slot.plotter, layer)
        self._on_rings(key, shape, slot.fps_job, rings, "rings/fps")

    # ------------------------------------------------------------ compute

    def _track(self, job: int) -> int:
        self.compute_jobs.append(job)
        self.panel.cancel.setEnabled(True)
        return job

    def _on_compute_ended(self, job: int) -> None:
        if job in self.compute_jobs:
            self.compute_jobs.remove(job)
        if not self.compute_jobs:
            self.panel.cancel.setEnabled(False)
            self.panel.learn.setEnabled(True)
            self.panel.match.setEnabled(True)

    def _on_progress(self, stage: str, fraction: float) -> None:
        bar = self.panel.bars[stage_bar(stage)]
        bar.setValue(int(round(1000 * fraction)))
        self.panel.stage_label.setText(f"{stage}: {100 * fraction:.0f}%")

    def _on_cancelled(self) -> None:
        self.panel.stage_label.setText("cancelled")
        self.statusBar().showMessage("Cancelled", 5000)

    def cancel(self) -> None:
        """Stop every running or queued compute job at its next progress report."""
        for job in list(self.compute_jobs):
            self.compute.cancel(job)
        if self.compute_jobs:
            self.panel.stage_label.setText("cancelling...")

    def _pair(self):
        a, b = self.slots["A"].shape, self.slots["B"].shape
        if a is None or b is None:
            self.show_error("Shapes missing", "open both shape A and shape B first")
            return None
        return a, b

    def match_settings(self, descriptor: Optional[str] = None, method: Optional[str] = None) -> bridge.MatchSettings:
        p = self.panel
        return bridge.MatchSettings(descriptor=descriptor or p.match_descriptor.currentText(),
                                    method=method or p.method.currentText(),
                                    n_samples=p.n_match_samples.value(), seed=0,
                                    dictionary=self.dictionary_name or bridge.default_dictionary_tag())

    def learn_dictionary(self) -> None:
        """Learn an SISC dictionary from shapes A and B in the background."""
        pair = self._pair()
        if pair is None:
            return
        a, b = pair
        key = cache_key("dictionary", a.mesh.content_hash, b.mesh.content_hash)
        cached = self.cache.get(key)
        if cached is not None:
            self._on_learned(cached, key)
            return
        self.panel.reset_bars()
        self.panel.learn.setEnabled(False)
        self._track(self.compute.submit(lambda progress: bridge.run_learn(a, b, 0, progress),
                                        done=lambda d: self._on_learned(d, key), progress=self._on_progress,
                                        error=lambda msg: self.show_error("Learning failed", msg),
                                        cancelled=self._on_cancelled))

    def _on_learned(self, dictionary, key: str) -> None:
        self.cache.put(key, dictionary)
        self.dictionary, self.dictionary_name = dictionary, f"learned:{key}"
        self.panel.dictionary_label.setText("dictionary: learned from A and B")
        self.panel.stage_label.setText("dictionary ready")

    def choose_dictionary(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self, "Load dictionary", "", "Dictionaries (*.npz);;All files (*)")
        if not path:
            return
        try:
            self.dictionary = bridge.load_dictionary(path)
        except Exception as exc:  # noqa: BLE001 - shown to the user
            self.show_error("Cannot load dictionary", f"{os.path.basename(path)}: {exc}")
            return
        self.dictionary_name = os.path.abspath(path)
        self.panel.dictionary_label.setText(f"dictionary: {os.path.basename(path)}")

    def match(self, descriptor: Optional[str] = None, method: Optional[str] = None,
              then: Optional[Callable[[MatchView], None]] = None, show: bool = True) -> Optional[int]:
        """Match A to B with the chosen (or given) feature and method; cached by content hashes + settings.

        Returns the job id, or None when the result came from the cache (shown at once).
        """
        pair = self._pair()
        if pair is None:
            return None
        a, b = pair
        settings = self.match_settings(descriptor, method)
        gt = self.ground_truth
        key = cache_key("match", a.mesh.content_hash, b.mesh.content_hash, settings.key())
        err_key = cache_key("errors", key, None if gt is None else (gt.label, gt.source.tobytes(), gt.target.tobytes()))
        dictionary = self.dictionary

        def finish(payload) -> None:
            result, errors = payload
            self.cache.put(key, result)
            if errors is not None:
                self.cache.put(err_key, errors)
            if self.slots["A"].shape is not a or self.slots["B"].shape is not b:
                return  # a shape was replaced while matching: the result is cached but no longer shown
            view = MatchView(settings, result, errors)
            if show:
                self.show_match(view)
            if then is not None:
                then(view)

        cached, cached_errors = self.cache.get(key), self.cache.get(err_key)
        if cached is not None and (gt is None or cached_errors is not None):
            finish((cached, cached_errors))
            return None
        cache = self.cache

        def job(progress):
            result = cache.get(key)
            if result is None:
                result = bridge.run_match(a, b, settings, dictionary, progress)
            errors = None
            if gt is not None:
                errors = bridge.match_errors(b, gt, result.source_vertices, result.target_vertices, a.mesh, progress)
            return result, errors

        self.panel.reset_bars()
        self.panel.match.setEnabled(False)
        return self._track(self.compute.submit(job, done=finish, progress=self._on_progress,
                                               error=lambda msg: self.show_error("Matching failed", msg),
                                               cancelled=self._on_cancelled))

    # ------------------------------------------------------ correspondence

    def show_match(self, view: MatchView) -> None:
        self.match_view = view
        self.panel.stage_label.setText(f"matched: {view.settings.descriptor} {view.settings.method}")
        self.tabs.setCurrentIndex(1)
        self.redraw_correspondence(keep_camera=False)

    def accuracy(self) -> Optional[float]:
        """Fraction of all matches with geodesic error <= threshold (None without ground truth)."""
        if self.match_view is None or self.match_view.errors is None:
            return None
        errors = np.asarray(self.match_view.errors)
        return float(np.mean(errors <= self.panel.threshold.value())) if errors.size else 0.0

    def correspondence_spec(self, match_view: Optional[MatchView] = None, title: bool = True) -> scene.ViewSpec:
        mv = match_view or self.match_view
        a, b = self.slots["A"].shape.mesh, self.slots["B"].shape.mesh
        label = f"{mv.settings.descriptor} {mv.settings.method}"
        if mv.errors is not None:
            label += f"  {np.mean(np.asarray(mv.errors) <= self.panel.threshold.value()):.1%} correct"
        return scene.correspondence_view(
            a, b, mv.result.source_vertices, mv.result.target_vertices, errors=mv.errors,
            threshold=self.panel.threshold.value(), n_lines=self.panel.n_lines.value(),
            title=label if title else None, highlight=mv.highlight, scalars_b=mv.distance_b,
            scalars_b_title="feature distance" if mv.distance_b is not None else None,
            aspect=self._corr_aspect())

    def _corr_aspect(self) -> float:
        """Width / height of the correspondence view (the tab pages share one size, shown or not)."""
        page = self.tabs.currentWidget()
        w, h = page.width(), page.height()
        return w / h if w > 10 and h > 10 else 1.6

    def redraw_correspondence(self, keep_camera: bool = True) -> None:
        if self.match_view is None or self.slots["A"].shape is None or self.slots["B"].shape is None:
            return
        camera = scene.camera_of(self.corr_plotter) if keep_camera else None
        spec = self.correspondence_spec()
        if "feature distance" in self.corr_plotter.scalar_bars:
            self.corr_plotter.remove_scalar_bar("feature distance", render=False)
        scene.draw_view(self.corr_plotter, spec, camera=not keep_camera)
        if camera is not None and keep_camera:
            spec.camera, spec.view_angle, spec.parallel_scale = camera["camera"], camera["view_angle"], \
                camera["parallel_scale"]
        acc = self.accuracy()
        self.panel.accuracy.setText("no ground truth" if acc is None else f"{acc:.3f}")
        self.corr_plotter.render()

    def _on_corr_pick(self, point) -> None:
        mv = self.match_view
        if mv is None or point is None:
            return
        a, b = self.slots["A"].shape.mesh, self.slots["B"].shape.mesh
        offset = self.correspondence_spec().offset_b
        point = np.asarray(point, dtype=float)
        on_a, on_b = _nearest_vertex(a.vertices, point), _nearest_vertex(b.vertices + offset, point)
        if np.linalg.norm(a.vertices[on_a] - point) > np.linalg.norm(b.vertices[on_b] + offset - point):
            return  # a click on B
        self.highlight_source_vertex(on_a)

    def highlight_source_vertex(self, vertex: int) -> None:
        """Highlight the match of the matched A point nearest to ``vertex`` and shade B by feature distance."""
        mv = self.match_view
        a = self.slots["A"].shape.mesh
        src = np.asarray(mv.result.source_vertices)
        d = np.linalg.norm(a.vertices[src] - a.vertices[vertex], axis=1)
        k = int(np.argmin(d))
        mv.highlight = k
        self.redraw_correspondence(keep_camera=True)
        a_shape, b_shape, vertex_a = self.slots["A"].shape, self.slots["B"].shape, int(src[k])
        dictionary = self.dictionary

        def done(distance) -> None:
            if self.match_view is mv and mv.highlight == k:
                mv.distance_b = distance
                self.redraw_correspondence(keep_camera=True)

        self._track(self.compute.submit(
            lambda progress: bridge.feature_distance_field(a_shape, b_shape, mv.settings, vertex_a, dictionary,
                                                           mv.memo, progress),
            done=done, progress=self._on_progress, cancelled=self._on_cancelled,
            error=lambda msg: self.statusBar().showMessage(f"feature distance: {msg.splitlines()[0]}", 8000)))

    # ----------------------------------------------------- ground truth

    def _update_ground_truth(self) -> None:
        a, b = self.slots["A"].shape, self.slots["B"].shape
        self.ground_truth = None
        if a is not None and b is not None:
            try:
                self.ground_truth = bridge.find_ground_truth(a.path, b.path, a.mesh, b.mesh, self.demo)
            except ValueError as exc:
                self.statusBar().showMessage(f"ground truth ignored: {exc}", 8000)
        self._show_ground_truth_label()

    def _show_ground_truth_label(self) -> None:
        gt = self.ground_truth
        self.panel.ground_truth.setText(f"ground truth: {gt.label} ({gt.source.size} pairs)" if gt
                                        else "ground truth: none (lines in one colour)")

    def set_ground_truth(self, gt: Optional[bridge.GroundTruth]) -> None:
        self.ground_truth = gt
        self._show_ground_truth_label()
        self._update_status()

    def choose_ground_truth_map(self) -> None:
        pair = self._pair()
        if pair is None:
            return
        path, _ = QFileDialog.getOpenFileName(self, "Ground-truth map (source target per line)", "",
                                              "Map files (*.txt *.map);;All files (*)")
        if path:
            try:
                self.set_ground_truth(bridge.ground_truth_from_map(path, pair[0].mesh, pair[1].mesh))
            except ValueError as exc:
                self.show_error("Cannot read ground truth", str(exc))

    def choose_ground_truth_vts(self) -> None:
        pair = self._pair()
        if pair is None:
            return
        path_a, _ = QFileDialog.getOpenFileName(self, "Ground truth: .vts of shape A", "", "VTS (*.vts)")
        if not path_a:
            return
        path_b, _ = QFileDialog.getOpenFileName(self, "Ground truth: .vts of shape B", os.path.dirname(path_a),
                                                "VTS (*.vts)")
        if path_b:
            try:
                self.set_ground_truth(bridge.ground_truth_from_vts(path_a, path_b, pair[0].mesh, pair[1].mesh))
            except ValueError as exc:
                self.show_error("Cannot read ground truth", str(exc))

    # ------------------------------------------------------------- export

    def view_spec(self, which: str) -> tuple[scene.ViewSpec, tuple[int, int]]:
        """The ViewSpec of view ``which`` ("A", "B" or "correspondence") with its on-screen camera and size."""
        plotter = self.corr_plotter if which == "correspondence" else self.slots[which].plotter
        if which == "correspondence":
            if self.match_view is None:
                raise ValueError("no correspondence to export yet: run Match first")
            spec = self.correspondence_spec()
        else:
            if self.slots[which].shape is None:
                raise ValueError(f"shape {which} is not loaded")
            spec = self.slots[which].view
            spec = scene.ViewSpec(layers=list(spec.layers))
        cam = scene.camera_of(plotter)
        spec.camera, spec.view_angle, spec.parallel_scale = cam["camera"], cam["view_angle"], cam["parallel_scale"]
        size = tuple(int(v) for v in plotter.window_size)
        return spec, size  # type: ignore[return-value]

    def export_view(self, which: str, path: str, scale: float = 1.0, transparent: bool = False) -> tuple[int, int]:
        """Write view ``which`` as a PNG at ``scale`` x its window size; returns (width, height)."""
        spec, size = self.view_spec(which)
        from sirf_viewer.scene.export import export_png

        return export_png([spec], path, size, scale=scale, transparent=transparent)

    def export_figure5(self, path: str, scale: float = 1.0, transparent: bool = False,
                       done: Optional[Callable[[tuple[int, int]], None]] = None) -> None:
        """The paper's Fig. 5 layout (SI-HKS raw, SI-RF raw / SI-HKS spectral, SI-RF spectral) as a PNG.

        Missing matches are computed in the background first; the figure is written on the GUI thread.
        """
        views: dict[tuple[str, str], MatchView] = {}

        def collect(view: MatchView, panel) -> None:
            views[panel] = view
            if len(views) == len(FIG5_PANELS):
                write()

        def write() -> None:
            size = tuple(int(v) for v in self.corr_plotter.window_size)
            cam = scene.camera_of(self.corr_plotter) if self.match_view is not None else None
            specs = []
            for panel in FIG5_PANELS:
                spec = self.correspondence_spec(views[panel])
                if cam is not None:
                    spec.camera, spec.view_angle, spec.parallel_scale = cam["camera"], cam["view_angle"], \
                        cam["parallel_scale"]
                specs.append(spec)
            from sirf_viewer.scene.export import export_png

            written = export_png(specs, path, size, scale=scale, shape=(2, 2), transparent=transparent)
            self.statusBar().showMessage(f"Wrote {path} ({written[0]}x{written[1]})", 8000)
            if done is not None:
                done(written)

        for panel in FIG5_PANELS:
            self.match(panel[0], panel[1], then=lambda v, p=panel: collect(v, p), show=False)

    def show_export_dialog(self) -> None:
        from .export_dialog import ExportDialog

        dialog = ExportDialog(self, has_match=self.match_view is not None)
        if not dialog.exec():
            return
        which, path, scale, transparent = dialog.values()
        try:
            if which == "figure5":
                self.export_figure5(path, scale, transparent)
            else:
                w, h = self.export_view(which, path, scale, transparent)
                self.statusBar().showMessage(f"Wrote {path} ({w}x{h})", 8000)
        except (ValueError, OSError) as exc:
            self.show_error("Export failed", str(exc))

    # ------------------------------------------------------------- close

    def shutdown(self) -> None:
        """Stop the worker threads and close the plotters (idempotent; on close and on app quit)."""
        if getattr(self, "_shut", False):
            return
        self._shut = True
        self.compute.shutdown()
        self.ring_runner.shutdown()
        for plotter in [s.plotter for s in self.slots.values()] + [self.corr_plotter]:
            plotter.close()

    def closeEvent(self, event) -> None:  # noqa: N802
        self.shutdown()
        super().closeEvent(event)
