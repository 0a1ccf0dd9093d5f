"""Worker processes that die with the process that started them.

A ``concurrent.futures`` worker made by a ``forkserver`` is the forkserver's child, not its
user's, and it waits on a pipe whose both ends it holds: when the user's process is killed
(SIGKILL, the kernel's OOM killer) nothing tells the worker, and it lives on, keeping the
forkserver (which serves as long as a worker holds its "alive" pipe) and the resource tracker
(which runs as long as a process holds its pipe) alive too. :func:`watch_parent`, called first
thing in each worker (the pool's initializer), closes that gap:

* a daemon thread waits on a Linux ``pidfd`` of the user's process (readable the moment it
  exits, whatever killed it; no polling, no pid reuse), or, where there is no ``pidfd``, polls
  every :data:`POLL_SECONDS` whether it still exists and is not a zombie; when it is gone the
  worker ends itself at once (``os._exit``), so the forkserver and the resource tracker, having
  no client left, end too;
* ``SIGINT`` is ignored in the worker: a Ctrl-C in a terminal goes to the whole process group,
  and the user's process, which handles it, stops the workers.

The thread needs the GIL for a moment to end the process, so a worker stuck in one long C call
that holds the GIL ends when that call returns (in this project: milliseconds to a few seconds).
No parent-death signal (``PR_SET_PDEATHSIG``) is used: it fires when the *thread* that created
the child ends, and the forkserver (the workers' real parent) may be started from a
short-lived thread of the user's process.
"""

from __future__ import annotations

import os
import select
import signal
import threading

#: seconds between checks when the platform has no pidfd
POLL_SECONDS = 0.5
#: exit status of a worker that ended because its user's process was gone
ORPHAN_EXIT_STATUS = 70


def watch_parent(parent_pid: int) -> None:
    """End this process as soon as process ``parent_pid`` ends (and ignore SIGINT here).

    Parameters
    ----------
    parent_pid : int
        Process id of the process that owns this worker (``os.getpid()`` there, passed through
        the pool's ``initargs``). If it is already gone, this process ends at once.
    """
    parent_pid = int(parent_pid)
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not the main thread of the worker: leave signals alone
        pass
    pidfd = _pidfd(parent_pid)
    if pidfd is None and not _alive(parent_pid):
        os._exit(ORPHAN_EXIT_STATUS)
    thread = threading.Thread(target=_wait_then_exit, args=(parent_pid, pidfd), name="sirf-lifeline", daemon=True)
    thread.start()


def _pidfd(pid: int):
    """A pidfd of ``pid`` (Linux >= 5.3), or None where there is none (then it is polled)."""
    opener = getattr(os, "pidfd_open", None)
    if opener is None:
        return None
    try:
        return opener(pid)
    except ProcessLookupError:
        os._exit(ORPHAN_EXIT_STATUS)
    except OSError:  # ENOSYS (old kernel), EPERM (sandbox): poll instead
        return None


def _alive(pid: int) -> bool:
    """True while process ``pid`` exists and is not a zombie."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    try:
        with open(f"/proc/{pid}/stat", "rb") as handle:
            return handle.read().rsplit(b")", 1)[1].split()[0] not in (b"Z", b"X")
    except (OSError, IndexError):
        return True


def _wait_then_exit(pid: int, pidfd) -> None:
    if pidfd is not None:
        while True:
            try:
                readable, _, _ = select.select([pidfd], [], [])
            except InterruptedError:
                continue
            if readable:
                break
    else:
        event = threading.Event()
        while _alive(pid):
            event.wait(POLL_SECONDS)
    os._exit(ORPHAN_EXIT_STATUS)


def kill_executor(pool) -> None:
    """Kill the processes of a ``concurrent.futures.ProcessPoolExecutor`` at once and shut it down
    without waiting (for an interrupted run: the running tasks' results are not wanted)."""
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        try:
            process.kill()
        except (OSError, ValueError, AttributeError):
            pass
    pool.shutdown(wait=False, cancel_futures=True)
