"""Benchmark of ``sirf batch`` (Dask LocalCluster) and ``sirf retrieve`` on TOSCA 5k.

Prints, for each worker count, the wall time of the whole run, the per-shape wall
and CPU time (measured inside the workers), the peak resident memory of each
worker process, and the speed-up of N workers over 1. Then (``--retrieve``) runs
``sirf retrieve`` on the cache of the largest run and prints its table.

The machine may be shared: wall times include contention; CPU times do not.

Examples
--------
    python benchmarks/bench_batch.py --subset 8 --workers 1 2          # 1 vs 2 workers on 8 shapes
    python benchmarks/bench_batch.py --workers 2 --retrieve            # the whole folder, then retrieval
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path


REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = REPO.parent / "shared" / "data" / "tosca_isometric_5k" / "vtx_5k"
DEFAULT_DICTIONARY = REPO / "assets" / "default_dictionary.npz"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="folder of meshes")
    parser.add_argument("--subset", type=int, default=0, help="use N shapes spread over the classes (0: all)")
    parser.add_argument("--points", type=int, default=1500)
    parser.add_argument("--dictionary", type=Path, default=DEFAULT_DICTIONARY)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--memory-limit", default="4GB")
    parser.add_argument("--cache-root", type=Path, default=None,
                        help="where the caches go (default: a temporary folder, removed at the end)")
    parser.add_argument("--keep", action="store_true", help="keep the caches")
    parser.add_argument("--retrieve", action="store_true", help="run sirf retrieve on the last cache")
    args = parser.parse_args(argv)

    from sirf_viewer.engine import batch
    from sirf_viewer.engine.retrieval import class_labels_from_names

    files = batch.find_meshes(args.data)
    if args.subset:
        files = spread_subset(files, class_labels_from_names([f.name for f in files]), args.subset)
    dictionary = args.dictionary if args.dictionary and args.dictionary.is_file() else None
    if dictionary is None:
        print(f"no dictionary at {args.dictionary}: SI-RF is skipped", file=sys.stderr)
    params = batch.make_params(args.points, 0, dictionary)
    root = args.cache_root or Path(tempfile.mkdtemp(prefix="bench-batch-"))
    print(f"{len(files)} shapes from {args.data}, {args.points} points, dictionary {dictionary}")
    walls = {}
    last_cache = None
    for n_workers in args.workers:
        cache = root / f"cache-{n_workers}w"
        if cache.exists():
            shutil.rmtree(cache)  # a fresh cache: every shape is computed
        summary = batch.run_batch(args.data, cache, params, batch.describe_for_retrieval,
                                  n_workers=n_workers, memory_limit=args.memory_limit, files=files)
        walls[n_workers] = summary.wall_seconds
        describe(n_workers, summary, cache)
        last_cache = cache
    if 1 in walls:
        for n_workers, wall in walls.items():
            if n_workers != 1:
                print(f"speed-up of {n_workers} workers over 1: {walls[1] / wall:.2f}x (wall time)")
    if args.retrieve and last_cache is not None:
        from sirf_viewer.cli import main as sirf

        start = time.perf_counter()
        sirf(["retrieve", str(last_cache), "-o", str(root / "report")])
        print(f"sirf retrieve: {time.perf_counter() - start:.1f} s wall; report in {root / 'report'}")
    if args.cache_root is None and not args.keep:
        shutil.rmtree(root, ignore_errors=True)
    return 0


def describe(n_workers: int, summary, cache_dir) -> None:
    """The CLI's summary (per-shape time, peak memory per worker) plus throughput."""
    from sirf_viewer.cli.batch import print_summary

    print(f"\n== {n_workers} worker(s)")
    print_summary(summary, cache_dir)
    n_done = sum(r.status == "done" for r in summary.results)
    print(f"throughput {n_done / summary.wall_seconds * 60:.1f} shapes/min")
    for r in summary.failed:
        print(f"  FAILED {r.file}: {r.error}")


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
