"""Correspondence across classes: TOSCA non-isometric gorilla -> human pairs and cat / lion (issue 14).

For every pair: SI-RF raw, spectral (the seed of the refinement) and refined, each scored at the
ground-truth points only (900 template points per shape on the TOSCA non-isometric set; every
lion vertex on cat / lion), as the fraction within 0.15 of the target's geodesic diameter and
the mean error, directly and with left/right mirror matches forgiven; then the refined minus
seed difference (a pair counts as "damaged" when the refined map is more than 0.02 below its
seed), the time of the refinement stage and of the whole refined pair, with CPU seconds and load.

The same script scores a TOSCA isometric subset (``--dataset .../tosca_isometric_5k --every 12
--no-cat-lion``), for the no-regression check of the default pipeline.

Usage::

    nice -n 10 python benchmarks/bench_nonisometric.py --json benchmarks/results/noniso_baseline.json
    nice -n 10 python benchmarks/bench_nonisometric.py --dataset ../shared/data/tosca_isometric_5k \\
        --every 12 --no-cat-lion --json benchmarks/results/tosca_every12.json

Numbers depend on machine load: report them with the load.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
DEV = DATA / "tosca_nonisometric_dev"
CAT_LION = DATA / "cat_lion"
METHODS = ("raw", "spectral", "refined")
DAMAGE = 0.02  # refined below its seed by more than this: the refinement damaged the map


def dataset_pairs(args: argparse.Namespace, dictionary) -> list[dict]:
    """One row per pair of the TOSCA-layout data set: scores per method, times."""
    from sirf_viewer.cli.eval import select_pairs
    from sirf_viewer.engine.api.shape import ShapeAnalysis
    from sirf_viewer.engine.data.datasets import TOSCADataset
    from sirf_viewer.engine.matching.dataset_eval import ShapeCache, evaluate_pair
    from sirf_viewer.engine.matching.pipeline import MatchOptions

    ds = TOSCADataset.open(args.dataset)
    pairs = select_pairs(ds, None, args.every, args.limit, args.offset)
    cache = ShapeCache(ds, ShapeAnalysis.from_file, 0, size=24)
    rows = []
    for k, (a, b) in enumerate(pairs):
        cpu = time.process_time()
        records = evaluate_pair(
            ds,
            cache,
            a,
            b,
            [("sirf", m) for m in args.methods],
            MatchOptions(n_samples=args.samples),
            dictionary,
            keep_result=bool(args.dump),
        )
        if args.dump:
            dump(Path(args.dump) / f"{a}__{b}.npz", records)
        rows.append(pair_row(a, b, records, time.process_time() - cpu))
        print_row(k + 1, len(pairs), rows[-1])
    return rows


def dump(path: Path, records: list[dict]) -> None:
    """The matches of one pair (for offline experiments with the refinement)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    by = {r["method"]: r.pop("result") for r in records}
    np.savez(
        path,
        raw_target=by["raw"].sparse_target if "raw" in by else np.zeros(0, np.int64),
        sparse_source=by["refined"].sparse_source,
        sparse_target=by["refined"].sparse_target,
        confidence=by["refined"].confidence,
        dense_source=by["refined"].source_vertices,
        dense_target=by["refined"].target_vertices,
    )


def cat_lion_row(args: argparse.Namespace, dictionary) -> dict:
    """lion -> cat with pyFM's approximate dense ground truth (no mirrored truth: direct only)."""
    from sirf_viewer.engine.api.shape import ShapeAnalysis
    from sirf_viewer.engine.data.datasets import load_vertex_map, vts_pairs_to_clean
    from sirf_viewer.engine.matching.evaluation import DistanceFields, score_matches
    from sirf_viewer.engine.matching.pipeline import MatchOptions, match_shapes

    lion = ShapeAnalysis.from_file(CAT_LION / "lion-00.off")
    cat = ShapeAnalysis.from_file(CAT_LION / "cat-00.off")
    truth = load_vertex_map(CAT_LION / "lion2cat")
    gt = vts_pairs_to_clean(np.arange(truth.size), truth, lion.mesh, cat.mesh, str(CAT_LION / "lion2cat"))
    fields = DistanceFields(cat.solver)
    records = []
    cpu = time.process_time()
    for method in METHODS:
        clock = time.perf_counter()
        result = match_shapes(lion, cat, MatchOptions(method=method, n_samples=args.samples), dictionary=dictionary)
        seconds = time.perf_counter() - clock
        score = score_matches(
            fields,
            cat.diameter,
            result.source_vertices,
            result.target_vertices,
            gt,
            None,
            lion.mesh.vertices,
            source_graph=lion.solver.edge_graph,
        )
        records.append(
            {
                "method": method,
                "within": score["within"],
                "mean_error": score["mean_error"],
                "within_mirror": float("nan"),
                "mean_error_mirror": float("nan"),
                "seconds": seconds,
                "timings": result.timings,
                "result": result,
            }
        )
        if getattr(result, "quality", None) is not None:
            records[-1]["quality"] = result.quality
    if args.dump:
        dump(Path(args.dump) / "lion-00__cat-00.npz", records)
    return pair_row("lion-00", "cat-00", records, time.process_time() - cpu)


def pair_row(a: str, b: str, records: list[dict], cpu: float) -> dict:
    row: dict = {"source": a, "target": b, "cpu_seconds": cpu}
    for r in records:
        m = r["method"]
        row[m] = {
            "within": r["within"],
            "mean_error": r["mean_error"],
            "within_mirror": r["within_mirror"],
            "mean_error_mirror": r["mean_error_mirror"],
            "seconds": r["seconds"],
            "timings": {k: round(float(v), 3) for k, v in r["timings"].items()},
        }
        quality = r.get("quality")
        if quality:
            row[m]["quality"] = quality
    row["refined_minus_seed"] = row["refined"]["within"] - row["spectral"]["within"]
    row["damaged"] = bool(row["refined_minus_seed"] < -DAMAGE)
    return row


def print_row(k: int, n: int, row: dict) -> None:
    parts = [
        f"{m} {row[m]['within']:.3f}/{row[m]['mean_error']:.3f} (mf {row[m]['within_mirror']:.3f})"
        for m in METHODS
        if m in row
    ]
    refine = row["refined"]["timings"].get("refining", float("nan"))
    print(
        f"[{k}/{n}] {row['source']}-{row['target']}: "
        + "; ".join(parts)
        + f"; refined-seed {row['refined_minus_seed']:+.3f}; refining {refine:.1f} s, "
        f"refined pair {row['refined']['seconds']:.1f} s; cpu {row['cpu_seconds']:.0f} s",
        flush=True,
    )


def shape_class(name: str) -> str:
    """ "8_man_01" -> "man", "cat10" -> "cat"."""
    return re.sub(r"^\d+_|_?\d+$", "", name)


def summary(rows: list[dict]) -> dict:
    out: dict = {"n_pairs": len(rows)}
    for m in [m for m in METHODS if m in rows[0]]:
        out[m] = {
            key: float(np.nanmean([r[m][key] for r in rows]))
            for key in ("within", "mean_error", "within_mirror", "mean_error_mirror", "seconds")
        }
    out["damaged_pairs"] = int(sum(r["damaged"] for r in rows))
    out["refined_minus_seed_min"] = float(min(r["refined_minus_seed"] for r in rows))
    out["refining_seconds_mean"] = float(np.mean([r["refined"]["timings"].get("refining", np.nan) for r in rows]))
    return out


def print_summary(title: str, s: dict) -> None:
    print(f"\n{title}: {s['n_pairs']} pairs")
    print(f"{'method':9s} {'<=0.15':>7s} {'mean err':>9s} {'<=0.15 mf':>10s} {'mean mf':>8s} {'s/call':>7s}")
    for m in [m for m in METHODS if m in s]:
        v = s[m]
        print(
            f"{m:9s} {v['within']:7.3f} {v['mean_error']:9.4f} {v['within_mirror']:10.3f} "
            f"{v['mean_error_mirror']:8.4f} {v['seconds']:7.1f}"
        )
    print(
        f"refined worse than its seed by > {DAMAGE}: {s['damaged_pairs']} of {s['n_pairs']} pairs "
        f"(worst difference {s['refined_minus_seed_min']:+.3f}); refining stage {s['refining_seconds_mean']:.1f} s"
    )


def main() -> int:
    from sirf_viewer.cli.match import resolve_dictionary
    from sirf_viewer.engine.parallel import pool

    pool.use_processes_by_default()  # rings in worker processes, as the sirf command
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default=str(DEV))
    parser.add_argument("--every", type=int, default=1)
    parser.add_argument("--offset", type=int, default=0)
    parser.add_argument("--limit", type=int, default=None)
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--dictionary", default=None)
    parser.add_argument(
        "--methods",
        default=",".join(METHODS),
        help="comma list of raw,spectral,refined (default all; refined minus seed needs spectral)",
    )
    parser.add_argument("--no-cat-lion", action="store_true", help="skip the cat / lion pair")
    parser.add_argument("--no-dataset", action="store_true", help="only the cat / lion pair")
    parser.add_argument("--json", default=None, help="also write per-pair rows and the summary here")
    parser.add_argument("--dump", default=None, metavar="DIR", help="save each pair's matches here (npz)")
    args = parser.parse_args()
    args.methods = [m for m in METHODS if m in args.methods.split(",")]
    if not {"spectral", "refined"} <= set(args.methods):
        parser.error("--methods must include spectral and refined (the refined map is compared with its seed)")
    dictionary = resolve_dictionary(args.dictionary, "sirf")
    load = os.getloadavg()
    out: dict = {"dataset": args.dataset, "every": args.every, "load_at_start": load}
    if not args.no_dataset:
        if not (Path(args.dataset) / "vtx_5k").is_dir():
            print(f"no data at {args.dataset}", file=sys.stderr)
            return 1
        rows = dataset_pairs(args, dictionary)
        out["pairs"], out["summary"] = rows, summary(rows)
        print_summary(f"{Path(args.dataset).name} (every {args.every})", out["summary"])
        print("per class:")
        for cls in sorted({shape_class(r["target"]) for r in rows}):
            sub = [r for r in rows if shape_class(r["target"]) == cls]
            s = summary(sub)
            print(
                f"  {cls:10s} {len(sub):3d} pairs: "
                + ", ".join(f"{m} {s[m]['within']:.3f} / {s[m]['mean_error']:.4f}" for m in METHODS if m in s)
            )
    if not args.no_cat_lion and (CAT_LION / "lion2cat").is_file():
        row = cat_lion_row(args, dictionary)
        print_row(1, 1, row)
        out["cat_lion"] = row
    out["load_at_end"] = os.getloadavg()
    print(f"load average at start {load[0]:.1f}, at end {out['load_at_end'][0]:.1f}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
