"""One 3D view with its own toolbar: reset camera, surface style, go to vertex, copy to clipboard.

The render window renders on demand only (``auto_update=False``: pyvistaqt's default redraws
every view five times a second). Clicks and hovers are read from Qt mouse events: a press and
release of the left button within :data:`CLICK_SLOP` pixels is a click (a drag rotates), a move
without buttons is a hover; both are reported in VTK display pixels (origin bottom-left) with
the time of the Qt event, so a benchmark can measure from the mouse event to the end of the render.
"""

from __future__ import annotations

import time

from PySide6.QtCore import QEvent, QObject, QPoint, Qt, QTimer, Signal
from PySide6.QtGui import QImage, QIntValidator
from PySide6.QtWidgets import (
    QApplication,
    QComboBox,
    QHBoxLayout,
    QLabel,
    QLineEdit,
    QToolButton,
    QVBoxLayout,
    QWidget,
)
from pyvistaqt import QtInteractor

CLICK_SLOP = 4  # pixels a click may move between press and release
HOVER_DELAY_MS = 15  # hover picks are coalesced: at most one per event-loop pass after this delay


class _MouseFilter(QObject):
    """Turns the interactor's Qt mouse events into click / hover signals (never consumes them)."""

    def _skip_interactor_render(self) -> None:
        """VTK's trackball style renders when a button is released (``StopState``); for a click the
        window renders anyway once the result is drawn, so that render is skipped."""
        iren = self.view.plotter.iren.interactor
        iren.EnableRenderOff()
        QTimer.singleShot(0, iren.EnableRenderOn)

    def __init__(self, view: View3D) -> None:
        super().__init__(view)
        self.view = view
        self._press: QPoint | None = None

    def eventFilter(self, obj, event) -> bool:
        kind = event.type()
        if kind in (QEvent.MouseButtonPress, QEvent.MouseButtonDblClick) and event.button() == Qt.LeftButton:
            self._press = event.position().toPoint()
        elif kind == QEvent.MouseButtonRelease and event.button() == Qt.LeftButton and self._press is not None:
            pos = event.position().toPoint()
            if (pos - self._press).manhattanLength() <= CLICK_SLOP:
                self._skip_interactor_render()
                self.view.emit_click(pos, time.perf_counter())
            self._press = None
        elif kind == QEvent.MouseMove and event.buttons() == Qt.NoButton:
            self.view.queue_hover(event.position().toPoint(), time.perf_counter())
        elif kind == QEvent.Leave:
            self.view.queue_hover(None, time.perf_counter())
        return False


class View3D(QWidget):
    """A titled 3D view (a pyvistaqt ``QtInteractor``) with a per-view toolbar.

    Signals
    -------
    clicked(x, y, t) : display pixels (VTK convention) and ``time.perf_counter()`` of the Qt event
    hovered(x, y, t) : same, x = y = -1 when the cursor left the view
    reset_requested, representation_changed(str), goto_requested(int), copied()
    """

    clicked = Signal(float, float, float)
    hovered = Signal(float, float, float)
    reset_requested = Signal()
    representation_changed = Signal(str)
    goto_requested = Signal(int)

    def __init__(self, title: str, parent=None, tools: bool = True) -> None:
        super().__init__(parent)
        box = QVBoxLayout(self)
        box.setContentsMargins(0, 0, 0, 0)
        box.setSpacing(2)
        bar = QHBoxLayout()
        bar.setContentsMargins(4, 0, 4, 0)
        self.title = QLabel(title)
        bar.addWidget(self.title, 1)
        self.reset = QToolButton()
        self.reset.setText("Reset")
        self.reset.setToolTip("Reset this view's camera to show the whole shape")
        self.reset.clicked.connect(self.reset_requested)
        self.style = QComboBox()
        self.style.addItems(["smooth", "flat", "wireframe"])
        self.style.setToolTip("Surface: smooth shading, flat (per face) or wireframe")
        self.style.currentTextChanged.connect(self.representation_changed)
        self.goto = QLineEdit()
        self.goto.setPlaceholderText("go to vertex")
        self.goto.setValidator(QIntValidator(0, 2**31 - 1, self.goto))
        self.goto.setFixedWidth(96)
        self.goto.setToolTip("Select a vertex by its 0-based id in the file (Enter)")
        self.goto.returnPressed.connect(self._goto)
        self.copy = QToolButton()
        self.copy.setText("Copy")
        self.copy.setToolTip("Copy this view to the clipboard as an image")
        self.copy.clicked.connect(self.copy_to_clipboard)
        for widget in (self.reset, self.style, self.goto, self.copy):
            bar.addWidget(widget)
            widget.setVisible(tools)
        box.addLayout(bar)
        self.plotter = QtInteractor(self, auto_update=False)
        # 4x multisampling quadruples the cost of every frame under software OpenGL (llvmpipe:
        # 0.14 s against 0.035 s for a 5k mesh); exports re-render off-screen with their own settings.
        self.plotter.render_window.SetMultiSamples(0)
        self.plotter.set_background("white")
        self.plotter.enable_lightkit()
        box.addWidget(self.plotter, 1)
        self._filter = _MouseFilter(self)
        self.plotter.installEventFilter(self._filter)
        self.plotter.setMouseTracking(True)
        self._hover_pos: tuple[QPoint | None, float] | None = None
        self._hover_timer = QTimer(self)
        self._hover_timer.setSingleShot(True)
        self._hover_timer.setInterval(HOVER_DELAY_MS)
        self._hover_timer.timeout.connect(self._emit_hover)

    # ------------------------------------------------------------ mouse

    def display_xy(self, pos: QPoint) -> tuple[float, float]:
        """VTK display pixels (origin bottom-left, device pixels) of widget position ``pos``."""
        ratio = self.plotter.devicePixelRatioF()
        return pos.x() * ratio, (self.plotter.height() - 1 - pos.y()) * ratio

    def emit_click(self, pos: QPoint, stamp: float) -> None:
        x, y = self.display_xy(pos)
        self.clicked.emit(x, y, stamp)

    def queue_hover(self, pos: QPoint | None, stamp: float) -> None:
        if self._hover_pos is None:  # keep the time of the first event of a burst
            self._hover_pos = (pos, stamp)
        else:
            self._hover_pos = (pos, self._hover_pos[1])
        if not self._hover_timer.isActive():
            self._hover_timer.start()

    def _emit_hover(self) -> None:
        if self._hover_pos is None:
            return
        pos, stamp = self._hover_pos
        self._hover_pos = None
        if pos is None:
            self.hovered.emit(-1.0, -1.0, stamp)
        else:
            x, y = self.display_xy(pos)
            self.hovered.emit(x, y, stamp)

    # ---------------------------------------------------------- toolbar

    def _goto(self) -> None:
        text = self.goto.text().strip()
        if text:
            self.goto_requested.emit(int(text))

    def grab_image(self) -> QImage:
        """The view as rendered (RGB), through VTK (a widget grab can show a stale frame)."""
        import numpy as np

        image = np.ascontiguousarray(self.plotter.screenshot(return_img=True))
        h, w = image.shape[:2]
        return QImage(image.data, w, h, 3 * w, QImage.Format_RGB888).copy()

    def copy_to_clipboard(self) -> None:
        QApplication.clipboard().setImage(self.grab_image())

    def close_plotter(self) -> None:
        self._hover_timer.stop()
        self.plotter.close()
