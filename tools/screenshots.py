"""Make the README's screenshots from the REAL window (run under Xvfb; re-executes itself with xvfb-run).

    python tools/screenshots.py [--out docs/screenshots]

Writes ``main_window.png`` (demo pair, SDF shading in a shared colour range, rings of a clicked
vertex on A and of its ground-truth match on B, the hover readout of a vertex of B in the status
bar), ``correspondence.png`` (the correspondence tab after Match, with a point of A clicked: its
match selected in amber, B shaded by feature distance) and, with ``--figure5``, ``figure5.png``
(the exported 2x2 figure: SI-HKS raw, SI-RF raw / SI-HKS spectral, SI-RF spectral; four matches).
Views that need an engine step this build lacks are skipped with a message.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAX_BYTES = 300_000


def _reexec_under_xvfb() -> None:
    if os.environ.get("DISPLAY") or os.environ.get("SIRF_SCREENSHOTS_CHILD"):
        return
    xvfb = shutil.which("xvfb-run")
    if xvfb is None:
        sys.exit("tools/screenshots.py: no DISPLAY and no xvfb-run (apt-get install xvfb xauth)")
    env = dict(os.environ, SIRF_SCREENSHOTS_CHILD="1", QT_QPA_PLATFORM="xcb")
    env.pop("PYVISTA_OFF_SCREEN", None)
    cmd = [xvfb, "-a", "-s", "-screen 0 1600x1000x24", sys.executable, *sys.argv]
    sys.exit(subprocess.call(cmd, env=env))


def _pump(app, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        app.processEvents()
        time.sleep(0.01)


def _wait(app, condition, timeout: float, what: str) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        app.processEvents()
        if condition():
            return True
        time.sleep(0.02)
    print(f"screenshots: gave up waiting for {what} after {timeout:.0f} s", file=sys.stderr)
    return False


def _save_small(image_path: Path, pil_image) -> None:
    """PNG under MAX_BYTES: optimise, then reduce colours, then size if still too big."""
    from PIL import Image

    image = pil_image.convert("RGB")
    for step in range(6):
        candidate = image if step == 0 else image.quantize(colors=256 if step < 3 else 128, dither=Image.NONE)
        if step >= 2:
            factor = 0.85 ** (step - 1)
            candidate = (
                candidate.resize((int(image.width * factor), int(image.height * factor)), Image.LANCZOS)
                if candidate.mode == "RGB"
                else candidate.convert("RGB")
                .resize((int(image.width * factor), int(image.height * factor)), Image.LANCZOS)
                .quantize(colors=256, dither=Image.NONE)
            )
        candidate.save(image_path, format="PNG", optimize=True)
        if image_path.stat().st_size <= MAX_BYTES:
            break
    print(f"wrote {image_path} ({image_path.stat().st_size // 1024} KB, {candidate.width}x{candidate.height})")


def _grab(window, app) -> "object":
    from PIL import Image
    from PySide6.QtCore import QBuffer, QIODevice

    for plotter in window.plotters.values():
        plotter.render()
    for _ in range(20):
        app.processEvents()
        time.sleep(0.02)
    pixmap = window.grab()
    buffer = QBuffer()
    buffer.open(QIODevice.WriteOnly)
    pixmap.save(buffer, "PNG")
    import io

    return Image.open(io.BytesIO(bytes(buffer.data())))


def _display_xy(plotter, point) -> tuple[float, float]:
    from sirf_viewer.scene.picking import world_to_display

    x, y, _ = world_to_display(plotter.renderer, point)
    return x, y


def _widget_pos(plotter, point):
    from PySide6.QtCore import QPoint

    x, y = _display_xy(plotter, point)
    ratio = plotter.devicePixelRatioF()
    return QPoint(int(round(x / ratio)), int(round(plotter.height() - 1 - y / ratio)))


def _hover(app, widget, pos) -> None:
    """A real Qt mouse-move event over ``widget`` (the status bar then shows the readout)."""
    from PySide6.QtCore import QEvent, QPointF, Qt
    from PySide6.QtGui import QMouseEvent

    app.sendEvent(
        widget,
        QMouseEvent(
            QEvent.MouseMove, QPointF(pos), QPointF(widget.mapToGlobal(pos)), Qt.NoButton, Qt.NoButton, Qt.NoModifier
        ),
    )
    _pump(app, 0.3)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(ROOT / "docs" / "screenshots"))
    parser.add_argument("--timeout", type=float, default=600.0, help="seconds to wait for each engine step")
    parser.add_argument("--figure5", action="store_true", help="also export the 2x2 figure (four matches)")
    args = parser.parse_args()
    _reexec_under_xvfb()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    import tempfile

    import numpy as np
    from PySide6.QtCore import QSettings
    from PySide6.QtWidgets import QApplication

    from sirf_viewer.engine.parallel import pool

    pool.use_processes_by_default()  # as the app does

    app = QApplication.instance() or QApplication(sys.argv[:1])
    from sirf_viewer.gui.app import make_window

    tmp = tempfile.mkdtemp(prefix="sirf-shots-")
    window = make_window(
        settings=QSettings(os.path.join(tmp, "s.ini"), QSettings.IniFormat), cache_dir=os.path.join(tmp, "cache")
    )
    window.resize(1500, 860)
    window.show()
    sides = window.model.sides
    if not _wait(app, lambda: all(s.shape is not None for s in sides.values()), args.timeout, "the demo pair"):
        return 1
    _wait(app, lambda: all(s.values is not None for s in sides.values()), args.timeout, "SDF shading")
    plotter_a, plotter_b = window.views["A"].plotter, window.views["B"].plotter
    mesh_a, mesh_b = sides["A"].mesh, sides["B"].mesh
    # a vertex on the flank of the body, facing the camera
    cam = np.asarray(plotter_a.camera.position) - np.asarray(plotter_a.camera.focal_point)
    centre = mesh_a.vertices.mean(axis=0)
    score = (mesh_a.vertices - centre) @ (cam / np.linalg.norm(cam)) - 0.5 * np.linalg.norm(
        mesh_a.vertices - centre, axis=1
    )
    vertex = int(np.argmax(score))
    window.pick_vertex("A", vertex)
    gt = window.ground_truth
    match_b = None
    if gt is not None:
        lookup = dict(zip(gt.source.tolist(), gt.target.tolist()))
        match_b = lookup.get(vertex)
        if match_b is not None:
            window.pick_vertex("B", int(match_b))
    _wait(
        app,
        lambda: sides["A"].rings is not None and (match_b is None or sides["B"].rings is not None),
        args.timeout,
        "rings",
    )
    hover_vertex = int(np.argmax(mesh_b.vertices @ (cam / np.linalg.norm(cam))))  # front of B
    _hover(app, plotter_b, _widget_pos(plotter_b, mesh_b.vertices[hover_vertex]))
    _save_small(out / "main_window.png", _grab(window, app))

    window.panel.n_lines.setValue(120)
    window.panel.flush()
    window.match("SI-RF", "raw")
    if _wait(app, lambda: window.model.match is not None, args.timeout, "Match"):
        mv = window.model.match
        _wait(app, lambda: mv.field is not None, args.timeout, "feature field")
        _pump(app, 0.5)
        window.click_correspondence(*_display_xy(window.corr_plotter, mesh_a.vertices[vertex]))
        _wait(app, lambda: mv.distance_b is not None, args.timeout, "feature distances")
        _hover(app, window.corr_plotter, _widget_pos(window.corr_plotter, mesh_a.vertices[vertex]))
        _save_small(out / "correspondence.png", _grab(window, app))
    if args.figure5:
        done: list = []
        window.export_figure5(os.path.join(tmp, "figure5.png"), scale=1.0, done=done.append)
        if _wait(app, lambda: bool(done), 4 * args.timeout, "the 2x2 figure"):
            from PIL import Image

            _save_small(out / "figure5.png", Image.open(os.path.join(tmp, "figure5.png")))
    window.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
