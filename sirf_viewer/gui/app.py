"""``sirf-viewer [A] [B]``: open the desktop viewer (with no files: the bundled demo pair)."""

from __future__ import annotations

import argparse
import sys
from typing import Optional, Sequence


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sirf-viewer", description="SI-RF desktop viewer: rings, descriptors and correspondences of two shapes"
    )
    parser.add_argument("shape_a", nargs="?", help="mesh file for shape A (OFF/OBJ/PLY/STL)")
    parser.add_argument("shape_b", nargs="?", help="mesh file for shape B")
    parser.add_argument("--ground-truth", metavar="MAP", help="map file of 'source target' vertex ids (0-based)")
    return parser


def make_window(shape_a: Optional[str] = None, shape_b: Optional[str] = None, **kwargs):
    """Create the :class:`~sirf_viewer.gui.main_window.MainWindow` and start loading (a QApplication must exist)."""
    from .main_window import MainWindow

    window = MainWindow(**kwargs)
    if shape_a is None and shape_b is None:
        window.open_demo()
    else:
        window.open_pair(shape_a, shape_b)
    return window


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    from PySide6.QtWidgets import QApplication

    from sirf_viewer.engine.parallel import pool

    pool.use_processes_by_default()  # rings of many points in worker processes

    app = QApplication.instance() or QApplication(sys.argv[:1])
    app.setApplicationName("sirf-viewer")
    app.setOrganizationName("sirf-viewer")
    window = make_window(args.shape_a, args.shape_b)
    app.aboutToQuit.connect(window.shutdown)
    if args.ground_truth:
        window.pending_ground_truth = args.ground_truth  # applied once both shapes are loaded
        _apply_ground_truth_when_loaded(window, args.ground_truth)
    window.show()
    return int(app.exec())


def _apply_ground_truth_when_loaded(window, path: str) -> None:
    from PySide6.QtCore import QTimer

    from sirf_viewer.engine.api import viewer

    def check() -> None:
        a, b = window.shape("A"), window.shape("B")
        if a is None or b is None:
            QTimer.singleShot(200, check)
            return
        try:
            window.set_ground_truth(viewer.ground_truth_from_map(path, a.mesh, b.mesh))
        except ValueError as exc:
            window.show_error("Cannot read ground truth", str(exc))

    QTimer.singleShot(200, check)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
