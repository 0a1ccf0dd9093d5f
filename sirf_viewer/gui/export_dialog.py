"""The File > Export figure dialog."""

from __future__ import annotations

from PySide6.QtWidgets import (QCheckBox, QComboBox, QDialog, QDialogButtonBox, QDoubleSpinBox, QFileDialog,
                               QFormLayout, QHBoxLayout, QLineEdit, QPushButton, QWidget)

CHOICES = (("Shape A view", "A"), ("Shape B view", "B"), ("Correspondence view", "correspondence"),
           ("2x2 figure (Fig. 5: SI-HKS/SI-RF x raw/spectral)", "figure5"))


class ExportDialog(QDialog):
    """Pick what to export, the PNG file, the resolution (1-4x the window) and a transparent background."""

    def __init__(self, parent=None, has_match: bool = False) -> None:
        super().__init__(parent)
        self.setWindowTitle("Export figure")
        form = QFormLayout(self)
        self.what = QComboBox()
        for label, key in CHOICES:
            self.what.addItem(label, key)
        if has_match:
            self.what.setCurrentIndex(2)
        self.scale = QDoubleSpinBox()
        self.scale.setRange(1.0, 4.0)
        self.scale.setSingleStep(0.5)
        self.scale.setValue(2.0)
        self.scale.setSuffix(" x window")
        self.transparent = QCheckBox("Transparent background")
        self.path = QLineEdit("figure.png")
        browse = QPushButton("...")
        browse.clicked.connect(self._browse)
        row = QWidget()
        line = QHBoxLayout(row)
        line.setContentsMargins(0, 0, 0, 0)
        line.addWidget(self.path, 1)
        line.addWidget(browse)
        form.addRow("View", self.what)
        form.addRow("File", row)
        form.addRow("Resolution", self.scale)
        form.addRow(self.transparent)
        buttons = QDialogButtonBox(QDialogButtonBox.Ok | QDialogButtonBox.Cancel)
        buttons.accepted.connect(self.accept)
        buttons.rejected.connect(self.reject)
        form.addRow(buttons)

    def _browse(self) -> None:
        path, _ = QFileDialog.getSaveFileName(self, "Export PNG", self.path.text(), "PNG images (*.png)")
        if path:
            self.path.setText(path if path.lower().endswith(".png") else path + ".png")

    def values(self) -> tuple[str, str, float, bool]:
        """(which, path, scale, transparent)."""
        return self.what.currentData(), self.path.text(), float(self.scale.value()), self.transparent.isChecked()
