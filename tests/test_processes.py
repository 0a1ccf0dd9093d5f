"""No child process outlives a killed ``sirf`` command; SIGTERM and SIGINT end it at once and cleanly."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import psutil
import pytest

from conftest import REPO_ROOT, icosphere

pytestmark = pytest.mark.slow

# SIGINT as in a terminal: a job a shell starts in the background inherits SIGINT ignored, and then
# Python installs no KeyboardInterrupt handler (the SIGINT test would see the command run to its end)
ENTRY = (
    "import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
    "from sirf_viewer.cli import main; sys.exit(main())"
)


@pytest.fixture(scope="module")
def big_sphere(tmp_path_factory):
    """An OFF file of a 10242-vertex sphere: big enough for the worker pool (eigenpairs, rings)."""
    V, F = icosphere(5)
    path = tmp_path_factory.mktemp("mesh") / "sphere10k.off"
    lines = ["OFF", f"{len(V)} {len(F)} 0"] + [f"{x:.9f} {y:.9f} {z:.9f}" for x, y, z in V]
    lines += [f"3 {a} {b} {c}" for a, b, c in F]
    path.write_text("\n".join(lines) + "\n")
    return path


def start(args, tmp_path):
    env = dict(os.environ, SIRF_RING_PROCESSES="2", PYTHONPATH=str(REPO_ROOT))
    stderr = open(tmp_path / "stderr.txt", "w")
    process = subprocess.Popen(
        [sys.executable, "-c", ENTRY, *map(str, args)],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=stderr,
        start_new_session=True,
    )
    stderr.close()
    return process


def kill_session(process) -> None:
    """Kill ``process``, its descendants and its whole session's process group (it is the leader)."""
    try:
        descendants = psutil.Process(process.pid).children(recursive=True)
    except psutil.NoSuchProcess:
        descendants = []
    try:
        os.killpg(process.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    for child in descendants:
        try:
            child.kill()
        except psutil.NoSuchProcess:
            pass
    process.kill()
    process.wait(timeout=30)


@pytest.fixture
def spawn(tmp_path):
    """``start`` whose processes (and their workers) are killed at teardown, whatever the test did."""
    processes = []

    def run(args):
        process = start(args, tmp_path)
        processes.append(process)
        return process

    try:
        yield run
    finally:
        for process in processes:
            kill_session(process)


def wait_for_children(process, n: int = 3, timeout: float = 240.0) -> list:
    """The descendants of ``process`` once it has ``n`` of them (the pool's workers are running)."""
    parent = psutil.Process(process.pid)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert process.poll() is None, "the command ended before its worker processes started"
        children = parent.children(recursive=True)
        if len(children) >= n:
            time.sleep(1.0)  # let the pool finish starting
            return parent.children(recursive=True)
        time.sleep(0.2)
    pytest.fail(f"fewer than {n} child processes after {timeout} s")


def survivors(children: list, grace: float = 5.0) -> list:
    time.sleep(grace)
    alive = []
    for child in children:
        try:
            if child.is_running() and child.status() != psutil.STATUS_ZOMBIE:
                alive.append(child)
        except psutil.NoSuchProcess:
            pass
    for child in alive:  # leave nothing behind even when the test fails
        child.kill()
    return alive


def command_args(command, mesh, tmp_path):
    if command == "describe":
        return ["describe", mesh, "--points", "400", "-o", tmp_path / "out.npz"]
    return ["match", mesh, mesh, "--samples", "400", "-o", tmp_path / "out.txt"]


@pytest.mark.parametrize("command", ["describe", "match"])
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
def test_no_child_survives_a_killed_command(big_sphere, tmp_path, spawn, sig, command):
    process = spawn(command_args(command, big_sphere, tmp_path))
    children = wait_for_children(process)
    process.send_signal(sig)
    status = process.wait(timeout=60)
    alive = survivors(children)
    assert not alive, f"still running 5 s after {sig.name}: {[' '.join(c.cmdline())[:120] for c in alive]}"
    if sig == signal.SIGTERM:
        lines = (tmp_path / "stderr.txt").read_text().strip().splitlines()
        assert status == 143 and lines[-1] == f"sirf {command}: terminated", lines[-3:]
        assert "Traceback" not in "\n".join(lines)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith("out.")]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]


def test_sigint_stops_a_running_match_promptly(big_sphere, tmp_path, spawn):
    process = spawn(["match", big_sphere, big_sphere, "--samples", "400", "-o", tmp_path / "m.txt"])
    children = wait_for_children(process)
    time.sleep(2.0)  # well inside the per-shape threads
    process.send_signal(signal.SIGINT)
    status = process.wait(timeout=60)  # bounds "promptly"; no timed assertion
    assert not survivors(children)
    lines = (tmp_path / "stderr.txt").read_text().strip().splitlines()
    assert status == 130 and lines[-1] == "sirf match: interrupted", lines[-3:]


@pytest.mark.shared
def test_no_job_survives_a_killed_eval(tosca_dir, tmp_path, spawn):
    pairs = tmp_path / "pairs.txt"  # 7 pairs: two tasks of eval.PAIRS_PER_TASK, so two jobs run
    pairs.write_text("".join(f"cat0\tcat{k}\n" for k in range(1, 8)))
    process = spawn(
        [
            "eval",
            tosca_dir,
            "--pairs",
            pairs,
            "--jobs",
            "2",
            "--descriptors",
            "sihks",
            "--methods",
            "raw",
            "-o",
            tmp_path / "report",
        ]
    )
    children = wait_for_children(process, n=4)  # resource tracker, forkserver, two jobs
    process.send_signal(signal.SIGKILL)
    process.wait(timeout=60)
    alive = survivors(children)
    assert not alive, [" ".join(c.cmdline())[:120] for c in alive]
