"""What a user of the desktop viewer waits for, measured on the REAL window under Xvfb; prints JSON.

    python benchmarks/bench_gui.py [--sizes 5k,80k] [--clicks 10] [--idle 20] [--out FILE]

Without a DISPLAY it re-executes itself under ``xvfb-run``. Every figure is from the Qt mouse
event (QTest on the render window, at the pixel of a vertex seen from the camera) to the end
of the render that shows the result:

* ``click_to_rings_s``: a click on a shape view -> its rings drawn (median / max of N clicks);
* ``hover_readout_s``: a mouse move -> the status-bar readout of the vertex under the cursor;
* ``feature_distance_shading_s`` (5k): after a Match, a click on A in the correspondence view ->
  B shaded by feature distance;
* ``idle_cpu_percent``: CPU time of the whole process (all threads) over ``--idle`` seconds of
  an idle event loop, in % of one core;
* ``load_during_match_s`` (5k): File > Open B while a Match runs (in its worker process) -> the
  new B drawn, ``--load-runs`` times, each ``--load-after`` seconds into a new Match.

5k is the bundled demo pair; 80k is the demo shape subdivided twice (midpoint subdivision,
75k vertices), written to a temporary folder. Wall and CPU seconds and the load average are
printed with the figures: the machine may be shared.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def _reexec_under_xvfb() -> None:
    if os.environ.get("DISPLAY") or os.environ.get("SIRF_BENCH_CHILD"):
        return
    xvfb = shutil.which("xvfb-run")
    if xvfb is None:
        sys.exit("bench_gui.py: no DISPLAY and no xvfb-run (apt-get install xvfb xauth)")
    env = dict(os.environ, SIRF_BENCH_CHILD="1", QT_QPA_PLATFORM="xcb")
    env.pop("PYVISTA_OFF_SCREEN", None)
    sys.exit(subprocess.call([xvfb, "-a", "-s", "-screen 0 1600x1000x24", sys.executable, *sys.argv], env=env))


def hover(widget, pos) -> None:
    """A real Qt mouse-move event (no button) at widget position ``pos``."""
    from PySide6.QtCore import QEvent, QPointF, Qt
    from PySide6.QtGui import QMouseEvent
    from PySide6.QtWidgets import QApplication

    QApplication.sendEvent(
        widget,
        QMouseEvent(
            QEvent.MouseMove, QPointF(pos), QPointF(widget.mapToGlobal(pos)), Qt.NoButton, Qt.NoButton, Qt.NoModifier
        ),
    )


def cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def process_cpu_seconds(pid: int | None) -> float | None:
    """CPU seconds (user + system) of process ``pid`` so far, from /proc (None when it is gone)."""
    if pid is None:
        return None
    try:
        with open(f"/proc/{pid}/stat") as handle:
            fields = handle.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class Driver:
    """Runs the real MainWindow and sends it real Qt mouse events."""

    def __init__(self, auto_shading: bool) -> None:
        from PySide6.QtCore import QSettings
        from PySide6.QtWidgets import QApplication

        self.app = QApplication.instance() or QApplication([])
        from sirf_viewer.gui.main_window import MainWindow

        self.tmp = tempfile.mkdtemp(prefix="bench-gui-")
        settings = QSettings(os.path.join(self.tmp, "s.ini"), QSettings.IniFormat)
        self.window = MainWindow(settings=settings, cache_dir="", auto_shading=auto_shading)
        self.window.resize(1400, 820)
        self.window.show()
        self.pump(0.5)

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.app.processEvents()
            time.sleep(0.002)

    def wait(self, condition, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.app.processEvents()
            if condition():
                return True
            time.sleep(0.001)
        return False

    def wait_idle_loop(self, condition, timeout: float, every_ms: int = 20) -> bool:
        """Wait in a real event loop (as the app does), checking ``condition`` every ``every_ms``
        ms: the process's CPU time is then the app's, not this driver's polling."""
        from PySide6.QtCore import QEventLoop, QTimer

        loop, end = QEventLoop(), time.monotonic() + timeout
        timer = QTimer()
        timer.timeout.connect(lambda: (condition() or time.monotonic() > end) and loop.quit())
        timer.start(every_ms)
        loop.exec()
        timer.stop()
        return bool(condition())

    def front_points(self, plotter, vertices: np.ndarray, n: int, seed: int = 0, pick=None):
        """Widget positions of ``n`` vertices facing the camera (among the front 10%), each on the
        surface at its pixel when ``pick(x, y)`` (display pixels -> vertex or None) is given."""
        from PySide6.QtCore import QPoint

        from sirf_viewer.scene.picking import world_to_display

        cam = np.asarray(plotter.camera.position) - np.asarray(plotter.camera.focal_point)
        depth = vertices @ (cam / np.linalg.norm(cam))
        front = np.argsort(-depth)[: max(n, len(vertices) // 10)]
        rng = np.random.default_rng(seed)
        ratio = plotter.devicePixelRatioF()
        points = []
        for v in rng.permutation(front):
            x, y, _ = world_to_display(plotter.renderer, vertices[v])
            pos = QPoint(int(round(x / ratio)), int(round(plotter.height() - 1 - y / ratio)))
            if pick is not None and pick(pos.x() * ratio, (plotter.height() - 1 - pos.y()) * ratio) is None:
                continue  # a silhouette pixel that misses the surface
            points.append(pos)
            if len(points) == n:
                break
        return points

    def measure(self, name: str, action, timeout: float = 60.0) -> float | None:
        self.window.perf.pop(name, None)
        action()
        if not self.wait(lambda: name in self.window.perf, timeout):
            return None
        return self.window.perf[name]

    def close(self) -> None:
        self.window.close()
        self.pump(0.2)
        shutil.rmtree(self.tmp, ignore_errors=True)


def _stats(values: list) -> dict:
    got = [v for v in values if v is not None]
    if not got:
        return {"n": 0}
    return {
        "median": round(float(np.median(got)), 4),
        "max": round(float(np.max(got)), 4),
        "n": len(got),
        "missed": len(values) - len(got),
    }


def bench_size(driver: Driver, path_a: str, path_b: str, clicks: int, with_match: bool) -> dict:
    from PySide6.QtCore import Qt
    from PySide6.QtTest import QTest

    w = driver.window
    w.open_pair(path_a, path_b)
    t0 = time.monotonic()
    driver.wait(lambda: w.shape("A") is not None and w.shape("B") is not None, 600)
    out = {"vertices": w.shape("A").mesh.n_vertices, "load_pair_s": round(time.monotonic() - t0, 3)}
    if w.auto_shading:
        driver.wait(lambda: all(w.model.sides[k].values is not None for k in "AB"), 600)
    driver.wait(lambda: not w.interactive.busy and not w.loader.busy, 600)
    driver.pump(0.3)
    plotter = w.views["A"].plotter
    V = w.shape("A").mesh.vertices
    cpu0, wall0 = cpu_seconds(), time.monotonic()
    times = []
    pick = lambda x, y: w.pick("A", x, y)  # noqa: E731
    for pos in driver.front_points(plotter, V, clicks, pick=pick):
        times.append(
            driver.measure("click_to_rings", lambda p=pos: QTest.mouseClick(plotter, Qt.LeftButton, Qt.NoModifier, p))
        )
        driver.pump(0.05)
    out["click_to_rings_s"] = _stats(times)
    out["click_cpu_s"] = round(cpu_seconds() - cpu0, 3)
    out["click_wall_s"] = round(time.monotonic() - wall0, 3)
    hovers = []
    for pos in driver.front_points(plotter, V, clicks, seed=1, pick=pick):
        hovers.append(driver.measure("hover_readout", lambda p=pos: hover(plotter, p), timeout=5))
        driver.pump(0.03)
    out["hover_readout_s"] = _stats(hovers)
    out["hover_text"] = w.readout.text()
    if with_match:
        out.update(bench_match(driver, clicks))
    return out


def bench_match(driver: Driver, clicks: int) -> dict:
    from PySide6.QtCore import Qt
    from PySide6.QtTest import QTest

    w = driver.window
    out = {}
    t0, cpu0 = time.monotonic(), cpu_seconds()
    worker = {"cpu": None}

    def matched() -> bool:  # also samples the worker process's CPU time until it ends
        worker["cpu"] = process_cpu_seconds(w.compute.worker_pid()) or worker["cpu"]
        return w.model.match is not None

    QTest.mouseClick(w.panel.match, Qt.LeftButton)
    ok = driver.wait_idle_loop(matched, 1800)
    out["match_s"] = round(time.monotonic() - t0, 2) if ok else None  # to 20 ms
    out["match_cpu_s_app"] = round(cpu_seconds() - cpu0, 2)  # the app's own work during the Match
    out["match_cpu_s_worker"] = worker["cpu"]  # its last sample before the result arrived
    t0 = time.monotonic()
    driver.wait(lambda: w.model.match is not None and w.model.match.field is not None, 600)
    out["feature_field_after_match_s"] = round(time.monotonic() - t0, 3)
    driver.pump(0.3)
    plotter = w.corr_plotter
    V = w.shape("A").mesh.vertices
    times = []

    def pick(x, y):  # only clicks that land on A select a match
        side, vertex = w.pick_correspondence(x, y)
        return vertex if side == "A" else None

    for pos in driver.front_points(plotter, V, clicks, seed=2, pick=pick):
        times.append(
            driver.measure(
                "distance_shading", lambda p=pos: QTest.mouseClick(plotter, Qt.LeftButton, Qt.NoModifier, p), 30
            )
        )
        driver.pump(0.05)
    out["feature_distance_shading_s"] = _stats(times)
    return out


def bench_idle(driver: Driver, seconds: float) -> dict:
    from PySide6.QtCore import QEventLoop, QTimer

    driver.wait(
        lambda: not (driver.window.compute.busy or driver.window.interactive.busy or driver.window.loader.busy), 600
    )
    driver.pump(1.0)
    cpu0, wall0 = cpu_seconds(), time.monotonic()
    loop = QEventLoop()  # a local loop: QApplication.exec() returning would stop the worker threads
    QTimer.singleShot(int(seconds * 1000), loop.quit)
    loop.exec()
    cpu, wall = cpu_seconds() - cpu0, time.monotonic() - wall0
    return {
        "idle_cpu_percent": round(100.0 * cpu / wall, 2),
        "idle_wall_s": round(wall, 2),
        "idle_cpu_s": round(cpu, 3),
    }


def bench_load_during_match(driver: Driver, files: tuple[str, str], runs: int, into: float) -> dict:
    """``runs`` times: start a Match that is not cached, let it run ``into`` seconds, then open another
    B (alternately ``files``); from the call of File > Open's handler to the new B drawn."""
    w = driver.window
    w.panel.method.setCurrentText("spectral")
    times, cpus, running, cancelled, loads = [], [], [], [], []
    for k in range(runs):
        w.match()
        driver.wait(lambda: any(bar.value() > 0 for bar in w.panel.bars.values()), 120)
        driver.pump(into)
        running.append(bool(w.compute_jobs))
        old = w.shape("B")
        loads.append(round(os.getloadavg()[0], 2))
        t0, cpu0 = time.perf_counter(), cpu_seconds()
        w.open_file("B", files[k % 2])
        ok = driver.wait(lambda: w.shape("B") is not old, 300)
        times.append(round(time.perf_counter() - t0, 3) if ok else None)
        cpus.append(round(cpu_seconds() - cpu0, 3))
        if not ok:  # show where every thread is
            import faulthandler

            print("load during match: not done after 300 s; loader jobs", w.loader.pending(), file=sys.stderr)
            faulthandler.dump_traceback(all_threads=True)
        cancelled.append(driver.wait(lambda: not w.compute_jobs, 120))
        driver.wait(lambda: not w.loader.busy and not w.interactive.busy, 120)
        driver.pump(0.5)
    return {
        "load_during_match_s": times,
        "load_during_match_app_cpu_s": cpus,
        "load_during_match_load_avg": loads,
        "match_was_running": running,
        "obsolete_match_cancelled_within_120s": cancelled,
    }


def main() -> int:
    _reexec_under_xvfb()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="5k,80k")
    parser.add_argument("--clicks", type=int, default=10)
    parser.add_argument("--idle", type=float, default=20.0)
    parser.add_argument("--no-match", action="store_true", help="skip Match, feature distances and load-during-match")
    parser.add_argument("--load-runs", type=int, default=3, help="loads during a running Match (5k)")
    parser.add_argument("--load-after", type=float, default=2.0, help="seconds into the Match before each load")
    parser.add_argument("--out", help="also write the JSON here")
    args = parser.parse_args()
    os.environ.setdefault("QT_QPA_PLATFORM", "xcb")
    from sirf_viewer.engine.api import viewer as bridge
    from sirf_viewer.engine.data.demo import write_off
    from sirf_viewer.engine.geometry.mesh import load_mesh

    demo_a, demo_b, _ = bridge.demo_files()
    report: dict = {"load_avg_start": [round(x, 2) for x in os.getloadavg()], "cpu_count": os.cpu_count()}
    wall0, cpu0 = time.monotonic(), cpu_seconds()
    sizes = args.sizes.split(",")
    tmp = tempfile.mkdtemp(prefix="bench-gui-meshes-")
    try:
        if "5k" in sizes:
            driver = Driver(auto_shading=True)
            report["5k"] = bench_size(driver, demo_a, demo_b, args.clicks, with_match=not args.no_match)
            report["idle"] = bench_idle(driver, args.idle)
            if not args.no_match:
                files = (demo_a, demo_b)
                report["5k"].update(bench_load_during_match(driver, files, args.load_runs, args.load_after))
            driver.close()
        if "80k" in sizes:
            from _meshes import subdivide_arrays  # benchmarks/ is the script's folder

            mesh = load_mesh(demo_a)
            V, F = mesh.vertices, mesh.faces
            for _ in range(2):
                V, F = subdivide_arrays(V, F)
            big = os.path.join(tmp, "demo_a_80k.off")
            write_off(big, V, F)
            driver = Driver(auto_shading=False)
            report["80k"] = bench_size(driver, big, big, args.clicks, with_match=False)
            driver.close()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    report["total_wall_s"] = round(time.monotonic() - wall0, 1)
    report["total_cpu_s"] = round(cpu_seconds() - cpu0, 1)
    report["load_avg_end"] = [round(x, 2) for x in os.getloadavg()]
    text = json.dumps(report, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
