"""``sirf eval``: correspondence accuracy on a TOSCA-layout data set (paper Fig. 6).

For every pair, descriptor (SI-RF, SI-HKS) and method (raw, spectral, refined): the
fraction of source points whose geodesic error is at most t of the target's geodesic
diameter, t = 0, 0.01, ..., 0.25; directly and with left/right mirror matches forgiven.

Outputs in REPORT_DIR: ``pairs.csv`` (one row per pair x descriptor x method),
``curves.csv`` (accuracy per threshold, per pair and overall), ``summary.json`` and
``accuracy.png`` (Fig. 6 style).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import warnings
from typing import TYPE_CHECKING, Optional, Sequence

from . import CliError
from . import _validate as v
from ._io import atomic_folder, atomic_path, check_output_folder

THRESHOLD_SUMMARY = 0.15

if TYPE_CHECKING:  # the engine is imported when a command runs, not to parse its arguments
    from sirf_viewer.engine.data.datasets import TOSCADataset


def add_parser(sub) -> argparse.ArgumentParser:
    parser = sub.add_parser(
        "eval",
        help="correspondence accuracy on a TOSCA-layout data set (Fig. 6)",
        description="Match every pair of a TOSCA-layout data set (vtx_5k/*.off, vtx_5k/corres/*.vts, "
        "test_pairs.txt) and report the fraction of matches within t of the target's "
        "geodesic diameter (t = 0..0.25) as CSV, JSON and a PNG plot.",
    )
    add_common_arguments(parser)
    parser.add_argument("-o", "--output", required=True, metavar="REPORT_DIR", help="output folder")
    parser.add_argument("--descriptors", default="sirf,sihks", help="comma list of sirf,sihks (default both)")
    parser.add_argument(
        "--methods", default="raw,spectral,refined", help="comma list of raw,spectral,refined (default all)"
    )
    parser.add_argument(
        "--side-functions",
        type=v.non_negative_int,
        default=None,
        metavar="K",
        help="side functions for raw SI-RF (default 6; 0: the plain nearest neighbour)",
    )
    parser.add_argument(
        "--jobs",
        type=v.int_range(1, 256),
        default=1,
        metavar="N",
        help="worker processes, each matching runs of consecutive pairs with its own "
        "shape cache (default 1; the results do not depend on it)",
    )
    parser.add_argument(
        "--cache-shapes",
        type=v.int_range(2),
        default=None,
        metavar="N",
        help="analysed shapes kept in memory between pairs (default 24, the engine's "
        "SHAPES_KEPT; "
        "about 60 MB each at 5k vertices; every shape of TOSCA's test pairs is "
        "then analysed and coded once)",
    )
    return parser


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments shared with ``sirf sweep``."""
    parser.add_argument("dataset", metavar="DATASET_DIR", help="folder with vtx_5k/ (TOSCA layout)")
    parser.add_argument(
        "--pairs", default=None, metavar="PAIRS.txt", help="pairs file (default DATASET_DIR/test_pairs.txt)"
    )
    parser.add_argument("--every", type=v.positive_int, default=1, metavar="N", help="use every N-th pair (default 1)")
    parser.add_argument(
        "--offset",
        type=v.non_negative_int,
        default=0,
        metavar="N",
        help="start at the N-th pair, 0-based (default 0; with --every 24 --offset 12: other pairs)",
    )
    parser.add_argument("--limit", type=v.positive_int, default=None, metavar="N", help="use at most N pairs")
    parser.add_argument("--samples", type=v.int_range(3), default=1000, help="FPS points per shape (default 1000)")
    parser.add_argument(
        "--dictionary",
        default=None,
        metavar="DICT.npz",
        help="SISC dictionary for SI-RF (default: the shipped default_dictionary.npz)",
    )
    parser.add_argument("--seed", type=v.seed, default=0, help="seed (default 0)")


def select_pairs(
    dataset: "TOSCADataset", pairs_file: Optional[str], every: int, limit: Optional[int], offset: int = 0
) -> list[tuple[str, str]]:
    if every < 1:
        raise CliError(f"--every must be at least 1 (got {every})")
    if offset < 0:
        raise CliError(f"--offset must not be negative (got {offset})")
    if limit is not None and limit < 1:
        raise CliError(f"--limit must be at least 1 (got {limit})")
    all_pairs = dataset.pairs(pairs_file)
    pairs = all_pairs[offset::every]
    if not pairs:
        raise CliError(
            f"--offset {offset}: the pairs file has {len(all_pairs)} pair(s), numbered 0..{len(all_pairs) - 1}"
        )
    if limit is not None:
        pairs = pairs[:limit]
    names = set(dataset.names())
    for a, b in pairs:
        for name in (a, b):
            if name not in names:
                raise CliError(f"{dataset.mesh_dir}: the pairs file names shape {name!r}, which has no mesh")
    return pairs


def check_pair_meshes(dataset: "TOSCADataset", pairs: Sequence[tuple[str, str]]) -> None:
    """Load every mesh of ``pairs`` once (and drop it): a bad mesh is refused before any pair is
    computed, with the loader's one line naming the file."""
    from sirf_viewer.engine.geometry.mesh import check_analysable, load_mesh

    for name in sorted({n for pair in pairs for n in pair}):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # repairs are reported when the shape is used
            check_analysable(load_mesh(dataset.mesh_path(name)))


def parse_list(text: str, allowed: Sequence[str], option: str) -> list[str]:
    items = [t.strip().lower() for t in text.split(",") if t.strip()]
    bad = [t for t in items if t not in allowed]
    if bad or not items:
        raise CliError(f"{option}: {', '.join(bad) or '(empty)'} not among {', '.join(allowed)}")
    return items


def side_arguments(n_functions: Optional[int]) -> dict:
    """``MatchOptions`` keyword arguments for ``--side-functions`` (empty: the default)."""
    from sirf_viewer.engine.matching.symmetry import SideParams

    if n_functions is None:
        return {}
    if n_functions < 0:
        raise CliError(f"--side-functions must not be negative (got {n_functions})")
    return {"sides": SideParams(n_functions=int(n_functions))}


def write_reports(folder: str, records: Sequence[dict], summary: dict, meta: dict) -> None:
    """pairs.csv, curves.csv, summary.json and accuracy.png in ``folder`` (each written atomically)."""
    from sirf_viewer.engine.matching.evaluation import DEFAULT_THRESHOLDS

    os.makedirs(folder, exist_ok=True)
    with atomic_path(os.path.join(folder, "pairs.csv")) as tmp:
        with open(tmp, "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(
                [
                    "source",
                    "target",
                    "descriptor",
                    "method",
                    "n_points",
                    "within_0.15",
                    "mean_error",
                    "within_0.15_mirror_forgiven",
                    "mean_error_mirror_forgiven",
                    "seconds",
                ]
            )
            for r in records:
                writer.writerow(
                    [
                        r["source"],
                        r["target"],
                        r["descriptor"],
                        r["method"],
                        r["n"],
                        f"{r['within']:.6f}",
                        f"{r['mean_error']:.6f}",
                        f"{r['within_mirror']:.6f}",
                        f"{r['mean_error_mirror']:.6f}",
                        f"{r['seconds']:.3f}",
                    ]
                )
    with atomic_path(os.path.join(folder, "curves.csv")) as tmp:
        with open(tmp, "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(
                ["source", "target", "descriptor", "method", "mirror_forgiven"]
                + [f"{t:.2f}" for t in DEFAULT_THRESHOLDS]
            )
            for r in records:
                for mirror, key in ((0, "curve"), (1, "curve_mirror")):
                    writer.writerow(
                        [r["source"], r["target"], r["descriptor"], r["method"], mirror] + [f"{v:.6f}" for v in r[key]]
                    )
            for descriptor, methods in summary.items():
                for method, s in methods.items():
                    for mirror, key in ((0, "curve"), (1, "curve_mirror_forgiven")):
                        writer.writerow(["ALL", "ALL", descriptor, method, mirror] + [f"{v:.6f}" for v in s[key]])
    with atomic_path(os.path.join(folder, "summary.json")) as tmp:
        with open(tmp, "w") as handle:
            json.dump({"meta": meta, "thresholds": DEFAULT_THRESHOLDS.tolist(), "results": summary}, handle, indent=2)
    with atomic_path(os.path.join(folder, "accuracy.png")) as tmp:
        plot_curves(summary, tmp)


LABELS = {"sirf": "SI-RF", "sihks": "SI-HKS"}
STYLES = {"raw": "--", "spectral": "-", "refined": ":"}
COLOURS = {"sirf": "tab:red", "sihks": "tab:blue"}


def plot_curves(summary: dict, path: str, mirror: bool = False) -> None:
    """Fig. 6 style: ratio of correct matches vs geodesic error, one line per descriptor x method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sirf_viewer.engine.matching.evaluation import DEFAULT_THRESHOLDS

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2), sharey=True)
    for ax, key, title in ((axes[0], "curve", "direct"), (axes[1], "curve_mirror_forgiven", "mirror forgiven")):
        for descriptor, methods in summary.items():
            for method, s in methods.items():
                ax.plot(
                    DEFAULT_THRESHOLDS,
                    s[key],
                    STYLES.get(method, "-"),
                    color=COLOURS.get(descriptor),
                    label=f"{LABELS.get(descriptor, descriptor)} {method} ({s['within_0.15' if key == 'curve' else 'within_0.15_mirror_forgiven']:.2f})",
                )
        ax.axvline(THRESHOLD_SUMMARY, color="0.7", lw=0.8)
        ax.set_xlabel("geodesic error / geodesic diameter")
        ax.set_title(title)
        ax.set_xlim(0, DEFAULT_THRESHOLDS[-1])
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
    axes[0].set_ylabel("ratio of correct matches")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def load_optional_dictionary(path: Optional[str], descriptors: Sequence[str]):
    if "sirf" not in descriptors:
        return None
    from .match import resolve_dictionary

    return resolve_dictionary(path, "sirf")


def orientation_marks(record: dict) -> str:
    """`` [mirror image kept]`` / `` [unoriented: seed kept]`` when the orientation decision
    (``record["quality"]["orientation"]``) switched the refined map, `` [smoothed]`` when the
    Dirichlet smoothing's map was kept (``record["quality"]["smoothing"]``) and `` [N parts
    flipped]`` when mirrored parts were flipped back (``record["quality"]["mirrored_parts"]``),
    else ``""``."""
    quality = record.get("quality", {})
    orientation = quality.get("orientation", {})
    marks = [
        text
        for key, text in (("mirrored", "mirror image kept"), ("unoriented", "unoriented: seed kept"))
        if orientation.get(key)
    ]
    if quality.get("smoothing", {}).get("kept"):
        marks.append("smoothed")
    flipped = sum(r["flipped"] is not None for r in quality.get("mirrored_parts", {}).get("rounds", []))
    if flipped:
        marks.append(f"{flipped} part{'s' if flipped > 1 else ''} flipped")
    return "".join(f" [{text}]" for text in marks)


def print_pair(k: int, n: int, a: str, b: str, records: list) -> None:
    """One progress line per pair on stderr: within 0.15 / mean error, mirror forgiven in brackets
    (enough to summarise a run that is stopped before its report is written)."""
    line = "; ".join(
        f"{r['descriptor']}/{r['method']} {r['within']:.3f} / {r['mean_error']:.4f} "
        f"({r['within_mirror']:.3f} / {r['mean_error_mirror']:.4f})" + orientation_marks(r)
        for r in records
    )
    print(f"[{k}/{n}] {a}-{b}: {line}", file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    from sirf_viewer.engine.api.shape import ShapeAnalysis
    from sirf_viewer.engine.data.datasets import TOSCADataset
    from sirf_viewer.engine.matching.dataset_eval import SHAPES_KEPT, evaluate_pairs, summarise
    from sirf_viewer.engine.matching.pipeline import MatchOptions

    check_output_folder(args.output, [args.dataset, args.pairs, args.dictionary])
    from . import _memory as memory

    memory.require(2 * memory.codes_bytes(args.samples, 8, 80, 80), f"--samples {args.samples}")
    descriptors = parse_list(args.descriptors, ("sirf", "sihks"), "--descriptors")
    methods = parse_list(args.methods, ("raw", "spectral", "refined"), "--methods")
    try:
        dataset = TOSCADataset.open(args.dataset)
        pairs = select_pairs(dataset, args.pairs, args.every, args.limit, args.offset)
    except ValueError as exc:
        raise CliError(str(exc)) from exc
    dictionary = load_optional_dictionary(args.dictionary, descriptors)
    check_pair_meshes(dataset, pairs)
    options = MatchOptions(n_samples=args.samples, seed=args.seed, **side_arguments(args.side_functions))
    runs = [(d, m) for d in descriptors for m in methods]
    cache_shapes = SHAPES_KEPT if args.cache_shapes is None else args.cache_shapes
    if cache_shapes < 2:
        raise CliError(f"--cache-shapes must be at least 2, got {cache_shapes}")
    if args.jobs < 1:
        raise CliError(f"--jobs must be at least 1, got {args.jobs}")
    try:
        records = evaluate_pairs(
            args.dataset,
            pairs,
            runs,
            options,
            ShapeAnalysis.from_file,
            dictionary=dictionary,
            jobs=args.jobs,
            cache_shapes=cache_shapes,
            on_pair=print_pair,
        )
    except ValueError as exc:
        raise CliError(str(exc)) from exc
    summary = summarise(records)
    meta = {
        "dataset": os.path.abspath(args.dataset),
        "pairs": [list(p) for p in pairs],
        "samples": args.samples,
        "side_functions": args.side_functions,
        "seed": args.seed,
        "dictionary": args.dictionary,
        "threshold": THRESHOLD_SUMMARY,
        "errors": "geodesic error / target geodesic diameter",
    }
    with atomic_folder(args.output) as staging:
        write_reports(staging, records, summary, meta)
    for descriptor, methods_summary in summary.items():
        for method, s in methods_summary.items():
            print(
                f"{LABELS.get(descriptor, descriptor)} {method}: within 0.15 {s['within_0.15']:.3f}, "
                f"mean error {s['mean_error']:.4f} (mirror forgiven {s['within_0.15_mirror_forgiven']:.3f}, "
                f"{s['mean_error_mirror_forgiven']:.4f}); {s['mean_seconds_per_pair']:.1f} s/pair"
            )
    print(f"-> {args.output}")
    return 0
