"""The viewer's Match worker process caps glibc's malloc arenas first, as the ``sirf`` CLI does.

``gui.compute_jobs.child_main`` is the worker's entry point; here it runs in this process with
its process-wide side effects (niceness, the lifeline thread) replaced by recorders, so the test
sees the order of its first steps and the job's answer on the pipe. No Qt, no display.
"""

from __future__ import annotations

import multiprocessing
import os
import threading

from sirf_viewer.engine.parallel import lifeline, threads
from sirf_viewer.gui import compute_jobs


def _job(progress) -> str:
    progress("matching", 1.0)
    return "matched"


def test_the_worker_limits_malloc_arenas_before_any_thread(monkeypatch):
    steps: list[tuple[str, int]] = []
    monkeypatch.setattr(threads, "limit_malloc_arenas", lambda *a: steps.append(("arenas", threading.active_count())))
    monkeypatch.setattr(lifeline, "watch_parent", lambda pid: steps.append(("lifeline", threading.active_count())))
    monkeypatch.setattr(os, "nice", lambda increment: 0)  # leave the test process' priority alone
    receiver, sender = multiprocessing.Pipe(duplex=False)
    cancel = multiprocessing.Event()

    compute_jobs.child_main(sender, cancel, os.getpid(), _job, False)

    messages = []
    try:
        while receiver.poll(1.0):
            messages.append(receiver.recv())
    except EOFError:  # the worker closed its end
        pass
    assert [name for name, _ in steps] == ["arenas", "lifeline"]  # capped before the lifeline thread starts
    assert steps[0][1] == steps[1][1]  # and no thread was started in between
    assert messages[-1] == ("done", "matched")
