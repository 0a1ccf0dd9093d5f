"""Make the README's screenshots from the REAL window (run under Xvfb; re-executes itself with xvfb-run).

    python tools/screenshots.py [--out docs/screenshots]

Writes ``main_window.png`` (demo pair, SDF shading, rings of a clicked vertex on A and of its
ground-truth match on B), ``correspondence.png`` (the correspondence tab after Match) and
``figure5.png`` (the exported 2x2 figure: SI-HKS raw, SI-RF raw / SI-HKS spectral, SI-RF spectral).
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
            candidate = candidate.resize((int(image.width * factor), int(image.height * factor)), Image.LANCZOS) \
                if candidate.mode == "RGB" else candidate.convert("RGB").resize(
                    (int(image.width * factor), int(image.height * factor)), Image.LANCZOS).quantize(
                    colors=256, dither=Image.NONE)
        candidate.save(image_path, format="PNG", optimize=True)
        if image_path.stat().st_size <= MAX_BYTES:
            break
    print(f"wrote {image_path} ({image_path.stat().st_size // 1024} KB, {candidate.width}x{candidate.height})")


def _grab(window, app) -> "object":
    from PIL import Image
    from PySide6.QtCore import QBuffer, QIODevice

    for plotter in [s.plotter for s in window.slots.values()] + [window.corr_plotter]:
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


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(ROOT / "docs" / "screenshots"))
    parser.add_argument("--timeout", type=float, default=600.0, help="seconds to wait for each engine step")
    args = parser.parse_args()
    _reexec_under_xvfb()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    import tempfile

    import numpy as np
    from PySide6.QtCore import QSettings
    from PySide6.QtWidgets import QApplication

    from sirf_viewer.engine.parallel import pool

    pool.use_processes_by_default()   # as the app does

    app = QApplication.instance() or QApplication(sys.argv[:1])
    from sirf_viewer.gui.app import make_window

    tmp = tempfile.mkdtemp(prefix="sirf-shots-")
    window = make_window(settings=QSettings(os.path.join(tmp, "s.ini"), QSettings.IniFormat),
                         cache_dir=os.path.join(tmp, "cache"))
    window.resize(1500, 860)
    window.show()
    if not _wait(app, lambda: all(s.shape is not None for s in window.slots.values()), args.timeout, "the demo pair"):
        return 1
    _wait(app, lambda: all(s.values is not None for s in window.slots.values()), args.timeout, "SDF shading")
    a, b = window.slots["A"], window.slots["B"]
    mesh_a = a.shape.mesh
    # a vertex on the flank of the body, facing the camera
    cam = np.asarray(a.plotter.camera.position) - np.asarray(a.plotter.camera.focal_point)
    centre = mesh_a.vertices.mean(axis=0)
    score = (mesh_a.vertices - centre) @ (cam / np.linalg.norm(cam)) - 0.5 * np.linalg.norm(
        mesh_a.vertices - centre, axis=1)
    vertex = int(np.argmax(score))
    window.pick_vertex("A", vertex)
    gt = window.ground_truth
    if gt is not None:
        lookup = dict(zip(gt.source.tolist(), gt.target.tolist()))
        if vertex in lookup:
            window.pick_vertex("B", int(lookup[vertex]))
    _wait(app, lambda: a.rings is not None and (gt is None or b.rings is not None), args.timeout, "rings")
    _save_small(out / "main_window.png", _grab(window, app))

    try:
        import sirf_viewer.engine.matching.pipeline  # noqa: F401
    except ImportError as exc:
        print(f"screenshots: skipping correspondence views ({exc})", file=sys.stderr)
        window.close()
        return 0
    window.panel.n_lines.setValue(120)
    window.match("SI-RF", "raw")
    if _wait(app, lambda: window.match_view is not None, args.timeout, "Match"):
        _save_small(out / "correspondence.png", _grab(window, app))
    done: list = []
    window.export_figure5(os.path.join(tmp, "figure5.png"), scale=1.0, done=done.append)
    if _wait(app, lambda: bool(done), 4 * args.timeout, "the 2x2 figure"):
        from PIL import Image

        _save_small(out / "figure5.png", Image.open(os.path.join(tmp, "figure5.png")))
    window.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
