"""Benchmark of ``sirf batch`` (Dask LocalCluster) and ``sirf retrieve`` on TOSCA 5k.

Prints, for each worker count, the wall time of the whole run, the per-shape wall
and CPU time (measured inside the workers), the mean CPU time of each step of the
per-shape computation (from the cache files), the peak resident memory of each
worker process, and the speed-up of N workers over 1. Then runs ``sirf retrieve``
on the cache of the last run (largest worker count) and prints its Table 1-style
result and the total time batch + retrieve of that run (the issue's target: the 76
TOSCA shapes in under 15 minutes with 2 workers).

The machine may be shared: wall times include contention; CPU times less so (but
memory-bound steps such as the sparse coding also take more CPU time when another
process shares the caches).

Examples
--------
    python benchmarks/bench_batch.py                                   # all shapes, 1 then 2 workers
    python benchmarks/bench_batch.py --subset 8 --workers 1 2          # a quick check on 8 shapes
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = REPO.parent / "shared" / "data" / "tosca_isometric_5k" / "vtx_5k"
DEFAULT_DICTIONARY = REPO / "sirf_viewer" / "assets" / "default_dictionary.npz"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="folder of meshes")
    parser.add_argument("--subset", type=int, default=0, help="use N shapes spread over the classes (0: all)")
    parser.add_argument("--points", type=int, default=1500)
    parser.add_argument("--dictionary", type=Path, default=DEFAULT_DICTIONARY)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--memory-limit", default="4GB")
    parser.add_argument(
        "--cache-root",
        type=Path,
        default=None,
        help="where the caches go (default: a temporary folder, removed at the end)",
    )
    parser.add_argument("--keep", action="store_true", help="keep the caches")
    parser.add_argument("--no-retrieve", action="store_true", help="do not run sirf retrieve on the last cache")
    args = parser.parse_args(argv)

    from sirf_viewer.engine.api import describe
    from sirf_viewer.engine.retrieval import batch
    from sirf_viewer.engine.retrieval.ssbof import class_labels_from_names

    files = batch.find_meshes(args.data)
    if args.subset:
        files = spread_subset(files, class_labels_from_names([f.name for f in files]), args.subset)
    dictionary = args.dictionary if args.dictionary and args.dictionary.is_file() else None
    if dictionary is None:
        print(f"no dictionary at {args.dictionary}: SI-RF is skipped", file=sys.stderr)
    params = batch.make_params(args.points, 0, dictionary)
    root = args.cache_root or Path(tempfile.mkdtemp(prefix="bench-batch-"))
    print(
        f"{len(files)} shapes from {args.data}, {args.points} points, dictionary {dictionary}, "
        f"{params.code_iterations} code iterations, {params.distance_method} point distances"
    )
    walls = {}
    last_cache = None
    for n_workers in args.workers:
        cache = root / f"cache-{n_workers}w"
        if cache.exists():
            shutil.rmtree(cache)  # a fresh cache: every shape is computed
        summary = batch.run_batch(
            args.data,
            cache,
            params,
            describe.describe_for_retrieval,
            n_workers=n_workers,
            memory_limit=args.memory_limit,
            files=files,
        )
        walls[n_workers] = summary.wall_seconds
        describe(n_workers, summary, cache)
        last_cache = cache
    if 1 in walls:
        for n_workers, wall in walls.items():
            if n_workers != 1:
                print(f"speed-up of {n_workers} workers over 1: {walls[1] / wall:.2f}x (wall time)")
    if not args.no_retrieve and last_cache is not None:
        from sirf_viewer.cli import main as sirf

        start = time.perf_counter()
        sirf(["retrieve", str(last_cache), "-o", str(root / "report")])
        retrieve_wall = time.perf_counter() - start
        print(f"sirf retrieve: {retrieve_wall:.1f} s wall; report in {root / 'report'}")
        n_last = args.workers[-1]
        print(
            f"total batch ({n_last} worker(s)) + retrieve: {walls[n_last] + retrieve_wall:.1f} s "
            f"= {(walls[n_last] + retrieve_wall) / 60:.1f} min for {len(files)} shapes"
        )
    if args.cache_root is None and not args.keep:
        shutil.rmtree(root, ignore_errors=True)
    return 0


def describe(n_workers: int, summary, cache_dir) -> None:
    """The CLI's summary (per-shape time, peak memory per worker), per-step CPU and throughput."""
    from sirf_viewer.cli.batch import print_summary

    print(f"\n== {n_workers} worker(s)")
    print_summary(summary, cache_dir)
    n_done = sum(r.status == "done" for r in summary.results)
    print(f"throughput {n_done / summary.wall_seconds * 60:.1f} shapes/min")
    steps = step_cpu(summary, cache_dir)
    if steps:
        print("mean CPU per shape and step: " + ", ".join(f"{k} {v:.2f} s" for k, v in steps.items()))
    for r in summary.failed:
        print(f"  FAILED {r.file}: {r.error}")


def step_cpu(summary, cache_dir) -> dict:
    """Mean CPU seconds per step of the shapes computed in this run (``step_cpu_json`` of the cache)."""
    totals: dict = defaultdict(list)
    for r in summary.results:
        if r.status != "done":
            continue
        with np.load(Path(cache_dir) / r.cache, allow_pickle=False) as data:
            if "step_cpu_json" not in data.files:
                continue
            for step, seconds in json.loads(str(data["step_cpu_json"])).items():
                totals[step].append(seconds)
    return {step: float(np.mean(v)) for step, v in totals.items()}


def spread_subset(files: list[Path], labels: list[str], n: int) -> list[Path]:
    """n files taken round-robin over the classes (first files of each class first)."""
    by_class = defaultdict(list)
    for f, label in zip(files, labels):
        by_class[label].append(f)
    chosen, depth = [], 0
    while len(chosen) < min(n, len(files)):
        for label in sorted(by_class):
            if depth < len(by_class[label]) and len(chosen) < n:
                chosen.append(by_class[label][depth])
        depth += 1
    return sorted(chosen)


if __name__ == "__main__":
    sys.exit(main())
