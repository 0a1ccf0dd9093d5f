"""``sirf batch``: retrieval descriptors of every mesh of a folder, on Dask, cached and resumable."""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from . import CliError
from . import _validate as v

from sirf_viewer.engine.data.package_files import DEFAULT_DICTIONARY, asset_path, default_dictionary_path


def add_parser(sub) -> argparse.ArgumentParser:
    parser = sub.add_parser(
        "batch",
        help="descriptors of every mesh of a folder (Dask, cached)",
        description="For every mesh under DATASET_DIR (recursively; OFF, OBJ, PLY, STL): FPS points, "
        "the 8 low-level descriptors, SI-HKS, geodesic distances between the points and, with a "
        "dictionary, the sparse codes pooled per point and SI-RF. One .npz per mesh in CACHE_DIR, "
        "named by the mesh's content hash and the parameters; meshes already cached are skipped. "
        "Failures are listed in CACHE_DIR/failures.csv and make the exit status 1.",
    )
    parser.add_argument("dataset", metavar="DATASET_DIR", help="folder of mesh files")
    parser.add_argument("-o", "--output", metavar="CACHE_DIR", required=True, help="cache folder")
    parser.add_argument("--points", type=v.int_range(2), default=1500, help="FPS points per mesh (default 1500)")
    parser.add_argument("--seed", type=v.seed, default=0, help="seed of every random choice (default 0)")
    parser.add_argument(
        "--dictionary",
        metavar="D",
        default=None,
        help=f"SISC dictionary file (default: the shipped {DEFAULT_DICTIONARY})",
    )
    parser.add_argument(
        "--code-iterations", type=v.positive_int, default=20, help="ADMM iterations of the sparse coding (default 20)"
    )
    parser.add_argument(
        "--distances",
        choices=("dijkstra", "heat", "fmm"),
        default="dijkstra",
        help="geodesic distances between the points: mesh-edge Dijkstra (default), heat method or fast marching",
    )
    parser.add_argument("--no-dictionary", action="store_true", help="skip SI-RF (only SI-HKS and geometry are cached)")
    parser.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        default=None,
        type=v.scheduler_address,
        help="address of a running Dask scheduler, tcp://HOST:PORT (default: a local cluster)",
    )
    parser.add_argument("--workers", type=v.int_range(1, 256), default=2, help="local worker processes (default 2)")
    parser.add_argument(
        "--memory-limit", default="4GB", type=v.memory_size, help="memory limit per local worker (default 4GB)"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def run(args: argparse.Namespace) -> int:
    from sirf_viewer.engine.api import describe
    from sirf_viewer.engine.retrieval import batch

    from sirf_viewer.engine.coding.dictionary_file import load_dictionary

    from ._io import check_output_folder
    from ._validate import check_reachable

    check_output_folder(args.output, [args.dataset, args.dictionary])
    _check_memory(args)
    dictionary = None
    if not args.no_dictionary:
        dictionary = args.dictionary or default_dictionary_path() or asset_path(DEFAULT_DICTIONARY)
        if not Path(dictionary).is_file():
            raise CliError(f"{dictionary}: no such dictionary file (give --dictionary, or --no-dictionary)")
        from ._memory import dictionary_limit

        load_dictionary(dictionary, max_bytes=dictionary_limit())  # refused here, not once per mesh
    if args.scheduler is not None:
        reason = check_reachable(args.scheduler, timeout=3.0)
        if reason is not None:
            raise CliError(f"--scheduler {args.scheduler}: cannot reach the Dask scheduler ({reason})")
    try:
        params = batch.make_params(
            args.points, args.seed, dictionary, args.code_iterations, distance_method=args.distances
        )
        files = batch.find_meshes(args.dataset)
    except batch.BatchError as exc:
        raise CliError(str(exc)) from exc
    if not files:
        raise CliError(f"{args.dataset}: no mesh files found")
    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=len(files), unit="shape", desc="sirf batch", file=sys.stderr, dynamic_ncols=True)

    def on_result(result, total):
        if bar is not None:
            bar.update(1)
            if result.status == "failed":
                bar.write(f"failed: {result.file}: {result.error}", file=sys.stderr)
        elif result.status == "failed":
            print(f"failed: {result.file}: {result.error}", file=sys.stderr)

    try:
        summary = batch.run_batch(
            args.dataset,
            args.output,
            params,
            describe.describe_for_retrieval,
            scheduler=args.scheduler,
            n_workers=args.workers,
            memory_limit=args.memory_limit,
            on_result=on_result,
            files=files,
        )
    except batch.BatchError as exc:
        raise CliError(str(exc)) from exc
    finally:
        if bar is not None:
            bar.close()
    print_summary(summary, args.output)
    return 1 if summary.failed else 0


def _check_memory(args: argparse.Namespace) -> None:
    """Refuse a --points whose per-shape arrays cannot fit in one worker.

    A shape's point-to-point distances are a (points, points) float64 matrix while computed,
    its SI-RF rows points x 5176 values and its codes a few more per point: the estimate is
    ``points**2 x 8 B + points x 80 kB``, against ``--memory-limit`` (a cap Dask enforces, not
    an allocation, so workers x limit may exceed the machine) or, for ``auto`` and an external
    scheduler, against this machine's budget.
    """
    from . import _memory as memory

    need = 8 * args.points**2 + 80_000 * args.points
    what = f"--points {args.points} (a {args.points} x {args.points} distance matrix per shape)"
    limit = memory.parse_size(args.memory_limit) if args.memory_limit != "auto" else None
    if args.scheduler is None and limit is not None:
        if need > limit:
            raise CliError(
                f"{what} needs about {memory.human(need)} per worker, more than "
                f"--memory-limit {args.memory_limit}; use fewer points or a larger limit"
            )
    else:
        memory.require(need, what)


def print_summary(summary, cache_dir) -> None:
    """Counts, per-shape time and peak memory per worker, on stdout."""
    done = [r for r in summary.results if r.status == "done"]
    print(
        f"{len(summary.results)} shapes in {summary.wall_seconds:.1f} s: done: {len(done)}, "
        f"cached: {summary.count('cached')}, failed: {len(summary.failed)} -> {cache_dir}"
    )
    if done:
        wall = np.array([r.seconds for r in done])
        cpu = np.array([r.cpu_seconds for r in done])
        print(
            f"per shape: wall {wall.mean():.1f} s mean, {np.median(wall):.1f} s median, {wall.max():.1f} s max; "
            f"cpu {cpu.mean():.1f} s mean"
        )
    peak = defaultdict(float)
    for r in summary.results:
        if r.worker:
            peak[r.worker] = max(peak[r.worker], r.peak_rss_mb)
    for worker, mb in sorted(peak.items()):
        print(f"worker {worker}: peak memory {mb:.0f} MiB")
    if summary.failed:
        print(f"{len(summary.failed)} failure(s) listed in {Path(cache_dir) / 'failures.csv'}")
