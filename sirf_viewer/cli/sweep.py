"""``sirf sweep``: the parameter studies of the paper (Fig. 3 and Fig. 4) on a subset of pairs.

* Fig. 3: accuracy (fraction within 0.15 of the diameter, mean over pairs) against the
  outer ring radius d_Nr = 1..15% of the geodesic diameter (Nb = 80).
* Fig. 4: the same against the number of bases Nb = 20..160 (radius 0.08).

For every setting a dictionary is learned from ring descriptors of training shapes (by
default the source shapes of the chosen pairs), then SI-RF is matched raw and spectral.
Outputs in OUT_DIR: ``fig3_radius.png``, ``fig4_bases.png``, ``sweep.csv``, ``sweep.json``.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
from typing import TYPE_CHECKING, Sequence

import numpy as np

from . import CliError
from . import _validate as v
from ._io import atomic_folder, atomic_path, check_output_folder
from .eval import add_common_arguments, check_pair_meshes, parse_list, select_pairs

if TYPE_CHECKING:  # the engine is imported when the command runs
    from sirf_viewer.engine.data.datasets import TOSCADataset
    from sirf_viewer.engine.matching.dataset_eval import ShapeCache
    from sirf_viewer.engine.rings.iso_rings import RingParams


def add_parser(sub) -> argparse.ArgumentParser:
    parser = sub.add_parser(
        "sweep",
        help="accuracy vs ring radius (Fig. 3) and vs number of bases (Fig. 4)",
        description="Learn a dictionary per setting and plot SI-RF correspondence accuracy (fraction within "
        "0.15 of the geodesic diameter) against the outer ring radius and the number of bases.",
    )
    add_common_arguments(parser)
    parser.set_defaults(every=24, limit=4, samples=500)
    parser.add_argument("-o", "--output", required=True, metavar="OUT_DIR", help="output folder")
    parser.add_argument(
        "--radii",
        type=v.comma_list(v.radius_fraction),
        default="0.01,0.03,0.05,0.08,0.10,0.12,0.15",
        help="outer ring radii, fractions of the diameter (Fig. 3)",
    )
    parser.add_argument(
        "--bases",
        type=v.comma_list(v.positive_int),
        default="20,40,60,80,100,120,140,160",
        help="numbers of bases Nb (Fig. 4)",
    )
    parser.add_argument("--methods", default="raw,spectral", help="comma list of raw,spectral,refined")
    parser.add_argument("--train-points", type=v.positive_int, default=200, help="training ring descriptors per shape")
    parser.add_argument("--learn-iterations", type=v.positive_int, default=15, help="dictionary learning iterations")
    parser.add_argument(
        "--skip", choices=("radius", "bases"), action="append", default=[], help="skip one of the two studies"
    )
    return parser


def training_descriptors(
    cache: "ShapeCache", names: Sequence[str], n_points: int, ring_params: "RingParams", seed: int
) -> np.ndarray:
    """(n, Nr, Ns, 8) ring descriptors at FPS points of the training shapes (failed rings dropped)."""
    parts = []
    for name in names:
        shape = cache.get(name)
        points = shape.feature_points(min(n_points, shape.mesh.n_vertices), seed=seed)
        rd = shape.ring_descriptors(points, ring_params)
        parts.append(rd[np.isfinite(rd).all(axis=(1, 2, 3))])
    data = np.concatenate(parts)
    if data.shape[0] == 0:
        raise CliError("no training ring descriptor could be computed")
    return data


def run_setting(
    dataset: "TOSCADataset",
    cache: "ShapeCache",
    pairs: Sequence[tuple[str, str]],
    train: Sequence[str],
    ring_params: "RingParams",
    n_bases: int,
    methods: Sequence[str],
    args: argparse.Namespace,
) -> dict:
    from sirf_viewer.engine.coding.sisc import learn_dictionary
    from sirf_viewer.engine.matching.dataset_eval import evaluate_pair
    from sirf_viewer.engine.matching.pipeline import MatchOptions

    data = training_descriptors(cache, train, args.train_points, ring_params, args.seed)
    dictionary = learn_dictionary(data, n_bases=n_bases, n_iter=args.learn_iterations, seed=args.seed)
    runs = [("sirf", m) for m in methods]
    within: dict[str, list[float]] = {m: [] for m in methods}
    mirror: dict[str, list[float]] = {m: [] for m in methods}
    for a, b in pairs:
        options = MatchOptions(n_samples=args.samples, seed=args.seed, rings=ring_params)
        for rec in evaluate_pair(dataset, cache, a, b, runs, options, dictionary):
            within[rec["method"]].append(rec["within"])
            mirror[rec["method"]].append(rec["within_mirror"])
    return {
        m: {"within_0.15": float(np.mean(within[m])), "within_0.15_mirror_forgiven": float(np.mean(mirror[m]))}
        for m in methods
    }


def plot_sweep(
    xs: Sequence[float], results: Sequence[dict], methods: Sequence[str], xlabel: str, title: str, path: str
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4))
    for method, marker in zip(methods, "osd"):
        ax.plot(xs, [r[method]["within_0.15"] for r in results], marker=marker, label=f"SI-RF {method}")
        ax.plot(
            xs,
            [r[method]["within_0.15_mirror_forgiven"] for r in results],
            marker=marker,
            ls=":",
            alpha=0.6,
            label=f"SI-RF {method}, mirror forgiven",
        )
    ax.set_xlabel(xlabel)
    ax.set_ylabel("averaged correspondence accuracy (error <= 0.15)")
    ax.set_title(title)
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    from sirf_viewer.engine.api.shape import ShapeAnalysis
    from sirf_viewer.engine.data.datasets import TOSCADataset
    from sirf_viewer.engine.matching.dataset_eval import ShapeCache

    if args.dictionary is not None:
        raise CliError(
            f"--dictionary {args.dictionary}: sweep learns a dictionary for every setting and "
            "uses no other; leave --dictionary out"
        )
    check_output_folder(args.output, [args.dataset, args.pairs])
    methods = parse_list(args.methods, ("raw", "spectral", "refined"), "--methods")
    radii, bases = list(args.radii), list(args.bases)
    try:
        dataset = TOSCADataset.open(args.dataset)
        pairs = select_pairs(dataset, args.pairs, args.every, args.limit, args.offset)
    except ValueError as exc:
        raise CliError(str(exc)) from exc
    train = sorted({a for a, _ in pairs})
    from . import _memory as memory

    n_train = args.train_points * len(train)
    memory.require(
        2 * memory.codes_bytes(args.samples, 8, max(bases), 80)
        + memory.rings_bytes(n_train, 4, 80)
        + memory.codes_bytes(n_train, 8, max(bases), 80),
        f"--samples {args.samples}, --train-points {args.train_points} x {len(train)} training shapes, "
        f"--bases up to {max(bases)}",
    )
    check_pair_meshes(dataset, pairs)
    cache = ShapeCache(dataset, ShapeAnalysis.from_file, args.seed, size=max(6, len(train) + 2))
    with atomic_folder(args.output) as staging:
        _sweep(args, dataset, cache, pairs, train, methods, radii, bases, staging)
    print(f"-> {args.output}")
    return 0


def _sweep(
    args: argparse.Namespace,
    dataset: "TOSCADataset",
    cache: "ShapeCache",
    pairs: Sequence[tuple[str, str]],
    train: Sequence[str],
    methods: Sequence[str],
    radii: Sequence[float],
    bases: Sequence[int],
    staging: str,
) -> int:
    """Both studies; the figures, sweep.json and sweep.csv go to the folder ``staging``."""
    from sirf_viewer.engine.rings.iso_rings import RingParams

    report: dict = {"pairs": [list(p) for p in pairs], "train": train, "samples": args.samples}
    rows: list[list] = []
    try:
        if "radius" not in args.skip:
            results = []
            for r in radii:
                results.append(
                    run_setting(dataset, cache, pairs, train, RingParams(radius_fraction=r), 80, methods, args)
                )
                print(f"radius {r:.3f}: {results[-1]}", file=sys.stderr, flush=True)
                rows += [
                    ["radius", r, m, results[-1][m]["within_0.15"], results[-1][m]["within_0.15_mirror_forgiven"]]
                    for m in methods
                ]
            report["radius"] = {"x": radii, "results": results}
            with atomic_path(os.path.join(staging, "fig3_radius.png")) as tmp:
                plot_sweep(
                    radii,
                    results,
                    methods,
                    "outer ring radius / geodesic diameter",
                    "Fig. 3: accuracy vs ring radius (Nb = 80)",
                    tmp,
                )
        if "bases" not in args.skip:
            results = []
            for nb in bases:
                results.append(run_setting(dataset, cache, pairs, train, RingParams(), nb, methods, args))
                print(f"bases {nb}: {results[-1]}", file=sys.stderr, flush=True)
                rows += [
                    ["bases", nb, m, results[-1][m]["within_0.15"], results[-1][m]["within_0.15_mirror_forgiven"]]
                    for m in methods
                ]
            report["bases"] = {"x": bases, "results": results}
            with atomic_path(os.path.join(staging, "fig4_bases.png")) as tmp:
                plot_sweep(bases, results, methods, "number of bases Nb", "Fig. 4: accuracy vs Nb (radius 0.08)", tmp)
    except ValueError as exc:
        raise CliError(str(exc)) from exc
    with atomic_path(os.path.join(staging, "sweep.json")) as tmp:
        with open(tmp, "w") as handle:
            json.dump(report, handle, indent=2)
    with atomic_path(os.path.join(staging, "sweep.csv")) as tmp:
        with open(tmp, "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(["study", "value", "method", "within_0.15", "within_0.15_mirror_forgiven"])
            writer.writerows(rows)
    return 0
