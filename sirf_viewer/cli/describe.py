"""``sirf describe``: FPS points, iso-geodesic rings and ring descriptors of one mesh."""

from __future__ import annotations

import argparse
import json

import numpy as np

from . import CliError
from . import _validate as v
from . import _memory as memory
from ._io import atomic_path, check_output_file
from ._progress import progress_bar


def add_parser(sub) -> argparse.ArgumentParser:
    parser = sub.add_parser(
        "describe",
        help="FPS points, rings and ring descriptors of a mesh",
        description="Sample feature points by geodesic farthest point sampling, build their iso-geodesic "
        "rings and interpolate the 8 low-level descriptors (SDF, SI-HKS 1-6, AGD) on them "
        "(paper eq. 2). Writes one .npz file.",
    )
    parser.add_argument("mesh", help="mesh file (OFF, OBJ, PLY, STL)")
    parser.add_argument("-o", "--output", required=True, help="output .npz file")
    parser.add_argument(
        "--points", type=v.positive_int, default=1000, help="number of FPS feature points (default 1000)"
    )
    parser.add_argument("--seed", type=v.seed, default=0, help="seed of the first FPS point (default 0)")
    parser.add_argument(
        "--radius",
        type=v.radius_fraction,
        default=0.08,
        help="outer ring radius as a fraction of the geodesic diameter (default 0.08)",
    )
    parser.add_argument("--rings", type=v.positive_int, default=4, help="number of rings Nr (default 4)")
    parser.add_argument("--samples", type=v.int_range(3), default=80, help="samples per ring Ns (default 80)")
    return parser


def run(args: argparse.Namespace) -> int:
    from sirf_viewer.engine.api.shape import ShapeAnalysis
    from sirf_viewer.engine.features.descriptors import DESCRIPTOR_NAMES
    from sirf_viewer.engine.rings.iso_rings import RingParams

    check_output_file(args.output, (".npz",), [args.mesh])
    options = f"--points {args.points} x --rings {args.rings} x --samples {args.samples}"
    try:
        params = RingParams(n_rings=args.rings, n_samples=args.samples, radius_fraction=args.radius)
    except ValueError as exc:
        raise CliError(str(exc)) from exc
    shape = ShapeAnalysis.from_file(args.mesh, seed=args.seed)
    if args.points > shape.mesh.n_vertices:
        raise CliError(f"{args.mesh}: --points {args.points} is more than the mesh's {shape.mesh.n_vertices} vertices")
    memory.require(memory.rings_bytes(args.points, args.rings, args.samples), options)
    memory.require(
        memory.mesh_bytes(shape.mesh.n_vertices) + memory.rings_bytes(args.points, args.rings, args.samples),
        f"{args.mesh} ({shape.mesh.n_vertices} vertices) with {options}",
    )
    with progress_bar() as bars:
        centers = shape.feature_points(args.points, seed=args.seed, progress=bars)
    with progress_bar() as bars:
        descriptors = shape.ring_descriptors(centers, params, progress=bars)
    rings = shape.rings(centers, params)
    meta = {
        "mesh": str(args.mesh),
        "content_hash": shape.mesh.content_hash,
        "points": args.points,
        "seed": args.seed,
        "radius_fraction": args.radius,
        "n_rings": args.rings,
        "n_samples": args.samples,
        "geodesic_diameter": shape.diameter,
        "descriptor_names": list(DESCRIPTOR_NAMES),
        "rings_ok": int(rings.ok.sum()),
    }
    with atomic_path(args.output) as tmp:
        np.savez_compressed(
            tmp,
            points=shape.mesh.original_ids[centers],
            points_clean=centers,
            ring_positions=rings.positions,
            ring_faces=rings.faces,
            ring_barycentric=rings.barycentric,
            ring_status=rings.status,
            ring_radii=rings.radii,
            ring_descriptors=descriptors,
            metadata=np.array(json.dumps(meta)),
        )
    print(f"{args.mesh}: {args.points} points, {int(rings.ok.sum())} with usable rings -> {args.output}")
    return 0
