"""The control panel: plain widgets, no logic (the main window connects them to the model).

Spin boxes do not apply on every keystroke: keyboard tracking is off (a typed value applies on
Enter or focus-out, i.e. ``editingFinished``), and arrow / wheel steps are debounced by
:data:`DEBOUNCE_MS` before the grouped ``*_changed`` signal fires.
"""

from __future__ import annotations

from PySide6.QtCore import QSignalBlocker, QTimer, Signal
from PySide6.QtWidgets import (
    QCheckBox,
    QComboBox,
    QDoubleSpinBox,
    QFormLayout,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QProgressBar,
    QPushButton,
    QSpinBox,
    QVBoxLayout,
    QWidget,
)

from sirf_viewer.engine.api.viewer import MATCH_DESCRIPTORS, MATCH_METHODS
from sirf_viewer.model import RANGE_MODES

DEBOUNCE_MS = 250

COLORMAPS = ("viridis", "plasma", "inferno", "magma", "cividis", "coolwarm", "jet", "turbo", "RdYlBu_r")
STAGES = ("descriptors", "dictionary", "coding", "matching")

# engine stage names -> the bar that shows them (first keyword found wins)
_STAGE_WORDS = (
    ("dictionary", ("dictionary", "learn", "sisc", "atoms", "iteration")),
    ("coding", ("cod", "encod", "sirf", "feature")),
    ("matching", ("match", "corres", "spectral", "refin", "nearest", "evaluat", "geodesics", "error")),
    (
        "descriptors",
        ("descriptor", "sdf", "hks", "agd", "eigen", "laplac", "ring", "fps", "sampl", "diameter", "proxy"),
    ),
)


def stage_bar(stage: str) -> str:
    """Which of :data:`STAGES` an engine stage name belongs to (unknown names go to "matching")."""
    text = stage.lower()
    for bar, words in _STAGE_WORDS:
        if any(word in text for word in words):
            return bar
    return "matching"


def match_status(descriptor: str, method: str, matched_on: tuple[int, int] | None) -> str:
    """The stage label after a match: the feature and method, and the decimated copies' sizes
    when big meshes were matched on them (``MatchResult.matched_on``)."""
    text = f"matched: {descriptor} {method}"
    if matched_on is not None:
        text += f" (on copies of {matched_on[0]} / {matched_on[1]} vertices)"
    return text


def _spin(lo, hi, value, step=1, decimals=None, tip=""):
    box = QDoubleSpinBox() if decimals is not None else QSpinBox()
    box.setRange(lo, hi)
    box.setSingleStep(step)
    if decimals is not None:
        box.setDecimals(decimals)
    box.setValue(value)
    box.setToolTip(tip)
    box.setKeyboardTracking(False)  # typed digits apply on Enter / focus-out, not per keystroke
    return box


class ControlPanel(QWidget):
    """All the viewer's controls, grouped as in the paper's workflow.

    Grouped, debounced signals: ``ring_settings_changed`` (Nr, Ns, radius), ``n_features_changed``,
    ``threshold_changed`` (threshold, lines drawn), ``range_changed`` (typed colour range).
    """

    ring_settings_changed = Signal()
    n_features_changed = Signal()
    threshold_changed = Signal()
    range_changed = Signal()

    def _debounced(self, signal, *boxes) -> None:
        timer = QTimer(self)
        timer.setSingleShot(True)
        timer.setInterval(DEBOUNCE_MS)
        timer.timeout.connect(signal)
        for box in boxes:
            box.valueChanged.connect(lambda *_: timer.start())
        self._timers.append(timer)

    def flush(self) -> None:
        """Fire every pending debounced signal now (tests; also before a long action)."""
        for timer in self._timers:
            if timer.isActive():
                timer.stop()
                timer.timeout.emit()

    def __init__(self, descriptor_names: tuple[str, ...], parent=None) -> None:
        super().__init__(parent)
        self._timers: list[QTimer] = []
        layout = QVBoxLayout(self)
        layout.addWidget(self._shading_group(descriptor_names))
        layout.addWidget(self._rings_group())
        layout.addWidget(self._compute_group())
        layout.addWidget(self._correspondence_group())
        layout.addStretch(1)
        self._debounced(self.ring_settings_changed, self.radius, self.n_rings, self.n_samples)
        self._debounced(self.n_features_changed, self.n_features)
        self._debounced(self.threshold_changed, self.threshold, self.n_lines)
        self._debounced(self.range_changed, self.range_min, self.range_max)

    def _shading_group(self, names) -> QGroupBox:
        box = QGroupBox("Shading")
        form = QFormLayout(box)
        self.descriptor = QComboBox()
        self.descriptor.addItems(list(names))
        self.descriptor.setToolTip("Per-vertex descriptor that colours both shapes (paper eq. 1)")
        self.colormap = QComboBox()
        self.colormap.addItems(list(COLORMAPS))
        self.color_bar = QCheckBox("Colour bar")
        self.color_bar.setChecked(True)
        self.link_cameras = QCheckBox("Link cameras (Ctrl+L)")
        self.link_cameras.setChecked(True)
        self.range_mode = QComboBox()
        self.range_mode.addItems(list(RANGE_MODES))
        self.range_mode.setToolTip(
            "Colour range: shared by A and B (equal colours = equal values), "
            "auto (each shape its own 2-98th percentile) or manual (type min / max)"
        )
        self.range_min = _spin(-1e9, 1e9, 0.0, 0.01, 4, "Colour range minimum (manual mode)")
        self.range_max = _spin(-1e9, 1e9, 1.0, 0.01, 4, "Colour range maximum (manual mode)")
        for limit in (self.range_min, self.range_max):
            limit.setEnabled(False)
            limit.setMaximumWidth(110)  # the panel must not widen when values arrive
        limits = QHBoxLayout()
        limits.addWidget(self.range_min)
        limits.addWidget(self.range_max)
        form.addRow("Descriptor", self.descriptor)
        form.addRow("Colormap", self.colormap)
        form.addRow("Range", self.range_mode)
        form.addRow("Min / max", limits)
        form.addRow(self.color_bar)
        form.addRow(self.link_cameras)
        return box

    def _rings_group(self) -> QGroupBox:
        box = QGroupBox("Rings (click a vertex)")
        form = QFormLayout(box)
        self.radius = _spin(0.01, 0.5, 0.08, 0.01, 3, "Outer ring radius as a fraction of the geodesic diameter")
        self.n_rings = _spin(1, 12, 4, tip="Nr: number of rings")
        self.n_samples = _spin(8, 400, 80, 8, tip="Ns: samples per ring")
        self.show_features = QCheckBox("Feature points (F)")
        self.n_features = _spin(1, 2000, 30, 5, tip="How many FPS feature points to show with their rings")
        form.addRow("Radius / diameter", self.radius)
        form.addRow("Nr", self.n_rings)
        form.addRow("Ns", self.n_samples)
        row = QHBoxLayout()
        row.addWidget(self.show_features)
        row.addWidget(self.n_features)
        form.addRow(row)
        return box

    def _compute_group(self) -> QGroupBox:
        box = QGroupBox("Compute")
        layout = QVBoxLayout(box)
        buttons = QHBoxLayout()
        self.learn = QPushButton("Learn dictionary")
        self.match = QPushButton("Match")
        self.cancel = QPushButton("Cancel")
        self.cancel.setEnabled(False)
        for button in (self.learn, self.match, self.cancel):
            buttons.addWidget(button)
        layout.addLayout(buttons)
        form = QFormLayout()
        self.bars: dict[str, QProgressBar] = {}
        for stage in STAGES:
            bar = QProgressBar()
            bar.setRange(0, 1000)
            bar.setValue(0)
            bar.setTextVisible(True)
            bar.setFormat("%p%")
            self.bars[stage] = bar
            form.addRow(stage.capitalize(), bar)
        layout.addLayout(form)
        self.stage_label = QLabel("idle")
        self.dictionary_label = QLabel("dictionary: none")
        self.dictionary_label.setWordWrap(True)
        layout.addWidget(self.stage_label)
        layout.addWidget(self.dictionary_label)
        return box

    def _correspondence_group(self) -> QGroupBox:
        box = QGroupBox("Correspondence")
        form = QFormLayout(box)
        self.match_descriptor = QComboBox()
        self.match_descriptor.addItems(list(MATCH_DESCRIPTORS))
        self.method = QComboBox()
        self.method.addItems(list(MATCH_METHODS))
        self.n_match_samples = _spin(10, 5000, 1000, 50, tip="FPS points matched from A to B")
        self.n_lines = _spin(0, 5000, 150, 10, tip="How many correspondence lines to draw")
        self.threshold = _spin(0.0, 1.0, 0.15, 0.01, 3, "Geodesic error (fraction of the diameter) counted correct")
        self.accuracy = QLabel("-")
        self.accuracy.setToolTip("Fraction of all matches with geodesic error <= threshold")
        self.ground_truth = QLabel("ground truth: none")
        self.ground_truth.setWordWrap(True)
        form.addRow("Feature", self.match_descriptor)
        form.addRow("Method", self.method)
        form.addRow("Points", self.n_match_samples)
        form.addRow("Lines drawn", self.n_lines)
        form.addRow("Threshold", self.threshold)
        form.addRow("Correct", self.accuracy)
        form.addRow(self.ground_truth)
        return box

    def reset_bars(self) -> None:
        for bar in self.bars.values():
            bar.setValue(0)

    def show_range(self, lo: float, hi: float) -> None:
        """Show ``lo``, ``hi`` in the min / max boxes without firing ``range_changed``."""
        for box, value in ((self.range_min, lo), (self.range_max, hi)):
            with QSignalBlocker(box):
                box.setValue(float(value))
