"""``sirf learn``: learn the SISC dictionaries (one per descriptor dimension) from meshes."""

from __future__ import annotations

import argparse
import sys

import numpy as np

from . import CliError
from . import _validate as v
from ._io import atomic_path, check_output_file
from ._progress import progress_bar


def add_parser(sub) -> argparse.ArgumentParser:
    from sirf_viewer.engine.coding.sisc import DEFAULT_LAM, DEFAULT_N_ITER, DEFAULT_Q

    parser = sub.add_parser(
        "learn",
        help="learn SISC dictionaries from the ring descriptors of meshes",
        description="Sample FPS feature points on each mesh, compute their ring descriptors (paper eq. 2) and "
        "learn one shift-invariant sparse coding dictionary per descriptor dimension "
        "(paper section 3.2). Writes one .npz dictionary file.",
    )
    parser.add_argument("meshes", nargs="+", metavar="MESH", help="training mesh files")
    parser.add_argument("-o", "--output", required=True, help="output dictionary .npz")
    parser.add_argument("--bases", type=v.positive_int, default=80, help="atoms per dimension Nb (default 80)")
    parser.add_argument(
        "--q", type=v.positive_int, default=DEFAULT_Q, help=f"atom length along the ring (default {DEFAULT_Q})"
    )
    parser.add_argument(
        "--lam",
        type=v.positive_float,
        default=DEFAULT_LAM,
        help=f"sparsity weight, standardised units, 0.5-scaled data term (default {DEFAULT_LAM})",
    )
    parser.add_argument(
        "--iterations",
        type=v.positive_int,
        default=DEFAULT_N_ITER,
        help=f"outer learning iterations (default {DEFAULT_N_ITER})",
    )
    parser.add_argument("--seed", type=v.seed, default=0, help="seed of FPS and of the atom initialisation (default 0)")
    parser.add_argument("--points", type=v.positive_int, default=500, help="FPS points per mesh (default 500)")
    parser.add_argument(
        "--max-train",
        type=v.positive_int,
        default=None,
        help="keep at most this many training rings (random subset; default all)",
    )
    parser.add_argument(
        "--radius",
        type=v.radius_fraction,
        default=0.08,
        help="outer ring radius as a fraction of the geodesic diameter (default 0.08)",
    )
    parser.add_argument("--rings", type=v.positive_int, default=4, help="number of rings Nr (default 4)")
    parser.add_argument("--samples", type=v.int_range(3), default=80, help="samples per ring Ns (default 80)")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")
    return parser


def _progress(quiet: bool):
    if quiet:
        return None
    last = {"stage": None}

    def show(stage: str, fraction: float) -> None:
        if stage != last["stage"] and last["stage"] is not None:
            print(file=sys.stderr)
        last["stage"] = stage
        print(f"\r  {stage}: {100 * fraction:5.1f}%", end="", file=sys.stderr, flush=True)

    return show


def _training_rings(args: argparse.Namespace, params) -> tuple[np.ndarray, list[dict]]:
    from sirf_viewer.engine.api.shape import ShapeAnalysis

    parts, meshes = [], []
    shapes = [ShapeAnalysis.from_file(path, seed=args.seed) for path in args.meshes]  # all checked first
    for path, shape in zip(args.meshes, shapes):
        n = min(args.points, shape.mesh.n_vertices)
        centers = shape.feature_points(n, seed=args.seed)
        with progress_bar(args.quiet, prefix=f"{path}: ") as bars:
            descriptors = shape.ring_descriptors(centers, params, progress=bars)
        usable = np.all(np.isfinite(descriptors), axis=(1, 2, 3))
        parts.append(descriptors[usable])
        meshes.append(
            {
                "path": str(path),
                "content_hash": shape.mesh.content_hash,
                "points": int(n),
                "usable_points": int(usable.sum()),
            }
        )
        if not args.quiet:
            print(f"{path}: {int(usable.sum())} of {n} points with usable rings", file=sys.stderr)
    rings = np.concatenate(parts) if parts else np.zeros((0,))
    if rings.shape[0] == 0:
        raise CliError("no usable rings on the training meshes")
    return rings, meshes


def run(args: argparse.Namespace) -> int:
    from sirf_viewer.engine.coding.dictionary_file import save_dictionary
    from sirf_viewer.engine.rings.iso_rings import RingParams
    from sirf_viewer.engine.coding.sisc import SiscError, learn_dictionary

    check_output_file(args.output, (".npz",), args.meshes)
    from . import _memory as memory

    n_rings_total = args.points * len(args.meshes)
    n_train = min(n_rings_total, args.max_train or n_rings_total)
    memory.require(
        memory.rings_bytes(n_rings_total, args.rings, args.samples)
        + memory.codes_bytes(n_train, 8, args.bases, args.samples),
        f"--points {args.points} x {len(args.meshes)} meshes x --rings {args.rings} x "
        f"--samples {args.samples} x --bases {args.bases}",
    )
    if args.q > args.samples:
        raise CliError(f"--q {args.q} is longer than a ring (--samples {args.samples})")
    try:
        params = RingParams(n_rings=args.rings, n_samples=args.samples, radius_fraction=args.radius)
    except ValueError as exc:
        raise CliError(str(exc)) from exc
    rings, meshes = _training_rings(args, params)
    if args.max_train is not None and rings.shape[0] > args.max_train:
        keep = np.sort(np.random.default_rng(args.seed).choice(rings.shape[0], args.max_train, replace=False))
        rings = rings[keep]
    progress = _progress(args.quiet)
    try:
        dictionary = learn_dictionary(
            rings, n_bases=args.bases, q=args.q, lam=args.lam, n_iter=args.iterations, seed=args.seed, progress=progress
        )
    except SiscError as exc:
        raise CliError(str(exc)) from exc
    if progress is not None:
        print(file=sys.stderr)
    if not (
        np.isfinite(dictionary.atoms).all()
        and np.isfinite(dictionary.mean).all()
        and np.isfinite(dictionary.scale).all()
    ):
        raise CliError(
            f"{args.output}: not written: the learned atoms hold NaN or infinite values "
            f"(--lam {args.lam:g} is probably too large or too small)"
        )
    metadata = {
        "meshes": meshes,
        "n_train": int(rings.shape[0]),
        "radius_fraction": args.radius,
        "n_rings": args.rings,
        "n_samples": args.samples,
        "points_per_mesh": args.points,
        "command": "sirf learn",
    }
    with atomic_path(args.output) as tmp:
        save_dictionary(tmp, dictionary, metadata)
    final = ", ".join(f"{v:.3g}" for v in dictionary.history[:, -1])
    print(
        f"{len(meshes)} meshes, {rings.shape[0]} training rings, {dictionary.n_dims} dictionaries of "
        f"{dictionary.n_bases} atoms (q={dictionary.q}) -> {args.output}; final objective per ring: {final}"
    )
    return 0
