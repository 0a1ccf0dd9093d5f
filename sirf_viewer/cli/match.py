"""``sirf match``: point correspondence between two meshes.

Writes MAP.txt: one line ``src_vertex tgt_vertex`` per matched source point, 0-based
vertex ids of the files as given (before cleaning).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Optional

import numpy as np

from . import CliError
from . import _validate as v
from ._io import atomic_path, check_output_file
from ._progress import progress_bar

from sirf_viewer.engine.data.package_files import DEFAULT_DICTIONARY, asset_path, default_dictionary_path
from sirf_viewer.engine.matching.sizes import MAX_VERTICES, MIN_PROXY_VERTICES, PROXY_VERTICES


def add_parser(sub) -> argparse.ArgumentParser:
    parser = sub.add_parser(
        "match",
        help="correspondence between two meshes (SI-RF or SI-HKS; raw, spectral or refined)",
        description="Match feature points of SRC to vertices of TGT. Writes one 'src_vertex tgt_vertex' "
        "line per matched source point, 0-based vertex ids of the files as given. With "
        "--method refined every source vertex gets a line (unless --source-vertices).",
    )
    parser.add_argument("source", metavar="SRC", help="source mesh (OFF, OBJ, PLY, STL)")
    parser.add_argument("target", metavar="TGT", help="target mesh")
    parser.add_argument("-o", "--output", required=True, metavar="MAP.txt", help="output map file")
    parser.add_argument(
        "--dictionary",
        default=None,
        metavar="DICT.npz",
        help="SISC dictionary for SI-RF (default: the shipped default_dictionary.npz)",
    )
    parser.add_argument(
        "--descriptor", choices=("sirf", "sihks"), default="sirf", help="per-point feature (default sirf)"
    )
    parser.add_argument(
        "--method",
        choices=("raw", "spectral", "refined"),
        default="raw",
        help="raw nearest neighbour, spectral matching, or a refined dense map (default raw)",
    )
    parser.add_argument(
        "--samples", type=v.int_range(3), default=1000, help="FPS feature points on each shape (default 1000)"
    )
    parser.add_argument(
        "--source-vertices",
        default=None,
        metavar="FILE",
        help="match exactly these source vertices (one 0-based file id per line)",
    )
    parser.add_argument("--seed", type=v.seed, default=0, help="seed of every random choice (default 0)")
    parser.add_argument(
        "--cache",
        default=None,
        metavar="DIR",
        help="per-shape cache folder (created): each shape's descriptors, eigenpairs, SI-RF "
        "features and point distances are read from it when there and written to it "
        "otherwise, so a template matched against many shapes is analysed once",
    )
    parser.add_argument(
        "--max-vertices",
        type=max_vertices_value,
        default=MAX_VERTICES,
        metavar="N",
        help=f"a mesh with more vertices is matched on a copy decimated to --proxy-vertices, the map "
        f"reported on its own vertices (default {MAX_VERTICES}; 0: never)",
    )
    parser.add_argument(
        "--proxy-vertices",
        type=v.int_range(MIN_PROXY_VERTICES),
        default=PROXY_VERTICES,
        metavar="N",
        help=f"vertices of that decimated copy (default {PROXY_VERTICES})",
    )
    parser.add_argument(
        "-v",
        "--verbose",
        action="store_true",
        help="also print the refinement check (criterion, each candidate's score, the map kept)",
    )
    return parser


def max_vertices_value(text: str) -> int:
    """``--max-vertices``: 0 (never decimate) or a whole number >= the smallest proxy."""
    value = v.non_negative_int(text)
    if 0 < value < MIN_PROXY_VERTICES:
        raise argparse.ArgumentTypeError(f"must be 0 (never) or at least {MIN_PROXY_VERTICES}, got {text!r}")
    return value


def check_proxy_sizes(args: argparse.Namespace, n_vertices: dict[str, int]) -> Optional[int]:
    """The ``max_vertices`` option of ``args``; CliError, before any long step, when a mesh to be
    decimated would get fewer vertices than the samples asked for."""
    limit = args.max_vertices or None
    if limit is not None and args.proxy_vertices > limit:
        raise CliError(f"--proxy-vertices {args.proxy_vertices} is above --max-vertices {limit}")
    for path, count in n_vertices.items():
        if limit is not None and count > limit and args.samples > args.proxy_vertices:
            raise CliError(
                f"{path}: {count} vertices are matched on a copy of --proxy-vertices {args.proxy_vertices}, "
                f"fewer than --samples {args.samples}"
            )
    return limit


def describe_quality(quality: Optional[dict]) -> list[str]:
    """Lines for ``--verbose``: the checked refinement's criterion, scores and choice."""
    if not quality:
        return []
    if "raw_sides" in quality:
        return [describe_raw_sides(quality["raw_sides"])]
    scores = ", ".join(f"{name} {value:.4f}" for name, value in quality["scores"].items())
    lines = [f"refinement check: {quality['criterion']}", f"  scores: {scores}; kept: {quality['kept']}"]
    orientation = quality.get("orientation")
    if orientation:
        line = (
            f"orientation: seed consistency {orientation['seed_consistency']:+.3f}, its mirror image "
            f"{orientation['mirror_consistency']:+.3f}; kept map {orientation['orientation']:+.3f}"
        )
        if "mirrored" in orientation:
            chosen = "the mirror image's" if orientation["mirrored"] else "the seed's"
            line += f", the other {orientation['other_orientation']:+.3f}: {chosen} map kept"
        if "seed_distortion" in orientation:
            kind = "near-isometric" if orientation["near_isometric"] else "not near-isometric"
            line += f"; seed's map distortion {orientation['seed_distortion']:.3f} ({kind})"
        if orientation.get("unoriented"):
            line += "; the refined map keeps no orientation: the seed's dense extension kept"
        lines.append(line)
    rivals = quality.get("seed_rivals")
    if rivals:
        lines.append(describe_seed_rivals(rivals))
    smoothing = quality.get("smoothing")
    if smoothing:
        lines.append(describe_smoothing(smoothing))
    parts = quality.get("mirrored_parts")
    if parts:
        lines.append(describe_mirrored_parts(parts))
    return lines


def describe_smoothing(smoothing: dict) -> str:
    """The ``--verbose`` line of the Dirichlet smoothing after a refinement."""
    if not smoothing["ran"]:
        why = {"near-isometric": "near-isometric shapes", "seed kept": "the seed's dense extension is kept"}
        return f"smoothing: not run ({why[smoothing['skipped']]})"
    verdict = "smoothed map kept" if smoothing["kept"] else "refined map kept as it was"
    return (
        f"smoothing: gross distortion {smoothing['score_before']:.4f} before, "
        f"{smoothing['score_after']:.4f} after: {verdict}"
    )


def describe_seed_rivals(rivals: dict) -> str:
    """The ``--verbose`` line of the refined candidates finished and compared again with a kept seed."""
    finished = ", ".join(
        f"{name} {score:.4f} ({rivals['orientations'][name]:+.2f})" for name, score in rivals["scores"].items()
    )
    verdict = "seed kept" if rivals["kept"] == "seed" else f"{rivals['kept']} kept"
    return (
        f"seed rivals: gross distortion of the seed {rivals['seed_score']:.4f}; finished candidates "
        f"(orientation): {finished}: {verdict}"
    )


def describe_mirrored_parts(parts: dict) -> str:
    """The ``--verbose`` line of the mirrored-part flips after the smoothing."""
    tried = sum(len(round_["parts"]) for round_ in parts["rounds"])
    flipped = sum(round_["flipped"] is not None for round_ in parts["rounds"])
    if not tried:
        return "mirrored parts: no part of the map reads unoriented"
    if not flipped:
        return f"mirrored parts: {tried} unoriented part(s) tried, none flipped (none lowered the gross distortion)"
    return (
        f"mirrored parts: {flipped} part(s) flipped to their mirror image ({100 * parts['flipped']:.1f}% of the "
        f"source vertices; {tried} tried), gross distortion {parts['score_before']:.4f} -> {parts['score_after']:.4f}"
    )


def describe_raw_sides(sides: dict) -> str:
    """The ``--verbose`` line of a raw match: how its sides were made one."""
    lead, other = sides["consistency"]
    line = (
        f"raw sides: one side for all points ({sides['kept_share']:.3f} of the raw matches kept); "
        f"orientation consistency {lead:+.3f}, its mirror image {other:+.3f}"
    )
    if not sides["in_doubt"]:
        return line + f": {sides['kept']} kept"
    shares = ", ".join(f"{name} {share:.3f}" for name, share in sides["reference_agreement"].items())
    return line + f": in doubt; agreement with the oriented refinement's seed: {shares}; {sides['kept']} kept"


def read_vertex_ids(path: str, n_original: int) -> np.ndarray:
    """(n,) int64 0-based file vertex ids, one per line ('#' comments allowed); CliError when bad."""
    if not os.path.isfile(path):
        raise CliError(f"{path}: no such file")
    ids: list[int] = []
    with open(path, "r", encoding="utf-8", errors="replace") as handle:
        for number, line in enumerate(handle, start=1):
            text = line.split("#", 1)[0].strip()
            if not text:
                continue
            try:
                value = int(text.split()[0])
            except ValueError:
                raise CliError(f"{path}: line {number} is not a vertex id ({text[:30]!r})") from None
            if not 0 <= value < n_original:
                raise CliError(f"{path}: line {number}: vertex id {value} is out of range 0..{n_original - 1}")
            ids.append(value)
    if not ids:
        raise CliError(f"{path}: the file holds no vertex ids")
    return np.asarray(ids, dtype=np.int64)


def resolve_dictionary(path: Optional[str], descriptor: str):
    """The dictionary to use (loaded), or None for SI-HKS; CliError when none can be found."""
    if descriptor != "sirf":
        return None
    from sirf_viewer.engine.coding.dictionary_file import load_dictionary

    if path is None:
        default = default_dictionary_path()  # shipped inside the package
        if default is None:
            raise CliError(f"no --dictionary given and the default {asset_path(DEFAULT_DICTIONARY)} is missing")
        path = str(default)
    from ._memory import dictionary_limit

    return load_dictionary(path, max_bytes=dictionary_limit())


def run(args: argparse.Namespace) -> int:
    from sirf_viewer.engine.api.shape import ShapeAnalysis
    from sirf_viewer.engine.geometry.mesh import MeshError
    from sirf_viewer.engine.api.shape_cache import DiskShapeCache, match_shapes_cached
    from sirf_viewer.engine.matching.pipeline import MatchOptions

    check_output_file(args.output, (), [args.source, args.target, args.dictionary, args.source_vertices])
    from . import _memory as memory

    memory.require(2 * memory.codes_bytes(args.samples, 8, 80, 80), f"--samples {args.samples}")
    cache = None if args.cache is None else DiskShapeCache(check_cache_folder(args.cache))
    dictionary = resolve_dictionary(args.dictionary, args.descriptor)
    source = ShapeAnalysis.from_file(args.source, seed=args.seed)
    target = ShapeAnalysis.from_file(args.target, seed=args.seed)
    clean_ids = None
    if args.source_vertices is not None:
        file_ids = read_vertex_ids(args.source_vertices, source.mesh.n_original)
        clean_ids = source.mesh.clean_ids(file_ids)
    if target.mesh.n_vertices < args.samples:
        raise CliError(
            f"{args.target}: the target has {target.mesh.n_vertices} vertices, fewer than --samples {args.samples}"
        )
    if clean_ids is None and source.mesh.n_vertices < args.samples:
        raise CliError(
            f"{args.source}: the source has {source.mesh.n_vertices} vertices, fewer than --samples {args.samples}"
        )
    limit = check_proxy_sizes(args, {args.source: source.mesh.n_vertices, args.target: target.mesh.n_vertices})
    try:
        options = MatchOptions(
            descriptor=args.descriptor,
            method=args.method,
            n_samples=args.samples,
            seed=args.seed,
            max_vertices=limit,
            proxy_vertices=args.proxy_vertices,
        )
        with progress_bar() as bars:
            result = match_shapes_cached(
                source, target, cache, options, dictionary=dictionary, source_vertices=clean_ids, progress=bars
            )
    except MeshError:
        raise
    except ValueError as exc:  # engine input errors (dictionary, samples, rings)
        raise CliError(str(exc)) from exc
    src_file = source.mesh.original_ids[result.source_vertices]
    tgt_file = target.mesh.original_ids[result.target_vertices]
    with atomic_path(args.output) as tmp:
        np.savetxt(tmp, np.column_stack([src_file, tgt_file]), fmt="%d")
    timing = ", ".join(f"{k} {v:.1f} s" for k, v in result.timings.items())
    cached = "" if cache is None else "; cache " + ", ".join(sorted(cache.last_status.values()))
    print(
        f"{args.source} -> {args.target}: {src_file.size} matches ({args.descriptor}, {args.method}; "
        f"{timing}{cached}) -> {args.output}"
    )
    if getattr(args, "verbose", False):
        if result.matched_on is not None:
            print(
                f"matched on {result.matched_on[0]} and {result.matched_on[1]} vertices (a mesh above "
                f"--max-vertices {args.max_vertices} is decimated); the map is on the meshes' own vertices"
            )
        for line in describe_quality(result.quality):
            print(line)
    return 0


def check_cache_folder(path: str) -> str:
    """``path`` made a writable folder (created when missing); CliError when it cannot be."""
    folder = Path(path)
    if folder.exists() and not folder.is_dir():
        raise CliError(f"{path}: --cache must be a folder, and this is a file")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CliError(f"{path}: cannot create the cache folder ({exc.strerror or exc})") from None
    if not os.access(folder, os.W_OK | os.X_OK):
        raise CliError(f"{path}: the cache folder is not writable")
    return str(folder)
