"""Peak memory of the viewer's Match worker process (``gui.compute_jobs.child_main``).

The app runs a Match in a worker process (a forkserver child, as ``gui.process_runner`` starts
it) that may start ring/eigenpair worker processes of its own. This benchmark starts that
worker the same way, without Qt, on a pair of meshes, and samples its process tree
(``_proctree.TreeMonitor``: summed RSS and PSS, CPU seconds of every process) until the job's
answer arrives. With ``--code OLD_CHECKOUT`` (repeatable) the same job also runs with another
checkout's ``sirf_viewer`` (``PYTHONPATH``), alternating with this one, so both see the same
load; every measurement is a fresh benchmark subprocess.

Usage::

    python benchmarks/bench_worker_memory.py [--pair cat0 cat1] [--method refined] [--rounds 2]
        [--code /tmp/old-checkout]
    python benchmarks/bench_worker_memory.py --demo          # the bundled demo pair
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
import multiprocessing
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _meshes import tosca_path
from _proctree import TreeMonitor

REPO = Path(__file__).resolve().parents[1]


def measure(path_a: str, path_b: str, method: str) -> dict:
    """Run one Match job in a worker process started like the app's; its tree's peak and CPU."""
    from sirf_viewer.engine.api import viewer
    from sirf_viewer.gui import compute_jobs

    a, b = viewer.load_shape(path_a), viewer.load_shape(path_b)
    settings = viewer.MatchSettings(method=method)
    payload_a, payload_b = compute_jobs.match_payloads(a, b, settings)
    job = functools.partial(compute_jobs.match_job, payload_a, payload_b, settings, None, None, None, None, False)
    methods = multiprocessing.get_all_start_methods()
    context = multiprocessing.get_context("forkserver" if "forkserver" in methods else "spawn")
    receiver, sender = context.Pipe(duplex=False)
    event = context.Event()
    process = context.Process(target=compute_jobs.child_main, args=(sender, event, os.getpid(), job, True))
    wall = time.perf_counter()
    process.start()
    sender.close()
    with TreeMonitor(process.pid, interval=0.05, pss=True) as monitor:
        while True:
            message = receiver.recv()
            if message[0] != "progress":
                break
        cpu = monitor.cpu()
        peak, peak_pss = monitor.take_peak(), monitor.peak_pss_mb
    wall = time.perf_counter() - wall
    process.join(30)
    if message[0] != "done":
        raise RuntimeError(f"the worker answered {message[:2]!r}")
    result = message[1].result
    return {
        "wall": wall,
        "cpu": cpu,
        "peak_mb": peak,
        "peak_pss_mb": peak_pss,
        "matches": int(result.target_vertices.size),
        "map_hash": hashlib.sha256(result.target_vertices.tobytes()).hexdigest(),
    }


def _load() -> str:
    return "load %.2f %.2f %.2f" % os.getloadavg()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pair", nargs=2, default=("cat0", "cat1"), help="TOSCA 5k names or .off paths")
    parser.add_argument("--demo", action="store_true", help="the bundled demo pair instead")
    parser.add_argument("--method", default="refined")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--code", action="append", default=[], help="another checkout to alternate with")
    parser.add_argument("--_child", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args._child:
        print("JSON " + json.dumps(measure(*args._child)))
        return 0
    if args.demo:
        from sirf_viewer.engine.api import viewer

        paths = viewer.demo_files()[:2]
    else:
        paths = tuple(p if p.endswith(".off") else str(tosca_path(p)) for p in args.pair)
    print(f"Match worker process, {Path(paths[0]).name} -> {Path(paths[1]).name}, --method {args.method}")
    print("| code | round | wall s | CPU s (tree) | peak MB (RSS sum) | peak MB (PSS sum) | load |")
    print("|---|---|---|---|---|---|---|")
    maps = set()
    for k in range(args.rounds):
        for code in [str(REPO)] + args.code:
            env = dict(os.environ, PYTHONPATH=code)
            command = [sys.executable, str(Path(__file__).resolve()), "--_child", paths[0], paths[1], args.method]
            load = _load()
            run = subprocess.run(command, env=env, capture_output=True, text=True)
            if run.returncode != 0:
                print(run.stderr[-3000:], file=sys.stderr)
                return 1
            res = json.loads(run.stdout.split("JSON ", 1)[1])
            maps.add(res["map_hash"])
            print(
                f"| {code} | {k + 1} | {res['wall']:.2f} | {res['cpu']:.2f} | {res['peak_mb']:.0f} | "
                f"{res['peak_pss_mb']:.0f} | {load} |",
                flush=True,
            )
    print(f"maps {'identical' if len(maps) == 1 else 'DIFFER'} across runs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
