"""The File > Export figure dialog; remembers its folder, resolution and transparency (QSettings)."""

from __future__ import annotations

import os
from collections.abc import Callable

from PySide6.QtCore import QSettings, QStandardPaths
from PySide6.QtWidgets import (
    QCheckBox,
    QComboBox,
    QDialog,
    QDialogButtonBox,
    QDoubleSpinBox,
    QFileDialog,
    QFormLayout,
    QHBoxLayout,
    QLineEdit,
    QPushButton,
    QWidget,
)

CHOICES = (
    ("Shape A view", "A"),
    ("Shape B view", "B"),
    ("Correspondence view", "correspondence"),
    ("2x2 figure (Fig. 5: SI-HKS/SI-RF x raw/spectral)", "figure5"),
)


def default_folder() -> str:
    """The user's Pictures folder (else the home folder): where a first export goes."""
    pictures = QStandardPaths.writableLocation(QStandardPaths.PicturesLocation)
    return pictures if pictures and os.path.isdir(pictures) else os.path.expanduser("~")


class ExportDialog(QDialog):
    """Pick what to export, the PNG file, the resolution (1-4x the window) and a transparent background.

    Parameters
    ----------
    settings : QSettings or None
        Holds ``export/folder``, ``export/scale``, ``export/transparent`` and ``export/view`` between runs.
    name_for : callable(view key) -> str, or None
        The default file name for a view (e.g. ``cat0_cat1_correspondence.png``); it follows the
        chosen view until the user edits the name.
    """

    def __init__(
        self,
        parent=None,
        has_match: bool = False,
        settings: QSettings | None = None,
        name_for: Callable[[str], str] | None = None,
    ) -> None:
        super().__init__(parent)
        self.setWindowTitle("Export figure")
        self.settings = settings
        self.name_for = name_for or (lambda which: f"{which}.png")
        form = QFormLayout(self)
        self.what = QComboBox()
        for label, key in CHOICES:
            self.what.addItem(label, key)
        remembered = self._value("view", "correspondence" if has_match else "A")
        keys = [key for _, key in CHOICES]
        if remembered in ("correspondence", "figure5") and not has_match:
            remembered = "A"
        self.what.setCurrentIndex(keys.index(remembered) if remembered in keys else 0)
        self.scale = QDoubleSpinBox()
        self.scale.setRange(1.0, 4.0)
        self.scale.setSingleStep(0.5)
        self.scale.setValue(float(self._value("scale", 2.0)))
        self.scale.setSuffix(" x window")
        self.transparent = QCheckBox("Transparent background")
        self.transparent.setChecked(str(self._value("transparent", "false")).lower() in ("true", "1"))
        self.folder = str(self._value("folder", default_folder()))
        if not os.path.isdir(self.folder):
            self.folder = default_folder()
        self.path = QLineEdit(self._default_path())
        self._auto_name = True
        self.path.textEdited.connect(lambda *_: setattr(self, "_auto_name", False))
        self.what.currentIndexChanged.connect(self._view_changed)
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

    def _value(self, name: str, default):
        if self.settings is None:
            return default
        value = self.settings.value(f"export/{name}", default)
        return default if value is None else value

    def _default_path(self) -> str:
        return os.path.join(self.folder, self.name_for(self.what.currentData()))

    def _view_changed(self) -> None:
        if self._auto_name:
            self.path.setText(self._default_path())

    def _browse(self) -> None:
        path, _ = QFileDialog.getSaveFileName(self, "Export PNG", self.path.text(), "PNG images (*.png)")
        if path:
            self._auto_name = False
            self.path.setText(path if path.lower().endswith(".png") else path + ".png")

    def values(self) -> tuple[str, str, float, bool]:
        """(which, path, scale, transparent)."""
        return self.what.currentData(), self.path.text(), float(self.scale.value()), self.transparent.isChecked()

    def remember(self) -> None:
        """Store the folder of the chosen file, the resolution, the transparency and the view."""
        if self.settings is None:
            return
        which, path, scale, transparent = self.values()
        folder = os.path.dirname(os.path.abspath(path))
        self.settings.setValue("export/folder", folder)
        self.settings.setValue("export/scale", float(scale))
        self.settings.setValue("export/transparent", bool(transparent))
        self.settings.setValue("export/view", which)
