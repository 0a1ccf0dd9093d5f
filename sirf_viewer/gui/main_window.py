"""The sirf-viewer main window: draws a :class:`~sirf_viewer.model.ViewerModel`, hands user actions back.

The window holds no viewer state of its own: the model has it and emits events; the handlers
here (``_on_*``) draw what changed, and only that -- a click redraws the ring actors of one view,
a threshold change the line colours. Every view renders on demand (no auto-update timers).

Threads: four :class:`~sirf_viewer.gui.worker.TaskRunner` threads so nothing quick waits behind
something slow: ``compute`` (learning, matching, match errors), ``loader`` (reading meshes and their
per-vertex descriptors), ``interactive`` (rings of clicks and feature points) and ``features`` (the
feature field of the match shown). A load cancels the compute jobs it makes obsolete. Results come back by signal; only this
(GUI) thread touches a plotter.
"""

from __future__ import annotations

import functools
import os
import time
from collections.abc import Callable

import numpy as np
from PySide6.QtCore import QSettings, QStandardPaths, Qt, QTimer, Signal
from PySide6.QtGui import QAction, QKeySequence
from pyvistaqt import QtInteractor
from PySide6.QtWidgets import (
    QDockWidget,
    QFileDialog,
    QLabel,
    QMainWindow,
    QMessageBox,
    QScrollArea,
    QSplitter,
    QTabWidget,
)

from sirf_viewer import scene
from sirf_viewer.engine.api import viewer
from sirf_viewer.engine.coding.sisc import Dictionary
from sirf_viewer.model import CORRESPONDENCE, MatchState, ViewerModel
from sirf_viewer.scene.build import bbox_diagonal, tube_radius_for
from sirf_viewer.scene.cameras import Frame, get_pose, set_pose, transfer_pose
from sirf_viewer.scene.draw import apply_camera
from sirf_viewer.scene.picking import SurfacePicker

from . import compute_jobs
from .cache import ResultCache, cache_key
from .panel import ControlPanel, match_status, stage_bar
from .process_runner import ProcessRunner
from .views import View3D
from .worker import TaskRunner

MESH_FILTER = "Meshes (*.off *.obj *.ply *.stl);;All files (*)"
MAX_RECENT = 8
FIG5_PANELS = (("SI-HKS", "raw"), ("SI-RF", "raw"), ("SI-HKS", "spectral"), ("SI-RF", "spectral"))
PROGRESS_MS = 250  # the progress bars are updated at most this often
MARKER_DELAY_MS = 400  # the pick marker alone is drawn only if the rings take longer than this (a
#                         frame costs 0.1-0.2 s at 80k vertices: an extra one would delay the rings)


def _picker(plotter, name: str) -> SurfacePicker | None:
    """A :class:`SurfacePicker` of actor ``name`` (None when it is absent or has no triangles)."""
    actor = plotter.actors.get(name)
    if actor is None:
        return None
    try:
        return SurfacePicker(plotter.renderer, actor)
    except ValueError:
        return None


class MainWindow(QMainWindow):
    """The viewer window.

    Parameters
    ----------
    settings : QSettings or None
        Recent files, last folders and export options (tests pass a temporary INI file).
    cache_dir : str or None
        Disk cache of results; default: the user's cache location. ``""`` keeps the cache in memory.
    auto_shading : bool
        Compute the per-vertex descriptors of each loaded shape in the background (SDF shading).

    Attributes
    ----------
    model : ViewerModel
        The state this window draws.
    perf : dict[str, float]
        Seconds of the last measured interactions, from the Qt mouse event to the end of the
        render that shows the result: ``click_to_rings``, ``hover_readout``, ``distance_shading``.
    """

    perf_measured = Signal(str, float)

    def __init__(
        self, settings: QSettings | None = None, cache_dir: str | None = None, auto_shading: bool = True
    ) -> None:
        super().__init__()
        self.auto_shading = auto_shading
        self.setWindowTitle("sirf-viewer")
        self.resize(1400, 820)
        self.settings = settings or QSettings("sirf-viewer", "sirf-viewer")
        if cache_dir is None:
            cache_dir = os.path.join(QStandardPaths.writableLocation(QStandardPaths.CacheLocation), "results")
        self.cache = ResultCache(cache_dir or None)
        #: per-shape disk cache of the engine (eigenpairs, descriptors, features), next to the results
        self.shape_cache_dir = os.path.join(cache_dir, "shapes") if cache_dir else None
        self.compute = ProcessRunner("sirf-compute", self)  # Learn and Match: a worker process
        self.loader = TaskRunner("sirf-load", self)
        self.interactive = TaskRunner("sirf-interactive", self)
        self.features = TaskRunner("sirf-features", self)
        self.model = ViewerModel(viewer.descriptor_names())
        self.demo = viewer.demo_files()
        self.dictionary: Dictionary | None = None
        self.dictionary_name = ""  # "" = the shipped default (if any); else a path or "learned:..."
        self.learn_points = 300  # FPS points per shape used to learn a dictionary
        self.learn_options: dict = {}  # extra engine learn_dictionary options (tests: few iterations)
        self.compute_jobs: dict[int, tuple[str, tuple]] = {}  # job id -> (kind, shapes it uses)
        self.errors_shown: list[str] = []  # every error message shown (for tests and the log)
        self.perf: dict[str, float] = {}
        self.pickers: dict[str, SurfacePicker | None] = {"A": None, "B": None}
        self.corr_pickers: dict[str, SurfacePicker | None] = {"A": None, "B": None}
        self._ring_jobs = {"A": 0, "B": 0}
        self._fps_jobs = {"A": 0, "B": 0}
        self._click_stamp: dict[str, float | None] = {"A": None, "B": None}
        self._corr_stamp: float | None = None
        self._linked = False
        self._syncing = False
        self._pending_sync: set[str] = set()
        self._progress_pending: dict[str, tuple[str, float]] = {}  # bar -> latest (stage, fraction)
        self._progress_timer = QTimer(self)
        self._progress_timer.setSingleShot(True)
        self._progress_timer.setInterval(PROGRESS_MS)
        self._progress_timer.timeout.connect(self._show_progress)
        self._build_ui()
        self._build_menus()
        self._connect()
        self.setAcceptDrops(True)

    # ------------------------------------------------------------------ UI

    @property
    def plotters(self) -> dict[str, QtInteractor]:
        """The ``QtInteractor`` of views "A", "B" and "correspondence"."""
        return {"A": self.views["A"].plotter, "B": self.views["B"].plotter, "correspondence": self.corr_plotter}

    def _build_ui(self) -> None:
        self.tabs = QTabWidget()
        pair = QSplitter(Qt.Horizontal)
        self.views: dict[str, View3D] = {}
        self.specs: dict[str, scene.ViewSpec] = {}
        for key in ("A", "B"):
            view = View3D(f"Shape {key}")
            pair.addWidget(view)
            self.views[key] = view
            self.specs[key] = scene.ViewSpec()
        self.tabs.addTab(pair, "Shapes")
        self.corr_view = View3D("Correspondence: click a point of A to select its match")
        self.corr_view.goto.setToolTip("Select the match of shape A's vertex with this 0-based file id (Enter)")
        self.corr_plotter = self.corr_view.plotter
        self.corr_spec: scene.ViewSpec | None = None
        self._corr_drawn_aspect = 1.6
        self.tabs.addTab(self.corr_view, "Correspondence")
        self.setCentralWidget(self.tabs)
        self.panel = ControlPanel(viewer.descriptor_names())
        if viewer.default_dictionary_path():
            self.panel.dictionary_label.setText("dictionary: shipped default (default_dictionary.npz)")
        scroll = QScrollArea()
        scroll.setWidget(self.panel)
        scroll.setWidgetResizable(True)
        scroll.setHorizontalScrollBarPolicy(Qt.ScrollBarAlwaysOff)
        scroll.setFixedWidth(self.panel.sizeHint().width() + 24)  # the 3D views keep their size
        dock = QDockWidget("Controls", self)
        dock.setObjectName("controls")
        dock.setWidget(scroll)
        dock.setFeatures(QDockWidget.DockWidgetMovable | QDockWidget.DockWidgetFloatable)
        self.addDockWidget(Qt.RightDockWidgetArea, dock)
        self.readout = QLabel("")
        self.readout.setObjectName("readout")
        self.statusBar().addPermanentWidget(self.readout)
        self.statusBar().showMessage("Open two shapes (File > Open A / Open B) or drop files on the views")

    def _action(self, menu, text: str, slot: Callable, shortcut=None) -> QAction:
        action = QAction(text, self)
        if shortcut is not None:
            action.setShortcut(QKeySequence(shortcut))
        action.triggered.connect(slot)
        menu.addAction(action)
        self.actions_by_text[text.replace("&", "")] = action
        return action

    def _build_menus(self) -> None:
        self.actions_by_text: dict[str, QAction] = {}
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
        self._action(file_menu, "&Copy view to clipboard", self.copy_current_view, "Ctrl+Shift+C")
        file_menu.addSeparator()
        self._action(file_menu, "&Quit", self.close, QKeySequence.Quit)
        view_menu = bar.addMenu("&View")
        self._action(view_menu, "&Reset cameras", self.reset_cameras, "R")
        self._action(view_menu, "Reset camera A", lambda: self.reset_camera("A"))
        self._action(view_menu, "Reset camera B", lambda: self.reset_camera("B"))
        self._action(view_menu, "&Link cameras", lambda: self.panel.link_cameras.toggle(), "Ctrl+L")
        self._action(view_menu, "Toggle &feature points", lambda: self.panel.show_features.toggle(), "F")
        self._action(view_menu, "Cycle surface (smooth/flat/wireframe)", self.cycle_representation, "W")
        self._action(view_menu, "Shapes tab", lambda: self.tabs.setCurrentIndex(0), "Ctrl+1")
        self._action(view_menu, "Correspondence tab", lambda: self.tabs.setCurrentIndex(1), "Ctrl+2")
        compute_menu = bar.addMenu("&Compute")
        self.learn_action = self._action(compute_menu, "&Learn dictionary", self.learn_dictionary, "Ctrl+Shift+L")
        self.match_action = self._action(compute_menu, "&Match", self.match, "Ctrl+M")
        self.cancel_action = self._action(compute_menu, "&Cancel", self.cancel, "Esc")
        self.cancel_action.setEnabled(False)

    def _connect(self) -> None:
        p, m = self.panel, self.model
        p.descriptor.currentIndexChanged.connect(lambda i: m.set_shading(descriptor=max(0, i)))
        p.colormap.currentTextChanged.connect(lambda name: m.set_shading(cmap=name))
        p.color_bar.toggled.connect(lambda on: m.set_shading(color_bar=bool(on)))
        p.range_mode.currentTextChanged.connect(lambda mode: self._apply_range())
        p.range_changed.connect(self._apply_range)
        p.link_cameras.toggled.connect(self._set_cameras_linked)
        p.ring_settings_changed.connect(self._apply_ring_settings)
        p.show_features.toggled.connect(lambda *_: self.refresh_feature_rings())
        p.n_features_changed.connect(lambda: self.refresh_feature_rings())
        p.learn.clicked.connect(self.learn_dictionary)
        p.match.clicked.connect(self.match)
        p.cancel.clicked.connect(self.cancel)
        p.threshold_changed.connect(lambda: self._apply_threshold())
        p.match_descriptor.currentIndexChanged.connect(lambda *_: self._rematch())
        p.method.currentIndexChanged.connect(lambda *_: self._rematch())
        self.compute.job_ended.connect(self._on_compute_ended)
        for key, view in self.views.items():
            view.clicked.connect(lambda x, y, t, k=key: self.click_view(k, x, y, t))
            view.hovered.connect(lambda x, y, t, k=key: self.hover_view(k, x, y, t))
            view.reset_requested.connect(lambda k=key: self.reset_camera(k))
            view.representation_changed.connect(lambda rep, k=key: m.set_representation(k, rep))
            view.goto_requested.connect(lambda vid, k=key: self.go_to_vertex(k, vid))
        self.corr_view.clicked.connect(self.click_correspondence)
        self.corr_view.hovered.connect(self.hover_correspondence)
        self.corr_view.reset_requested.connect(self.reset_correspondence_camera)
        self.corr_view.representation_changed.connect(lambda rep: m.set_representation(CORRESPONDENCE, rep))
        self.corr_view.goto_requested.connect(self.go_to_match)
        ev = m.events
        ev.shape.connect(lambda e: self._on_shape(e.key))
        ev.values.connect(lambda e: self._on_values_event(e.key))
        ev.selection.connect(lambda e: self._on_selection(e.key))
        ev.rings.connect(lambda e: self._on_rings(e.key))
        ev.ring_settings.connect(lambda e: self.refresh_rings())
        ev.shading.connect(lambda e: self.redraw_shading())
        ev.representation.connect(lambda e: self._on_representation(e.key))
        ev.match.connect(lambda e: self._on_match())
        ev.highlight.connect(lambda e: self._on_highlight())
        ev.threshold.connect(lambda e: self._on_threshold())
        self._set_cameras_linked(True)

    def _rematch(self) -> None:
        """A different feature or method while a match is shown: show that one (cached or computed)."""
        if self.model.match is not None and not self.compute_jobs:
            self.match()

    # ------------------------------------------------------------- errors

    def show_error(self, title: str, message: str) -> None:
        """A modal error dialog (the app keeps running); also logged in :attr:`errors_shown`."""
        self.errors_shown.append(message)
        self.statusBar().showMessage(f"{title}: {message.splitlines()[0]}", 10000)
        QMessageBox.critical(self, title, message)

    # ------------------------------------------------------------ loading

    @property
    def ground_truth(self) -> viewer.GroundTruth | None:
        return self.model.ground_truth

    def shape(self, key: str) -> viewer.LoadedShape | None:
        """The engine ``LoadedShape`` shown on side ``key`` (None when empty)."""
        return self.model.sides[key].shape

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

    def open_pair(self, path_a: str | None, path_b: str | None) -> None:
        if path_a:
            self.open_file("A", path_a)
        if path_b:
            self.open_file("B", path_b)

    def open_file(self, key: str, path: str) -> int:
        """Load ``path`` as shape ``key`` on the loader thread (never behind a match); returns the job id."""
        path = os.path.abspath(os.fspath(path))
        self.statusBar().showMessage(f"Loading {os.path.basename(path)} as shape {key}...")
        return self.loader.submit(
            lambda progress: viewer.load_shape(path),
            done=lambda shape: self._on_loaded(key, shape),
            error=lambda msg: self._on_load_failed(key, path, msg),
        )

    def _on_load_failed(self, key: str, path: str, message: str) -> None:
        kept = self.shape(key)
        tail = f"\n\nShape {key} still shows {os.path.basename(kept.path)}." if kept else ""
        self.show_error("Cannot open mesh", f"{os.path.basename(path)} could not be loaded:\n{message}{tail}")

    def _on_loaded(self, key: str, shape: viewer.LoadedShape) -> None:
        old = self.shape(key)
        for job, (_kind, shapes) in list(self.compute_jobs.items()):
            if old is not None and old in shapes:  # a match or learning of the replaced shape
                self.compute.cancel(job)
        self.model.set_shape(key, shape)
        self._add_recent(shape.path)
        self.settings.setValue("last_dir", os.path.dirname(shape.path))
        self._update_ground_truth()
        self._update_status()
        cached = self.cache.get(cache_key("values", shape.mesh.content_hash))
        if cached is not None:
            self._on_values(key, shape, cached)
        elif self.auto_shading:
            self.loader.submit(
                lambda progress: viewer.shading_values(shape, progress),
                done=lambda values: self._on_values(key, shape, values),
                error=lambda msg: self._on_values_failed(key, msg),
            )
        self.interactive.submit(
            lambda progress: viewer.warm_up_rings(shape), error=lambda msg: None
        )  # a failure here shows again on the first click
        self.refresh_feature_rings(only=key)

    def _on_shape(self, key: str) -> None:
        """Model event: side ``key`` shows a new shape -- draw it from scratch and fit the camera."""
        view, side = self.views[key], self.model.sides[key]
        self._ring_jobs[key] = self._fps_jobs[key] = 0
        if side.shape is None:
            view.plotter.clear_actors()
            view.plotter.render()
            return
        mesh = side.shape.mesh
        view.title.setText(f"Shape {key}: {os.path.basename(side.shape.path)}  ({mesh.n_vertices} vertices)")
        self.specs[key] = scene.shape_view(mesh)
        self.specs[key].layers[0] = self._shape_layer(key)
        scene.draw_view(view.plotter, self.specs[key], camera=False)
        self._make_picker(key)
        other = "B" if key == "A" else "A"
        if self._linked and self.shape(other) is not None:
            self._sync_camera(other, key, render=False)
        else:
            self._fit_camera(key)
        view.plotter.render()

    def _on_values(self, key: str, shape, values: np.ndarray) -> None:
        self.cache.put(cache_key("values", shape.mesh.content_hash), values)
        self.model.set_values(key, shape, values)

    def _on_values_event(self, key: str) -> None:
        shared = self.model.shading.range_mode == "shared"
        self.redraw_shading(only=None if shared else key)

    def _on_values_failed(self, key: str, message: str) -> None:
        self.statusBar().showMessage(f"Descriptors of shape {key} unavailable: {message.splitlines()[0]}", 10000)

    def _update_status(self) -> None:
        parts = []
        for key in ("A", "B"):
            shape = self.shape(key)
            if shape:
                m = shape.mesh
                parts.append(f"{key}: {os.path.basename(shape.path)} ({m.n_vertices} v, {m.n_faces} f)")
        gt = f" | ground truth: {self.ground_truth.label}" if self.ground_truth else ""
        self.statusBar().showMessage("  ".join(parts) + gt)

    # -------------------------------------------------------- drag & drop

    def dragEnterEvent(self, event) -> None:
        if event.mimeData().hasUrls():
            event.acceptProposedAction()

    def dropEvent(self, event) -> None:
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
            widget_b = self.views["B"]
            if widget_b.rect().contains(widget_b.mapFromGlobal(global_pos)):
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

    def _frame(self, key: str) -> Frame | None:
        shape = self.shape(key)
        return None if shape is None else Frame.of(shape.mesh.vertices)

    def _set_cameras_linked(self, linked: bool) -> None:
        """Linked views keep a camera each and copy the relative pose (see :mod:`sirf_viewer.scene.cameras`)."""
        if not hasattr(self, "_camera_tags"):
            self._camera_tags = []
            for key in ("A", "B"):
                camera = self.views[key].plotter.renderer.GetActiveCamera()
                tag = camera.AddObserver("ModifiedEvent", lambda *_, k=key: self._camera_moved(k))
                self._camera_tags.append((camera, tag))
        self._linked = bool(linked)
        if self._linked and self.shape("A") is not None and self.shape("B") is not None:
            self._sync_camera("A", "B", render=True)

    @property
    def cameras_linked(self) -> bool:
        return self._linked

    def _camera_moved(self, key: str) -> None:
        if not self._linked or self._syncing:
            return
        other = "B" if key == "A" else "A"
        if self.shape(key) is None or self.shape(other) is None:
            return
        self._sync_camera(key, other, render=False)
        if other not in self._pending_sync:  # one render of the other view per event-loop pass
            self._pending_sync.add(other)
            QTimer.singleShot(0, lambda k=other: self._render_synced(k))

    def _render_synced(self, key: str) -> None:
        self._pending_sync.discard(key)
        self.views[key].plotter.render()

    def _sync_camera(self, source: str, target: str, render: bool) -> None:
        """Pose ``target``'s camera as ``source``'s, mapped through the two shapes' bounding boxes."""
        frames = self._frame(source), self._frame(target)
        if frames[0] is None or frames[1] is None:
            return
        src_cam = self.views[source].plotter.renderer.GetActiveCamera()
        dst_plotter = self.views[target].plotter
        self._syncing = True
        try:
            dst = dst_plotter.renderer.GetActiveCamera()
            set_pose(dst, transfer_pose(get_pose(src_cam), frames[0], frames[1]))
            dst.SetViewAngle(src_cam.GetViewAngle())
            dst.SetParallelProjection(src_cam.GetParallelProjection())
            dst_plotter.renderer.ResetCameraClippingRange()
            dst_plotter.renderer.camera_set = True  # else pyvista's first render resets this camera
        finally:
            self._syncing = False
        if render:
            dst_plotter.render()

    def _fit_camera(self, key: str) -> None:
        shape = self.shape(key)
        if shape is None:
            return
        self._syncing = True
        try:
            apply_camera(self.views[key].plotter, scene.shape_view(shape.mesh))
        finally:
            self._syncing = False

    def reset_camera(self, key: str) -> None:
        """Fit view ``key`` to its whole shape (the other view follows when the cameras are linked)."""
        self._fit_camera(key)
        self.views[key].plotter.render()
        other = "B" if key == "A" else "A"
        if self._linked and self.shape(other) is not None:
            self._sync_camera(key, other, render=True)

    def reset_cameras(self) -> None:
        """Fit both shape views (and the correspondence view)."""
        for key in ("A", "B"):
            self._fit_camera(key)
            self.views[key].plotter.render()
        if self._linked and self.shape("A") is not None and self.shape("B") is not None:
            self._sync_camera("A", "B", render=True)
        self.reset_correspondence_camera()

    def reset_correspondence_camera(self) -> None:
        if self.corr_spec is not None:
            apply_camera(
                self.corr_plotter,
                scene.ViewSpec(
                    layers=self.corr_spec.layers,
                    default_view=self.corr_spec.default_view,
                    toward=self.corr_spec.toward,
                    view_up=self.corr_spec.view_up,
                ),
            )
            self.corr_plotter.render()

    # ------------------------------------------------------------ shading

    def shading_index(self) -> int:
        return self.model.shading.descriptor

    def _shape_layer(self, key: str):
        m, side = self.model, self.model.sides[key]
        values = m.scalars(key)
        title = None
        if values is not None and m.shading.color_bar:
            title = f"{m.descriptor_name()} ({key})"
        layer = scene.shape_layer(side.mesh, scalars=values, title=title, cmap=m.shading.cmap, clim=m.color_range(key))
        layer.scalar_bar_title = title
        layer.representation = side.representation
        return layer

    def redraw_shading(self, only: str | None = None) -> None:
        """Re-shade the shapes with the model's descriptor, colormap, range, bar and surface style."""
        for key in ("A", "B"):
            if (only and key != only) or self.shape(key) is None:
                continue
            layer = self._shape_layer(key)
            self.specs[key].put(layer)
            scene.draw_layer(self.views[key].plotter, layer)
            self._make_picker(key)
            self.views[key].plotter.render()
        self._show_range()

    def _make_picker(self, key: str) -> None:
        self.pickers[key] = _picker(self.views[key].plotter, "shape")

    def _apply_range(self) -> None:
        p = self.panel
        mode = p.range_mode.currentText()
        try:
            if mode == "manual":
                self.model.set_shading(range_mode=mode, manual_range=(p.range_min.value(), p.range_max.value()))
            else:
                self.model.set_shading(range_mode=mode)
        except ValueError as exc:
            self.statusBar().showMessage(f"colour range: {exc}", 8000)

    def _show_range(self) -> None:
        """Show the automatic range in the min/max boxes (so typing starts from what is shown)."""
        p = self.panel
        manual = self.model.shading.range_mode == "manual"
        p.range_min.setEnabled(manual)
        p.range_max.setEnabled(manual)
        if manual:
            return
        ranges = [r for r in (self.model.color_range(k) for k in ("A", "B")) if r is not None]
        if ranges:
            p.show_range(min(r[0] for r in ranges), max(r[1] for r in ranges))

    def cycle_representation(self) -> None:
        """Smooth -> flat -> wireframe -> smooth on the views of the tab shown (the W key)."""
        order = ("smooth", "flat", "wireframe")
        keys = (CORRESPONDENCE,) if self.tabs.currentIndex() == 1 else ("A", "B")
        nxt = order[(order.index(self.model.representation(keys[0])) + 1) % len(order)]
        for key in keys:
            (self.corr_view if key == CORRESPONDENCE else self.views[key]).style.setCurrentText(nxt)

    def _on_representation(self, key: str) -> None:
        """Model event: the surface style of view ``key`` changed -- redraw only its shape actors."""
        if key != CORRESPONDENCE:
            self.redraw_shading(only=key)
            return
        self._redraw_corr_layers(("shape/",))
        self.corr_plotter.render()

    # -------------------------------------------------------------- rings

    def ring_params(self):
        r = self.model.rings
        return viewer.ring_params(r.n_rings, r.n_samples, r.radius)

    def _apply_ring_settings(self) -> None:
        p = self.panel
        try:
            self.model.set_ring_settings(p.n_rings.value(), p.n_samples.value(), p.radius.value())
        except ValueError as exc:
            self.statusBar().showMessage(f"rings: {exc}", 8000)

    def pick(self, key: str, x: float, y: float) -> int | None:
        """The visible vertex of shape ``key`` under display pixel ``(x, y)`` (None off the shape)."""
        picker = self.pickers.get(key)
        if picker is None:
            return None
        hit = picker.pick(x, y)
        return None if hit is None else hit.vertex

    def click_view(self, key: str, x: float, y: float, stamp: float | None = None) -> None:
        """A click at display pixel ``(x, y)`` of view ``key``: select the visible vertex there."""
        vertex = self.pick(key, x, y)
        if vertex is None:
            return
        self._click_stamp[key] = stamp if stamp is not None else time.perf_counter()
        self.model.select_vertex(key, vertex)

    def pick_vertex(self, key: str, vertex: int) -> None:
        """Select cleaned vertex ``vertex`` of shape ``key`` (its rings are computed in the background)."""
        self._click_stamp[key] = time.perf_counter()
        self.model.select_vertex(key, vertex)

    def go_to_vertex(self, key: str, file_id: int) -> None:
        """Select the vertex with 0-based file id ``file_id`` (the view's "go to vertex" box)."""
        try:
            self._click_stamp[key] = time.perf_counter()
            self.model.select_file_vertex(key, file_id)
        except ValueError as exc:
            self.statusBar().showMessage(str(exc), 8000)
            return
        vertex = self.model.sides[key].picked
        self.readout.setText(self.model.readout(key, vertex))

    def _on_selection(self, key: str) -> None:
        """Model event: draw the marker of the selected vertex and ask for its rings."""
        side, view = self.model.sides[key], self.views[key]
        spec = self.specs[key]
        for name in spec.drop("rings/click/"):
            scene.remove_layer(view.plotter, name)
        if side.picked is None:
            for name in spec.drop("pick"):
                scene.remove_layer(view.plotter, name)
            view.plotter.render()
            return
        mesh = side.mesh
        layer = scene.point_layer(mesh.vertices[side.picked], "pick", radius=0.006 * bbox_diagonal(mesh.vertices))
        spec.put(layer)
        scene.draw_layer(view.plotter, layer)
        self.readout.setText(self.model.readout(key, side.picked))
        self._request_rings(key)
        picked = side.picked
        QTimer.singleShot(MARKER_DELAY_MS, lambda: self._render_marker(key, picked))

    def _render_marker(self, key: str, vertex: int) -> None:
        side = self.model.sides[key]
        if side.picked == vertex and side.rings is None:
            self.views[key].plotter.render()  # the rings are slow: show the marker meanwhile

    def _request_rings(self, key: str) -> None:
        side = self.model.sides[key]
        if side.shape is None or side.picked is None:
            return
        try:
            params = self.ring_params()
        except (ValueError, ImportError) as exc:
            self.statusBar().showMessage(f"rings unavailable: {exc}", 8000)
            return
        shape, vertex = side.shape, side.picked
        if self._ring_jobs[key]:
            self.interactive.cancel(self._ring_jobs[key])
        self._ring_jobs[key] = self.interactive.submit(
            lambda progress: viewer.compute_ring_set(shape, np.array([vertex]), params, progress),
            done=lambda rings: self.model.set_rings(key, shape, vertex, rings),
            error=lambda msg: self._on_rings_failed(key, msg),
        )

    def _on_rings_failed(self, key: str, message: str) -> None:
        self.statusBar().showMessage(f"rings: {message.splitlines()[0]}", 8000)
        self.views[key].plotter.render()

    def _on_rings(self, key: str) -> None:
        """Model event: the rings of the selected vertex arrived -- replace the ring actors, render once."""
        side, view = self.model.sides[key], self.views[key]
        rings = side.rings
        self._draw_rings(key, rings, "rings/click")
        if not rings.ok.all():
            self.statusBar().showMessage(
                f"shape {key}: the rings of vertex {self.model.file_id(key, side.picked)} "
                "could not be traced (boundary or too large a radius)",
                8000,
            )
        else:
            self.statusBar().showMessage(
                f"shape {key}: vertex {self.model.file_id(key, side.picked)}, ring radii "
                + ", ".join(f"{r / rings.diameter:.3f}" for r in rings.radii)
                + " of the geodesic diameter",
                8000,
            )
        view.plotter.render()
        self._record("click_to_rings", self._click_stamp.get(key))
        self._click_stamp[key] = None

    def _draw_rings(self, key: str, rings: viewer.RingResult, prefix: str) -> None:
        view, spec, mesh = self.views[key], self.specs[key], self.shape(key).mesh
        for name in spec.drop(prefix + "/"):
            scene.remove_layer(view.plotter, name)
        for layer in scene.rings_layers(rings.positions, rings.ok, tube_radius_for(mesh.vertices), prefix=prefix):
            spec.put(layer)
            scene.draw_layer(view.plotter, layer)

    def refresh_rings(self) -> None:
        for key in ("A", "B"):
            self._request_rings(key)
        self.refresh_feature_rings()

    def refresh_feature_rings(self, only: str | None = None) -> None:
        """Show (or hide) the FPS feature points of both shapes with their rings."""
        show = self.panel.show_features.isChecked()
        for key in ("A", "B"):
            shape = self.shape(key)
            if (only and key != only) or shape is None:
                continue
            view, spec = self.views[key], self.specs[key]
            if not show:
                self._fps_jobs[key] = 0
                for name in spec.drop("rings/fps/") + spec.drop("fps"):
                    scene.remove_layer(view.plotter, name)
                view.plotter.render()
                continue
            try:
                params = self.ring_params()
            except (ValueError, ImportError) as exc:
                self.statusBar().showMessage(f"rings unavailable: {exc}", 8000)
                return
            n = self.panel.n_features.value()
            job = self.interactive.submit(
                lambda progress, s=shape, n=n, params=params: viewer.feature_rings(s, n, params, 0, progress),
                done=lambda rings, k=key, s=shape: self._on_feature_rings(k, s, rings),
                error=lambda msg: self.statusBar().showMessage(f"feature points: {msg.splitlines()[0]}", 8000),
            )
            self._fps_jobs[key] = job

    def _on_feature_rings(self, key: str, shape, rings: viewer.RingResult) -> None:
        if self.shape(key) is not shape or not self.panel.show_features.isChecked():
            return
        view, spec = self.views[key], self.specs[key]
        layer = scene.point_layer(
            shape.mesh.vertices[rings.centers], "fps", radius=0.005 * bbox_diagonal(shape.mesh.vertices)
        )
        spec.put(layer)
        scene.draw_layer(view.plotter, layer)
        self._draw_rings(key, rings, "rings/fps")
        view.plotter.render()

    # -------------------------------------------------------------- hover

    def hover_view(self, key: str, x: float, y: float, stamp: float | None = None) -> None:
        """The cursor at display pixel ``(x, y)`` of view ``key`` (x < 0: it left): update the readout."""
        vertex = None if x < 0 else self.pick(key, x, y)
        self.readout.setText(self.model.readout(key, vertex))
        self._record("hover_readout", stamp)

    def hover_correspondence(self, x: float, y: float, stamp: float | None = None) -> None:
        side, vertex = self.pick_correspondence(x, y) if x >= 0 else (None, None)
        self.readout.setText(self.model.readout(side, vertex) if side else "")
        self._record("hover_readout", stamp)

    def _record(self, name: str, stamp: float | None) -> None:
        if stamp is None:
            return
        seconds = time.perf_counter() - stamp
        self.perf[name] = seconds
        self.perf_measured.emit(name, seconds)

    # ------------------------------------------------------------ compute

    def _track(self, job: int, kind: str, shapes: tuple) -> int:
        self.compute_jobs[job] = (kind, shapes)
        self._set_busy(True)
        return job

    def _set_busy(self, busy: bool) -> None:
        """While a compute job runs: Cancel on, Learn and Match off (menu and buttons alike)."""
        p = self.panel
        p.cancel.setEnabled(busy)
        self.cancel_action.setEnabled(busy)
        for widget in (p.learn, p.match, self.learn_action, self.match_action):
            widget.setEnabled(not busy)

    def _on_compute_ended(self, job: int) -> None:
        self.compute_jobs.pop(job, None)
        if not self.compute_jobs:
            self._progress_timer.stop()
            self._show_progress()  # the last reports (bars only)
            self._set_busy(False)

    def _on_progress(self, stage: str, fraction: float) -> None:
        """Progress of the compute job: shown at most every PROGRESS_MS (each repaint of the window
        composes its OpenGL views again: at 20 updates a second, 10% of a core under llvmpipe)."""
        self._progress_pending[stage_bar(stage)] = (stage, fraction)
        if not self._progress_timer.isActive():
            self._progress_timer.start()

    def _show_progress(self) -> None:
        """Move the bar of each stage reported only, and only forward (sub-steps of one bar report
        their own fractions; the bars are reset when a job starts and after a cancel)."""
        pending, self._progress_pending = self._progress_pending, {}
        for name, (stage, fraction) in pending.items():
            bar = self.panel.bars[name]
            bar.setValue(max(bar.value(), int(round(1000 * fraction))))
            if self.compute_jobs:  # else the label says how the job ended
                self.panel.stage_label.setText(f"{stage}: {100 * fraction:.0f}%")

    def _reset_progress(self) -> None:
        self._progress_pending.clear()
        self._progress_timer.stop()
        self.panel.reset_bars()

    def _on_cancelled(self) -> None:
        self._reset_progress()
        self.panel.stage_label.setText("cancelled")
        self.statusBar().showMessage("Cancelled", 5000)

    def cancel(self) -> None:
        """Stop every running or queued compute job at its next progress report."""
        for job in list(self.compute_jobs):
            self.compute.cancel(job)
        if self.compute_jobs:
            self.panel.stage_label.setText("cancelling...")

    def _pair(self):
        a, b = self.shape("A"), self.shape("B")
        if a is None or b is None:
            self.show_error("Shapes missing", "open both shape A and shape B first")
            return None
        return a, b

    def match_settings(self, descriptor: str | None = None, method: str | None = None) -> viewer.MatchSettings:
        """The panel's match settings; the FPS sample count at most the vertices of the smaller shape."""
        p = self.panel
        n_samples = p.n_match_samples.value()
        for key in ("A", "B"):
            if self.shape(key) is not None:
                n_samples = min(n_samples, self.shape(key).mesh.n_vertices)
        return viewer.MatchSettings(
            descriptor=descriptor or p.match_descriptor.currentText(),
            method=method or p.method.currentText(),
            n_samples=n_samples,
            seed=0,
            dictionary=self.dictionary_name or viewer.default_dictionary_tag(),
        )

    def learn_dictionary(self) -> None:
        """Learn an SISC dictionary from shapes A and B in the background."""
        pair = self._pair()
        if pair is None or self.compute_jobs:
            return
        a, b = pair
        n_points, options = int(self.learn_points), dict(self.learn_options)
        key = cache_key("dictionary", a.mesh.content_hash, b.mesh.content_hash, n_points, sorted(options.items()))
        cached = self.cache.get(key)
        if cached is not None:
            self._on_learned(cached, key)
            return
        self._reset_progress()
        self.panel.stage_label.setText("learning...")

        def make_job():  # at the job's start: with what the analyses hold by then
            pa, pb = compute_jobs.payload_of(a), compute_jobs.payload_of(b)
            return functools.partial(compute_jobs.learn_job, pa, pb, 0, n_points, options)

        def learned(outcome: compute_jobs.LearnOutcome) -> None:
            compute_jobs.restore_into(a, outcome.cached_a)
            compute_jobs.restore_into(b, outcome.cached_b)
            self._on_learned(outcome.dictionary, key)

        self._track(
            self.compute.submit(
                make_job,
                done=learned,
                progress=self._on_progress,
                error=lambda msg: self.show_error("Learning failed", msg),
                cancelled=self._on_cancelled,
            ),
            "learn",
            (a, b),
        )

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
            self.dictionary = viewer.load_dictionary(path)
        except Exception as exc:  # noqa: BLE001 - shown to the user
            self.show_error("Cannot load dictionary", f"{os.path.basename(path)}: {exc}")
            return
        self.dictionary_name = os.path.abspath(path)
        self.panel.dictionary_label.setText(f"dictionary: {os.path.basename(path)}")

    def match(
        self,
        descriptor: str | None = None,
        method: str | None = None,
        then: Callable[[MatchState], None] | None = None,
        show: bool = True,
    ) -> int | None:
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

        def finish(outcome: compute_jobs.MatchOutcome) -> None:
            compute_jobs.restore_into(a, outcome.cached_a)
            compute_jobs.restore_into(b, outcome.cached_b)
            result, errors = outcome.result, outcome.errors
            self.cache.put(key, result)
            if errors is not None:
                self.cache.put(err_key, errors)
            if not self.model.match_applies(a, b):
                return  # a shape was replaced while matching: the result is cached but no longer shown
            state = MatchState(settings, result, errors, shapes=(a, b), field=outcome.field)
            if show:
                self.show_match(state)
            if then is not None:
                then(state)

        cached, cached_errors = self.cache.get(key), self.cache.get(err_key)
        if cached is not None and (gt is None or cached_errors is not None):
            finish(compute_jobs.MatchOutcome(cached, cached_errors, None, {}, {}))
            return None
        cache, shape_cache = self.cache, self.shape_cache_dir or None

        def make_job():  # at the job's start: with what the analyses (and the cache) hold by then
            pa, pb = compute_jobs.match_payloads(a, b, settings)
            return functools.partial(
                compute_jobs.match_job, pa, pb, settings, dictionary, gt, shape_cache, cache.get(key), show
            )

        self._reset_progress()
        return self._track(
            self.compute.submit(
                make_job,
                done=finish,
                progress=self._on_progress,
                error=lambda msg: self.show_error("Matching failed", msg),
                cancelled=self._on_cancelled,
            ),
            "match",
            (a, b),
        )

    # ------------------------------------------------------ correspondence

    @property
    def match_view(self) -> MatchState | None:
        return self.model.match

    def show_match(self, state: MatchState) -> None:
        self.model.set_match(state)
        matched_on = getattr(state.result, "matched_on", None)
        self.panel.stage_label.setText(match_status(state.settings.descriptor, state.settings.method, matched_on))
        self.tabs.setCurrentIndex(1)

    def _on_match(self) -> None:
        """Model event: a match was shown or cleared -- draw the correspondence view from scratch."""
        mv = self.model.match
        if mv is None:
            self.corr_spec = None
            self.corr_plotter.clear_actors()
            scene.draw_view(self.corr_plotter, scene.ViewSpec(), camera=False)
            self.corr_plotter.render()
            self.panel.accuracy.setText("-")
            return
        self._corr_drawn_aspect = self._corr_aspect()
        self.corr_spec = self.correspondence_spec(aspect=self._corr_drawn_aspect)
        scene.draw_view(self.corr_plotter, self.corr_spec, camera=True)
        self._make_corr_pickers()
        self._show_accuracy()
        self.corr_plotter.render()
        self.features.cancel()  # the field of a match no longer shown
        if mv.field is not None:  # computed with the match, in the worker process
            return
        a, b = mv.shapes
        dictionary = self.dictionary
        self.features.submit(
            lambda progress: viewer.match_feature_field(a, b, mv.settings, dictionary, progress),
            done=lambda field: self.model.set_feature_field(mv, field),
            error=lambda msg: self.statusBar().showMessage(f"feature distance: {msg.splitlines()[0]}", 8000),
        )

    def _make_corr_pickers(self) -> None:
        for key, name in (("A", "shape/a"), ("B", "shape/b")):
            self.corr_pickers[key] = _picker(self.corr_plotter, name)

    def _show_accuracy(self) -> None:
        acc = self.model.accuracy()
        self.panel.accuracy.setText("no ground truth" if acc is None else f"{acc:.3f}")

    def accuracy(self) -> float | None:
        """Fraction of all matches with geodesic error <= threshold (None without ground truth)."""
        return self.model.accuracy()

    def correspondence_spec(
        self, match: MatchState | None = None, title: bool = True, aspect: float | None = None
    ) -> scene.ViewSpec:
        mv = match or self.model.match
        a, b = mv.shapes[0].mesh, mv.shapes[1].mesh
        label = f"{mv.settings.descriptor} {mv.settings.method}"
        threshold = self.model.threshold
        if mv.errors is not None:
            label += f"  {np.mean(np.asarray(mv.errors) <= threshold):.1%} correct"
        distance = mv.distance_b if mv is self.model.match else None
        spec = scene.correspondence_view(
            a,
            b,
            mv.result.source_vertices,
            mv.result.target_vertices,
            errors=mv.errors,
            threshold=threshold,
            n_lines=self.model.n_lines,
            title=label if title else None,
            highlight=mv.highlight if mv is self.model.match else None,
            scalars_b=distance,
            scalars_b_title="feature distance" if distance is not None else None,
            aspect=aspect or self._corr_aspect(),
        )
        for layer in spec.layers:
            if layer.name.startswith("shape/"):
                layer.representation = self.model.correspondence_representation
        return spec

    def _corr_window_size(self) -> tuple[int, int]:
        """Pixels of the correspondence view; before its tab was ever shown (no size yet), those of
        the tab page shown (the pages share one size)."""
        w, h = (int(v) for v in self.corr_plotter.window_size)
        if w > 10 and h > 10:
            return w, h
        page, ratio = self.tabs.currentWidget(), self.devicePixelRatioF()
        return max(200, int(page.width() * ratio)), max(200, int((page.height() - 30) * ratio))

    def _corr_aspect(self) -> float:
        """Width / height of the correspondence view (the tab pages share one size, shown or not)."""
        page = self.tabs.currentWidget()
        w, h = page.width(), page.height()
        return w / h if w > 10 and h > 10 else 1.6

    def _redraw_corr_layers(self, prefixes: tuple[str, ...]) -> None:
        """Replace only the correspondence layers whose names start with one of ``prefixes``."""
        if self.model.match is None or self.corr_spec is None:
            return
        spec = self.correspondence_spec(aspect=self._corr_drawn_aspect)  # B stays where it was drawn
        new_names = {layer.name for layer in spec.layers}
        for layer in list(self.corr_spec.layers):
            if layer.name.startswith(prefixes) and layer.name not in new_names:
                self.corr_spec.drop(layer.name)
                scene.remove_layer(self.corr_plotter, layer.name)
        for layer in spec.layers:
            if layer.name.startswith(prefixes):
                self.corr_spec.put(layer)
                scene.draw_layer(self.corr_plotter, layer)
        if any(p.startswith("shape") for p in prefixes):
            self._make_corr_pickers()

    def _on_highlight(self) -> None:
        """Model event: the selected match or B's feature distances changed."""
        self._redraw_corr_layers(("pick/", "legend", "shape/b"))
        self.corr_plotter.render()
        mv = self.model.match
        if mv is not None and mv.distance_b is not None:
            self._record("distance_shading", self._corr_stamp)
            self._corr_stamp = None

    def _apply_threshold(self) -> None:
        p = self.panel
        try:
            self.model.set_threshold(p.threshold.value(), p.n_lines.value())
        except ValueError as exc:
            self.statusBar().showMessage(str(exc), 8000)

    def _on_threshold(self) -> None:
        """Model event: threshold or line count changed -- recolour the lines, nothing else."""
        self._redraw_corr_layers(("lines", "legend", "title"))
        self._show_accuracy()
        self.corr_plotter.render()

    def pick_correspondence(self, x: float, y: float) -> tuple[str | None, int | None]:
        """(side, vertex) of the front surface under display pixel ``(x, y)`` of the correspondence view
        (``(None, None)`` off both shapes)."""
        hits = []
        for key in ("A", "B"):
            picker = self.corr_pickers.get(key)
            hit = None if picker is None else picker.pick(x, y)
            if hit is not None:
                cam = np.asarray(self.corr_plotter.camera.position)
                hits.append((float(np.linalg.norm(hit.point - cam)), key, hit.vertex))
        if not hits:
            return None, None
        _, key, vertex = min(hits)
        return key, vertex

    def click_correspondence(self, x: float, y: float, stamp: float | None = None) -> None:
        key, vertex = self.pick_correspondence(x, y)
        if key == "A":
            self._corr_stamp = stamp if stamp is not None else time.perf_counter()
            self.model.select_match_near(vertex)

    def go_to_match(self, file_id: int) -> None:
        """Select the match of A's vertex with 0-based file id ``file_id`` (the correspondence view's box)."""
        try:
            self._corr_stamp = time.perf_counter()
            self.model.select_match_of_file_vertex(file_id)
        except ValueError as exc:
            self._corr_stamp = None
            self.statusBar().showMessage(str(exc), 8000)
            return
        mv = self.model.match
        self.readout.setText(self.model.readout("A", int(np.asarray(mv.result.source_vertices)[mv.highlight])))

    def highlight_source_vertex(self, vertex: int) -> None:
        """Select the match of the matched A point nearest to ``vertex`` (B is shaded by feature distance)."""
        self._corr_stamp = time.perf_counter()
        self.model.select_match_near(vertex)

    # ----------------------------------------------------- ground truth

    def _update_ground_truth(self) -> None:
        a, b = self.shape("A"), self.shape("B")
        self.model.ground_truth = None
        if a is not None and b is not None:
            try:
                self.model.ground_truth = viewer.find_ground_truth(a.path, b.path, a.mesh, b.mesh, self.demo)
            except ValueError as exc:
                self.statusBar().showMessage(f"ground truth ignored: {exc}", 8000)
        self._show_ground_truth_label()

    def _show_ground_truth_label(self) -> None:
        gt = self.ground_truth
        self.panel.ground_truth.setText(
            f"ground truth: {gt.label} ({gt.source.size} pairs)" if gt else "ground truth: none (lines in one colour)"
        )

    def set_ground_truth(self, gt: viewer.GroundTruth | None) -> None:
        self.model.ground_truth = gt
        self._show_ground_truth_label()
        self._update_status()

    def choose_ground_truth_map(self) -> None:
        pair = self._pair()
        if pair is None:
            return
        path, _ = QFileDialog.getOpenFileName(
            self, "Ground-truth map (source target per line)", "", "Map files (*.txt *.map);;All files (*)"
        )
        if path:
            try:
                self.set_ground_truth(viewer.ground_truth_from_map(path, pair[0].mesh, pair[1].mesh))
            except ValueError as exc:
                self.show_error("Cannot read ground truth", str(exc))

    def choose_ground_truth_vts(self) -> None:
        pair = self._pair()
        if pair is None:
            return
        path_a, _ = QFileDialog.getOpenFileName(self, "Ground truth: .vts of shape A", "", "VTS (*.vts)")
        if not path_a:
            return
        path_b, _ = QFileDialog.getOpenFileName(
            self, "Ground truth: .vts of shape B", os.path.dirname(path_a), "VTS (*.vts)"
        )
        if path_b:
            try:
                self.set_ground_truth(viewer.ground_truth_from_vts(path_a, path_b, pair[0].mesh, pair[1].mesh))
            except ValueError as exc:
                self.show_error("Cannot read ground truth", str(exc))

    # ------------------------------------------------------------- export

    def view_spec(self, which: str) -> tuple[scene.ViewSpec, tuple[int, int]]:
        """The ViewSpec of view ``which`` ("A", "B" or "correspondence") with its on-screen camera and size."""
        plotter = self.plotters[which]
        if which == "correspondence":
            if self.model.match is None or self.corr_spec is None:
                raise ValueError("no correspondence to export yet: run Match first")
            spec = scene.ViewSpec(layers=list(self.corr_spec.layers))
        else:
            if self.shape(which) is None:
                raise ValueError(f"shape {which} is not loaded")
            spec = scene.ViewSpec(layers=list(self.specs[which].layers))
        cam = scene.camera_of(plotter)
        spec.camera, spec.view_angle, spec.parallel_scale = cam["camera"], cam["view_angle"], cam["parallel_scale"]
        size = tuple(int(v) for v in plotter.window_size)
        return spec, size  # type: ignore[return-value]

    def export_view(self, which: str, path: str, scale: float = 1.0, transparent: bool = False) -> tuple[int, int]:
        """Write view ``which`` as a PNG at ``scale`` x its window size; returns (width, height)."""
        spec, size = self.view_spec(which)
        from sirf_viewer.scene.export import export_png

        return export_png([spec], path, size, scale=scale, transparent=transparent)

    def export_figure5(
        self,
        path: str,
        scale: float = 1.0,
        transparent: bool = False,
        done: Callable[[tuple[int, int]], None] | None = None,
    ) -> None:
        """The paper's Fig. 5 layout (SI-HKS raw, SI-RF raw / SI-HKS spectral, SI-RF spectral) as a PNG.

        Missing matches are computed in the background first; the figure is written on the GUI thread.
        """
        states: dict[tuple[str, str], MatchState] = {}

        def collect(state: MatchState, panel) -> None:
            states[panel] = state
            if len(states) == len(FIG5_PANELS):
                write()

        def write() -> None:
            size = self._corr_window_size()
            cam = scene.camera_of(self.corr_plotter) if self.model.match is not None else None
            specs = []
            for panel in FIG5_PANELS:
                spec = self.correspondence_spec(states[panel])
                if cam is not None:
                    spec.camera, spec.view_angle, spec.parallel_scale = (
                        cam["camera"],
                        cam["view_angle"],
                        cam["parallel_scale"],
                    )
                specs.append(spec)
            from sirf_viewer.scene.export import export_png

            try:
                written = export_png(specs, path, size, scale=scale, shape=(2, 2), transparent=transparent)
            except (ValueError, OSError) as exc:
                self.show_error("Export failed", str(exc))
                return
            self.statusBar().showMessage(f"Wrote {path} ({written[0]}x{written[1]})", 8000)
            if done is not None:
                done(written)

        for panel in FIG5_PANELS:
            self.match(panel[0], panel[1], then=lambda v, p=panel: collect(v, p), show=False)

    def default_export_name(self, which: str) -> str:
        """``<A>_<B>_<view>.png`` from the loaded file names (e.g. ``cat0_cat1_correspondence.png``)."""
        stems = [os.path.splitext(os.path.basename(s.path))[0] for s in (self.shape("A"), self.shape("B")) if s]
        if which in ("A", "B") and self.shape(which) is not None:
            stems = [os.path.splitext(os.path.basename(self.shape(which).path))[0]]
            which = "shape"
        return "_".join(stems + [which]) + ".png"

    def show_export_dialog(self) -> None:
        from .export_dialog import ExportDialog

        dialog = ExportDialog(
            self, has_match=self.model.match is not None, settings=self.settings, name_for=self.default_export_name
        )
        if not dialog.exec():
            return
        which, path, scale, transparent = dialog.values()
        dialog.remember()
        self.run_export(which, path, scale, transparent)

    def run_export(self, which: str, path: str, scale: float, transparent: bool) -> None:
        try:
            if which == "figure5":
                self.export_figure5(path, scale, transparent)
            else:
                w, h = self.export_view(which, path, scale, transparent)
                self.statusBar().showMessage(f"Wrote {path} ({w}x{h})", 8000)
        except (ValueError, OSError) as exc:
            self.show_error("Export failed", str(exc))

    def copy_current_view(self) -> None:
        """Copy the view under the mouse (else the correspondence view on its tab, else A) to the clipboard."""
        if self.tabs.currentIndex() == 1:
            self.corr_view.copy_to_clipboard()
            return
        for key in ("B", "A"):
            if self.views[key].underMouse():
                self.views[key].copy_to_clipboard()
                return
        self.views["A"].copy_to_clipboard()

    # ------------------------------------------------------------- close

    def shutdown(self) -> None:
        """Stop the worker threads and close the plotters (idempotent; on close and on app quit)."""
        if getattr(self, "_shut", False):
            return
        self._shut = True
        self.model.events.disconnect_all()
        for runner in (self.compute, self.loader, self.interactive, self.features):
            runner.shutdown()
        for view in list(self.views.values()) + [self.corr_view]:
            view.close_plotter()

    def closeEvent(self, event) -> None:
        self.shutdown()
        super().closeEvent(event)
