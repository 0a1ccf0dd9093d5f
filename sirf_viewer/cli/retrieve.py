"""``sirf retrieve``: SS-BoF retrieval over a ``sirf batch`` cache, scored with the PSB metrics."""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np

from sirf_viewer.engine.retrieval.choices import FAILED_RINGS, SIRF_BLOCKS, SIRF_WORD_WEIGHTS, SIRF_WORDS

from . import CliError
from . import _validate as v
from ._io import atomic_folder, atomic_path, check_output_folder
from ._progress import progress_bar

METHOD_TITLES = {"sirf": "SI-RF (SS-BoF of sparse codes)", "sihks": "SI-HKS (SS-BoF, k-means vocabulary)"}
# the defaults of engine/retrieval/collection.py (RetrievalOptions), repeated so that parsing the
# command line does not import the engine; the choices come from a module that imports nothing
DEFAULT_SIRF_WORDS = "signed"
DEFAULT_SIRF_POWER = 0.5
DEFAULT_SIRF_BLOCKS = "dimension-sign"
DEFAULT_FAILED_RINGS = "idw"
DEFAULT_SIRF_WORD_WEIGHTS = "variation"
BLOCK_TITLES = {"dimension-sign": ", one block per dimension and sign", "dimension": ", one block per dimension"}
PAPER_MCGILL = {  # the paper's Table 1 (McGill articulated shapes), for reference only
    "SI-HKS (paper, McGill)": {"NN": 89.1, "FT": 57.4, "ST": 71.2, "E": 50.7, "DCG": 85.1},
    "SI-RF (paper, McGill)": {"NN": 93.5, "FT": 72.7, "ST": 90.3, "E": 64.3, "DCG": 92.3},
}


def add_parser(sub) -> argparse.ArgumentParser:
    parser = sub.add_parser(
        "retrieve",
        help="shape retrieval over a batch cache: metrics, PR curve, distances",
        description="Builds the spatially-sensitive bag of features of every shape cached by 'sirf batch' "
        "(SI-RF: sparse codes as soft words; SI-HKS: k-means vocabulary), ranks the shapes by L2 "
        "distance and scores the rankings (NN, FT, ST, E, DCG; Shilane et al. 2004).",
    )
    parser.add_argument("cache", metavar="CACHE_DIR", help="folder written by 'sirf batch'")
    parser.add_argument(
        "--labels",
        metavar="LABELS.csv",
        default=None,
        help="CSV 'file,class' (file as listed by sirf batch, or its base name); default: "
        "sub-folder name, or the file name without trailing digits",
    )
    parser.add_argument("-o", "--output", metavar="REPORT_DIR", required=True, help="report folder")
    parser.add_argument(
        "--sigma",
        type=v.positive_float,
        default=None,
        help="spatial kernel width, fraction of the geodesic diameter (default 0.1)",
    )
    parser.add_argument(
        "--power",
        type=v.positive_float,
        default=1.0,
        help="SI-HKS: power applied to the normalised SS-BoF entries (default 1, Shape Google; 0.5: Hellinger)",
    )
    parser.add_argument(
        "--sirf-power",
        type=v.positive_float,
        default=DEFAULT_SIRF_POWER,
        help=f"SI-RF: the same power (default {DEFAULT_SIRF_POWER:g})",
    )
    parser.add_argument(
        "--sirf-words",
        choices=SIRF_WORDS,
        default=DEFAULT_SIRF_WORDS,
        help="SI-RF word weights of a point: 'signed' (default): positive and negative code "
        "parts summed over the shifts (2 x 640 words), not normalised per point, so the code "
        "mass and sign of a point count (see --sirf-blocks); 'mass': |code| summed over the "
        "shifts, the same way; 'pooled': |code| sums normalised "
        "per point and dimension (each point a distribution over the words; the paper's reading)",
    )
    parser.add_argument(
        "--sirf-blocks",
        choices=SIRF_BLOCKS,
        default=DEFAULT_SIRF_BLOCKS,
        help="signed/mass words: 'dimension-sign' (default): one SS-BoF per descriptor dimension "
        "and code sign (16 blocks of 80 words), each normalised on its own, concatenated (no "
        "co-occurrence across blocks); 'dimension': one per dimension, both signs together "
        "(mass words: always one per dimension); 'none': one SS-BoF over all words with "
        "per-dimension weights (an older default)",
    )
    parser.add_argument(
        "--failed-rings",
        choices=FAILED_RINGS,
        default=DEFAULT_FAILED_RINGS,
        help="signed/mass words of points whose rings failed: 'idw' (default): the inverse-"
        "distance weighted mean of those of the --fill-neighbours geodesically nearest points "
        "with valid rings; 'nearest': those of the nearest one; 'drop': the point takes no part",
    )
    parser.add_argument(
        "--fill-neighbours", type=v.positive_int, default=None, help="valid points an 'idw' fill averages (default 5)"
    )
    parser.add_argument(
        "--sirf-word-weights",
        choices=SIRF_WORD_WEIGHTS,
        default=DEFAULT_SIRF_WORD_WEIGHTS,
        help="signed words in blocks: 'variation' (default): each word weighted by the coefficient "
        "of variation of its share over the collection's shapes, to the power "
        "--sirf-weight-power (learned without labels, like a vocabulary); 'none'",
    )
    parser.add_argument(
        "--sirf-weight-power",
        type=v.non_negative_float,
        default=None,
        help="exponent of those word weights (default 2)",
    )
    parser.add_argument(
        "--no-balance", action="store_true", help="pooled words: do not give the 8 descriptor dimensions equal weight"
    )
    parser.add_argument("--words", type=v.int_range(2, 4096), default=48, help="SI-HKS vocabulary size (default 48)")
    parser.add_argument("--seed", type=v.seed, default=0, help="seed of the k-means vocabulary (default 0)")
    return parser


def _report(bars, stage: str, fraction: float) -> None:
    """Report ``stage`` at ``fraction`` of the run to the tqdm bars (when they are drawn)."""
    if bars is not None:
        bars(stage, fraction)


def run(args: argparse.Namespace) -> int:
    from sirf_viewer.engine.retrieval import batch
    from sirf_viewer.engine.retrieval import ssbof as retrieval
    from sirf_viewer.engine.retrieval.collection import RetrievalOptions, load_entries, shape_vectors
    from sirf_viewer.engine.retrieval.metrics import evaluate_retrieval

    check_output_folder(args.output, [args.cache, args.labels])
    sigma = retrieval.DEFAULT_SIGMA if args.sigma is None else args.sigma
    if not sigma > 0:
        raise CliError(f"--sigma must be positive (got {sigma})")
    try:
        manifest = batch.read_manifest(args.cache)
    except batch.BatchError as exc:
        raise CliError(str(exc)) from exc
    files, caches = usable_shapes(manifest, Path(args.cache))
    if not manifest.get("complete", True):
        print(
            f"note: the batch run in {args.cache} is unfinished (running or killed): "
            f"{len(files)} shape(s) available so far"
        )
    labels = read_labels(args.labels, files) if args.labels else retrieval.class_labels_from_names(files)
    keep = [k for k, label in enumerate(labels) if label is not None]
    if len(keep) < len(files):
        print(f"{len(files) - len(keep)} cached shape(s) have no label in {args.labels}: left out")
    files, caches, labels = [files[k] for k in keep], [caches[k] for k in keep], [labels[k] for k in keep]
    if len(files) < 2:
        raise CliError(f"{args.cache}: {len(files)} usable shape(s); retrieval needs at least 2")
    for name, value in (("--power", args.power), ("--sirf-power", args.sirf_power)):
        if not value > 0:
            raise CliError(f"{name} must be positive (got {value})")
    fill_neighbours = retrieval.DEFAULT_FILL_NEIGHBOURS if args.fill_neighbours is None else args.fill_neighbours
    weight_power = retrieval.DEFAULT_WORD_WEIGHT_POWER if args.sirf_weight_power is None else args.sirf_weight_power
    if fill_neighbours < 1:
        raise CliError(f"--fill-neighbours must be at least 1 (got {fill_neighbours})")
    if not weight_power >= 0:
        raise CliError(f"--sirf-weight-power must be non-negative (got {weight_power})")
    options = RetrievalOptions(
        sigma=sigma,
        n_words=args.words,
        seed=args.seed,
        power=args.power,
        balance=not args.no_balance,
        sirf_words=args.sirf_words,
        sirf_power=args.sirf_power,
        sirf_blocks=args.sirf_blocks,
        failed_rings=args.failed_rings,
        fill_neighbours=fill_neighbours,
        sirf_word_weights=args.sirf_word_weights,
        sirf_weight_power=weight_power,
    )
    try:
        with progress_bar(prefix="retrieve") as bars:
            _report(bars, "reading the cache", 0.0)
            entries = load_entries(caches)
            _report(bars, "shape vectors (words, SS-BoF)", 0.3)
            vectors = shape_vectors(entries, options)
            _report(bars, "shape vectors (words, SS-BoF)", 1.0)
    except batch.CacheEntryError as exc:  # a corrupt entry: named in one line
        raise CliError(str(exc)) from exc
    except retrieval.RetrievalInputError as exc:
        hint = " (--sirf-words pooled reads the older cache; --no-balance skips the dimensions)"
        raise CliError(f"{args.cache}: {exc}{hint}") from exc
    if "sirf" not in vectors:
        print("the cache has no sparse codes (batch run without a dictionary): SI-RF left out")
    with atomic_folder(args.output) as staging:  # the report appears whole or not at all
        report_dir = Path(staging)
        metrics, per_class, curves = {}, {}, {}
        for method, X in vectors.items():
            D = retrieval.l2_distance_matrix(X)
            scores = evaluate_retrieval(D, labels)
            metrics[method] = {k: (round(100.0 * v, 2) if np.isfinite(v) else None) for k, v in scores.mean().items()}
            per_class[method] = scores.per_class()
            curves[method] = (scores.recall, scores.precision)
            write_distances(report_dir / f"distances_{method}.csv", files, D)
        write_json(report_dir / "metrics.json", metrics)
        write_per_class(report_dir / "per_class.csv", per_class)
        settings = {
            "shapes": len(files),
            "classes": len(set(labels)),
            "sigma": sigma,
            "words": args.words,
            "power": args.power,
            "sirf_power": args.sirf_power,
            "sirf_words": args.sirf_words,
            "sirf_blocks": args.sirf_blocks,
            "failed_rings": args.failed_rings,
            "fill_neighbours": fill_neighbours,
            "sirf_word_weights": args.sirf_word_weights,
            "sirf_weight_power": weight_power,
            "balance_dimensions": not args.no_balance,
            "seed": args.seed,
            "batch_complete": bool(manifest.get("complete", True)),
            "params": manifest.get("params", {}),
            "files": files,
            "labels": labels,
        }
        write_json(report_dir / "settings.json", settings)
        table = table_text(metrics, settings)
        with atomic_path(report_dir / "table.md") as tmp:
            Path(tmp).write_text(table)
        plot_precision_recall(report_dir / "precision_recall.png", curves)
    report_dir = Path(args.output)
    print(table)
    print(f"report -> {report_dir}")
    return 0


def usable_shapes(manifest: dict, cache: Path) -> tuple[list[str], list[Path]]:
    """Files of the last batch run whose cache file exists, in manifest order."""
    from sirf_viewer.engine.retrieval import batch

    files, caches = [], []
    for shape in manifest.get("shapes", []):
        if shape.get("status") not in ("done", "cached"):
            continue
        try:  # a name outside the cache folder, or an entry whose size or checksum changed: one line
            path = batch.confined_entry(cache, shape.get("cache", ""))
            if path.is_file() and (shape.get("size") or shape.get("sha256")):  # the load test comes later
                batch.verify_entry(path, shape.get("size"), shape.get("sha256"), load=False)
        except batch.CacheEntryError as exc:
            raise CliError(str(exc)) from exc
        if path.is_file():
            files.append(shape["file"])
            caches.append(path)
    n_failed = sum(s.get("status") == "failed" for s in manifest.get("shapes", []))
    if n_failed:
        print(f"{n_failed} shape(s) failed in the batch run and are left out (see {cache / 'failures.csv'})")
    return files, caches


def read_labels(path: str, files: list[str]) -> list:
    """Class of each file from a 'file,class' CSV (header optional); None when a file is not listed."""
    table: dict[str, str] = {}
    try:
        with open(path, newline="") as handle:
            for row_number, row in enumerate(csv.reader(handle), start=1):
                if not row or not "".join(row).strip():
                    continue
                if len(row) < 2:
                    raise CliError(f"{path}: line {row_number}: expected 'file,class'")
                name, label = row[0].strip(), row[1].strip()
                if row_number == 1 and (name.lower(), label.lower()) == ("file", "class"):
                    continue
                table[name] = label
    except OSError as exc:
        raise CliError(f"{path}: cannot read the labels ({exc.strerror})") from exc
    out = []
    for f in files:
        label = table.get(f, table.get(Path(f).name, table.get(Path(f).stem)))
        out.append(label)
    return out


def table_text(metrics: dict, settings: dict) -> str:
    """Markdown table like the paper's Table 1 (percentages), with the paper's McGill rows for reference."""
    names = ("NN", "FT", "ST", "E", "DCG")
    lines = [
        f"Retrieval on {settings['shapes']} shapes in {settings['classes']} classes "
        f"(sigma = {settings['sigma']:g} of the geodesic diameter; values in %)",
        "",
        "| Method | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for method, row in metrics.items():
        cells = ("-" if row[n] is None else f"{row[n]:.1f}" for n in names)
        title = METHOD_TITLES.get(method, method)
        if method == "sirf" and "sirf_words" in settings:
            title = f"SI-RF (SS-BoF of sparse codes: {settings['sirf_words']} words, power {settings['sirf_power']:g}"
            if settings["sirf_words"] != "pooled":
                title += BLOCK_TITLES.get(settings.get("sirf_blocks"), "")
                if settings.get("failed_rings") == "nearest":
                    title += ", failed rings from the nearest point"
                elif settings.get("failed_rings") == "idw":
                    title += f", failed rings from the {settings.get('fill_neighbours')} nearest points"
                if (
                    settings.get("sirf_words") == "signed"
                    and settings.get("sirf_blocks") != "none"
                    and settings.get("sirf_word_weights") == "variation"
                ):
                    title += f", word weights CV^{settings.get('sirf_weight_power'):g}"
            title += ")"
        lines.append(f"| {title} | " + " | ".join(cells) + " |")
    for title, row in PAPER_MCGILL.items():
        lines.append(f"| *{title}* | " + " | ".join(f"{row[n]:.1f}" for n in names) + " |")
    lines += ["", "The paper's rows are on the McGill benchmark, not on this collection: reference only."]
    return "\n".join(lines) + "\n"


def write_distances(path: Path, files: list[str], D: np.ndarray) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(["file"] + files)
            for name, row in zip(files, D):
                writer.writerow([name] + [f"{x:.8g}" for x in row])


def write_per_class(path: Path, per_class: dict) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(["method", "class", "size", "NN", "FT", "ST", "E", "DCG"])
            for method, table in per_class.items():
                for label, row in table.items():
                    writer.writerow(
                        [method, label, row["size"]] + [f"{100 * row[n]:.2f}" for n in ("NN", "FT", "ST", "E", "DCG")]
                    )


def write_json(path: Path, data: dict) -> None:
    with atomic_path(path) as tmp:
        Path(tmp).write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")


def plot_precision_recall(path: Path, curves: dict) -> None:
    """Precision against recall (like the paper's Fig. 7), PNG via matplotlib's Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5, 4), dpi=150)
    ax = fig.add_subplot(1, 1, 1)
    for method, (recall, precision) in curves.items():
        ax.plot(recall, precision, marker="o", markersize=3, label=METHOD_TITLES.get(method, method))
    ax.set_xlabel("Recall")
    ax.set_ylabel("Precision")
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
