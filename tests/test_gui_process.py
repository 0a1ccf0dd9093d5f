"""The viewer's compute worker process (``sirf_viewer.gui.process_runner``): progress streams back,
results and errors arrive on the GUI thread, Cancel stops the child (or kills it), the child imports
no Qt, and no child outlives the app (even one killed with SIGKILL).

The job functions below are module-level and Qt-free: the worker process imports this module to
run them (so nothing here imports Qt at module level).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

pytestmark = pytest.mark.gui


# ------------------------------------------------------------------ jobs run in the worker process


def counting_job(n: int, progress) -> dict:
    """Reports n steps, then says which GUI libraries the worker process has loaded."""
    for k in range(n + 1):
        progress("coding", k / n)
        time.sleep(0.01)
    loaded = sorted(m for m in sys.modules if m.split(".")[0] in ("PySide6", "pyvistaqt", "pyvista", "vtkmodules"))
    return {"pid": os.getpid(), "gui_modules": loaded}


def endless_job(progress) -> None:
    """Reports progress until cancelled."""
    while True:
        progress("matching", 0.5)
        time.sleep(0.01)


def deaf_job(pid_file: str, progress) -> None:
    """Writes its pid, then sleeps without ever reporting (so it cannot see a cancel)."""
    with open(pid_file, "w") as handle:
        handle.write(str(os.getpid()))
    progress("matching", 0.1)
    time.sleep(600)


def failing_job(progress) -> None:
    raise ValueError("cat0.off: the mesh has no faces")


def dying_job(progress) -> None:
    os._exit(3)


# ------------------------------------------------------------------------------------------ tests


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        with open(f"/proc/{pid}/stat") as handle:
            return handle.read().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except OSError:
        return False


@pytest.fixture
def runner(qtbot):
    from sirf_viewer.gui.process_runner import ProcessRunner

    runner = ProcessRunner("sirf-test")
    yield runner
    runner.shutdown()


def submit(runner, job, **callbacks):
    return runner.submit(lambda: job, **callbacks)


def test_progress_streams_back_and_the_worker_has_no_qt(qtbot, runner):
    from functools import partial

    seen, results = [], []
    job = submit(runner, partial(counting_job, 20), progress=lambda s, f: seen.append((s, f)), done=results.append)
    qtbot.waitUntil(lambda: runner.worker_pid() is not None, timeout=30_000)
    assert runner.pending() == [job] and runner.busy
    qtbot.waitUntil(lambda: bool(results), timeout=30_000)
    assert results[0]["gui_modules"] == []  # the engine never imports Qt, nor does the worker
    assert results[0]["pid"] != os.getpid()
    fractions = [f for s, f in seen]
    assert seen[0][0] == "coding" and fractions == sorted(fractions) and fractions[-1] == 1.0
    qtbot.waitUntil(lambda: not runner.busy, timeout=5000)
    assert not alive(results[0]["pid"])


def test_jobs_run_one_after_another_and_a_queued_one_is_cancelled(qtbot, runner):
    from functools import partial

    order, cancelled = [], []
    submit(runner, partial(counting_job, 5), done=lambda r: order.append("first"))
    second = submit(
        runner, partial(counting_job, 5), done=lambda r: order.append("second"), cancelled=lambda: cancelled.append(2)
    )
    submit(runner, partial(counting_job, 5), done=lambda r: order.append("third"))
    runner.cancel(second)
    assert second not in runner.pending()
    qtbot.waitUntil(lambda: len(order) == 2, timeout=60_000)
    assert order == ["first", "third"] and cancelled == [2]


def test_cancel_stops_the_worker_at_its_next_report(qtbot, runner):
    ended, cancelled = [], []
    runner.job_ended.connect(ended.append)
    job = submit(runner, endless_job, cancelled=lambda: cancelled.append(1), done=lambda r: pytest.fail("no result"))
    qtbot.waitUntil(lambda: runner.worker_pid() is not None, timeout=30_000)
    pid = runner.worker_pid()
    qtbot.wait(300)
    start = time.monotonic()
    runner.cancel()
    qtbot.waitUntil(lambda: bool(cancelled), timeout=10_000)
    assert time.monotonic() - start < 3.0 and ended == [job] and not runner.busy
    qtbot.waitUntil(lambda: not alive(pid), timeout=5000)


def test_a_worker_deaf_to_cancel_is_killed(qtbot, runner, tmp_path, monkeypatch):
    from functools import partial

    from sirf_viewer.gui import process_runner

    monkeypatch.setattr(process_runner, "KILL_AFTER_S", 0.5)
    pid_file = tmp_path / "pid"
    cancelled = []
    submit(runner, partial(deaf_job, str(pid_file)), cancelled=lambda: cancelled.append(1))
    qtbot.waitUntil(pid_file.exists, timeout=30_000)
    qtbot.wait(100)
    runner.cancel()
    qtbot.waitUntil(lambda: bool(cancelled), timeout=10_000)
    assert not alive(int(pid_file.read_text()))


def test_errors_and_a_dead_worker_are_reported(qtbot, runner):
    errors = []
    submit(runner, failing_job, error=errors.append)
    submit(runner, dying_job, error=errors.append)
    qtbot.waitUntil(lambda: len(errors) == 2, timeout=60_000)
    assert errors[0] == "cat0.off: the mesh has no faces"
    assert "ended without a result (exit status 3)" in errors[1]


APP = r"""
import sys, time
from functools import partial
sys.path.insert(0, {tests!r})
from PySide6.QtWidgets import QApplication
from sirf_viewer.gui.process_runner import ProcessRunner
import test_gui_process as jobs
app = QApplication([])
runner = ProcessRunner("sirf-orphan-test")
runner.submit(lambda: partial(jobs.deaf_job, {pid_file!r}))
while True:
    app.processEvents()
    time.sleep(0.01)
"""


def test_the_worker_dies_with_a_killed_app(tmp_path):
    """SIGKILL the app (no cleanup runs at all): its worker process ends by itself."""
    pid_file = tmp_path / "pid"
    script = APP.format(tests=os.path.dirname(__file__), pid_file=str(pid_file))
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen")
    app = subprocess.Popen([sys.executable, "-c", script], env=env)
    try:
        deadline = time.monotonic() + 60
        while not pid_file.exists() or not pid_file.read_text():
            assert time.monotonic() < deadline and app.poll() is None, "the worker did not start"
            time.sleep(0.05)
        worker = int(pid_file.read_text())
        assert alive(worker)
        app.send_signal(signal.SIGKILL)
        app.wait(10)
        deadline = time.monotonic() + 10
        while alive(worker) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not alive(worker)
    finally:
        if app.poll() is None:
            app.kill()


def test_a_match_in_the_worker_is_the_match_in_process(qtbot, runner, tmp_path):
    """The worker runs the same engine on the same arrays: the same map, bit for bit, and the values
    it computed come back into the app's analyses."""
    from functools import partial

    import numpy as np
    from conftest import icosphere

    from sirf_viewer.engine.api import viewer
    from sirf_viewer.engine.data.demo import write_off
    from sirf_viewer.gui import compute_jobs

    V, F = icosphere(3)
    write_off(tmp_path / "a.off", V, F)
    write_off(tmp_path / "b.off", V * [1.0, 0.8, 0.6], F)
    settings = viewer.MatchSettings(descriptor="SI-RF", method="spectral", n_samples=100)
    here = [viewer.load_shape(tmp_path / name) for name in ("a.off", "b.off")]
    expected = viewer.run_match(here[0], here[1], settings)
    a, b = (viewer.load_shape(tmp_path / name) for name in ("a.off", "b.off"))
    payloads = compute_jobs.match_payloads(a, b, settings)
    outcomes = []
    job = partial(compute_jobs.match_job, *payloads, settings, None, None, None, None, True)
    submit(runner, job, done=outcomes.append, error=pytest.fail)
    qtbot.waitUntil(lambda: bool(outcomes), timeout=180_000)
    got = outcomes[0]
    assert np.array_equal(got.result.source_vertices, expected.source_vertices)
    assert np.array_equal(got.result.target_vertices, expected.target_vertices)
    assert got.field is not None and got.field.nearest.shape == (b.mesh.n_vertices,)
    compute_jobs.restore_into(a, got.cached_a)
    assert np.array_equal(a.analysis.cached_value("descriptors"), here[0].analysis.cached_value("descriptors"))
