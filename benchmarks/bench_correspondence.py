"""Correspondence accuracy and time on TOSCA test pairs (paper section 4.1, Fig. 6).

Prints, for each descriptor x method: the mean over pairs of the fraction within 0.15 of
the geodesic diameter, the mean error (direct and mirror-forgiven) and the time per pair
(wall clock of ``match_shapes``; per-mesh descriptors are cached across methods, so the
first method of a pair carries the descriptor cost). ``--scaling`` times the refined
method on a pair subdivided to ~20k / ~80k vertices.

Usage::

    python benchmarks/bench_correspondence.py --every 12 --descriptors sihks
    python benchmarks/bench_correspondence.py --every 48 --descriptors sirf --dictionary D.npz
    python benchmarks/bench_correspondence.py --scaling --levels 0,1,2 --descriptors sirf

Numbers depend on machine load: report them with the load.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
TOSCA = REPO.parent / "shared" / "data" / "tosca_isometric_5k"


def accuracy(args: argparse.Namespace) -> dict:
    from sirf_viewer.cli.eval import select_pairs
    from sirf_viewer.cli.match import resolve_dictionary
    from sirf_viewer.engine.api.shape import ShapeAnalysis
    from sirf_viewer.engine.data.datasets import TOSCADataset
    from sirf_viewer.engine.matching.dataset_eval import ShapeCache, evaluate_pair, summarise
    from sirf_viewer.engine.matching.pipeline import MatchOptions

    ds = TOSCADataset.open(args.dataset)
    pairs = select_pairs(ds, None, args.every, args.limit)
    descriptors = args.descriptors.split(",")
    methods = args.methods.split(",")
    dictionary = None
    if "sirf" in descriptors and args.dictionary:
        dictionary = resolve_dictionary(args.dictionary, "sirf")
    cache = ShapeCache(ds, ShapeAnalysis.from_file, 0)
    records = []
    for k, (a, b) in enumerate(pairs):
        cpu = time.process_time()
        recs = evaluate_pair(
            ds,
            cache,
            a,
            b,
            [(d, m) for d in descriptors for m in methods],
            MatchOptions(n_samples=args.samples),
            dictionary,
        )
        records.extend(recs)
        print(
            f"[{k + 1}/{len(pairs)}] {a}-{b} (cpu {time.process_time() - cpu:.0f} s): "
            + "; ".join(
                f"{r['descriptor']}/{r['method']} {r['within']:.3f}/{r['within_mirror']:.3f} "
                f"{r['mean_error']:.3f} {r['seconds']:.1f}s"
                for r in recs
            ),
            flush=True,
        )
    summary = summarise(records)
    print(f"\n{len(pairs)} pairs (every {args.every}th of test_pairs.txt), {args.samples} FPS points")
    print(
        f"{'descriptor':10s} {'method':9s} {'<=0.15':>7s} {'mean err':>9s} {'<=0.15 mf':>10s} "
        f"{'mean mf':>8s} {'s/pair':>7s}"
    )
    for d, methods_summary in summary.items():
        for m, s in methods_summary.items():
            print(
                f"{d:10s} {m:9s} {s['within_0.15']:7.3f} {s['mean_error']:9.4f} "
                f"{s['within_0.15_mirror_forgiven']:10.3f} {s['mean_error_mirror_forgiven']:8.4f} "
                f"{s['mean_seconds_per_pair']:7.1f}"
            )
    stage = {}
    for r in records:
        for key, value in r["timings"].items():
            stage.setdefault((r["descriptor"], r["method"], key), []).append(value)
    print("mean stage seconds:", {"/".join(k): round(float(np.mean(v)), 2) for k, v in stage.items()})
    return {
        d: {m: {k: v for k, v in s.items() if not k.startswith("curve")} for m, s in ms.items()}
        for d, ms in summary.items()
    }


def scaling(args: argparse.Namespace) -> dict:
    """Refined map on cat0 -> cat1 subdivided ``level`` times; time, memory and accuracy.

    Midpoint subdivision keeps the original vertices first (ids 0..4999), so the 5k ground
    truth still holds there: the dense map is scored at 1000 seeded original source
    vertices, each predicted target vertex replaced by the nearest original target vertex
    and measured with geodesics on the 5k target (same surface).
    """
    import resource

    from sirf_viewer.cli.match import resolve_dictionary
    from sirf_viewer.engine.api.shape import ShapeAnalysis
    from sirf_viewer.engine.data.datasets import TOSCADataset
    from sirf_viewer.engine.matching.evaluation import score_matches
    from sirf_viewer.engine.geometry.mesh import load_mesh, mesh_from_arrays
    from sirf_viewer.engine.matching.pipeline import MatchOptions, match_shapes
    from scipy.spatial import cKDTree

    descriptor = args.descriptors.split(",")[0]
    dictionary = resolve_dictionary(args.dictionary, descriptor)
    ds = TOSCADataset.open(args.dataset)
    base = [load_mesh(ds.mesh_path(name)) for name in ("cat0", "cat1")]
    gt = ds.ground_truth("cat0", "cat1", base[0], base[1])
    base_target = ShapeAnalysis(base[1])
    probe = np.sort(np.random.default_rng(0).choice(base[0].n_vertices, 1000, replace=False))
    tree = cKDTree(base[1].vertices)
    out = {}
    for level in [int(x) for x in args.levels.split(",")]:
        from _meshes import subdivide_arrays  # benchmarks/ is the script's folder

        shapes = []
        for mesh in base:
            V, F = mesh.vertices, mesh.faces
            for _ in range(level):
                V, F = subdivide_arrays(V, F)
            shapes.append(ShapeAnalysis(mesh_from_arrays(V, F, source=f"{Path(mesh.source).stem}x{4**level}")))
        clock, cpu = time.perf_counter(), time.process_time()
        result = match_shapes(
            shapes[0],
            shapes[1],
            MatchOptions(descriptor=descriptor, method="refined", n_samples=args.samples),
            dictionary=dictionary,
        )
        wall, cpu = time.perf_counter() - clock, time.process_time() - cpu
        dense = np.empty(shapes[0].mesh.n_vertices, dtype=np.int64)
        dense[result.source_vertices] = result.target_vertices
        predicted = tree.query(shapes[1].mesh.vertices[dense[probe]])[1]
        scored = score_matches(base_target.solver, base_target.diameter, probe, predicted, gt)
        n = shapes[0].mesh.n_vertices
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        out[n] = {
            "wall": wall,
            "cpu": cpu,
            "within_0.15": scored["within"],
            "mean_error": scored["mean_error"],
            "peak_rss_mb_so_far": peak,
            **{k: round(v, 2) for k, v in result.timings.items()},
        }
        print(
            f"{n:6d} vertices: refined {descriptor} {wall:.1f} s wall, {cpu:.1f} s cpu; within 0.15 "
            f"{scored['within']:.3f}, mean error {scored['mean_error']:.4f}; peak RSS so far {peak:.0f} MB; "
            f"stages {result.timings}",
            flush=True,
        )
    return out


def main() -> int:
    from sirf_viewer.engine.parallel import pool

    pool.use_processes_by_default()  # rings in worker processes, as the sirf command
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default=str(TOSCA))
    parser.add_argument("--every", type=int, default=12)
    parser.add_argument("--limit", type=int, default=None)
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument(
        "--descriptors", default="sihks,sirf", help="comma list; --scaling uses the first (e.g. --descriptors sirf)"
    )
    parser.add_argument("--methods", default="raw,spectral,refined")
    parser.add_argument("--dictionary", default=None)
    parser.add_argument("--scaling", action="store_true", help="time refined at 5k/20k/80k instead")
    parser.add_argument("--levels", default="0,1", help="subdivision levels for --scaling (0,1,2 = 5k,20k,80k)")
    parser.add_argument("--json", default=None, help="also write the numbers to this file")
    args = parser.parse_args()
    if not (Path(args.dataset) / "vtx_5k").is_dir():
        print(f"no data at {args.dataset}", file=sys.stderr)
        return 1
    numbers = scaling(args) if args.scaling else accuracy(args)
    if args.json:
        Path(args.json).write_text(json.dumps(numbers, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
