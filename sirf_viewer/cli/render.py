"""``sirf render``: the viewer's figures without a window (off-screen VTK through EGL).

Views:

* ``shapes`` - A (and B) side by side, shaded by a per-vertex descriptor (paper Fig. 1),
  optionally with the rings of given vertices and of FPS feature points;
* ``correspondence`` - one match of A to B drawn as lines in one renderer (paper Fig. 5, one panel);
* ``figure5`` - the 2x2 figure: SI-HKS raw, SI-RF raw / SI-HKS spectral, SI-RF spectral.
"""

from __future__ import annotations

import argparse

from . import CliError
from . import _validate as v
from ._progress import progress_bar

VIEWS = ("shapes", "correspondence", "figure5")
FIG5_PANELS = (("SI-HKS", "raw"), ("SI-RF", "raw"), ("SI-HKS", "spectral"), ("SI-RF", "spectral"))


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must look like 800x600, got {text!r}") from None
    if w < 16 or h < 16 or w > 8192 or h > 8192:
        raise argparse.ArgumentTypeError(f"size {text} is out of range (16..8192 per side)")
    return w, h


def add_parser(sub) -> argparse.ArgumentParser:
    parser = sub.add_parser(
        "render",
        help="render a figure (shading, rings, correspondences) to PNG without a window",
        description="Draw the viewer's figures off-screen (no X server needed; VTK renders through EGL) "
        "and write a PNG. Line widths, point sizes and fonts scale with --scale.",
    )
    parser.add_argument("shape_a", help="mesh file of shape A")
    parser.add_argument("shape_b", nargs="?", help="mesh file of shape B (needed for correspondence views)")
    parser.add_argument("--out", "-o", required=True, help="output .png file")
    parser.add_argument(
        "--view",
        choices=VIEWS,
        default="shapes",
        help="what to draw (default: shapes, i.e. A and B side by side, shaded; "
        "correspondence and figure5 run matches first: figure5 runs four)",
    )
    parser.add_argument("--size", type=_size, default=(800, 500), help="figure size at scale 1, WxH (default 800x500)")
    parser.add_argument(
        "--scale", type=v.float_range(1.0, 4.0), default=1.0, help="resolution multiplier 1-4 (default 1)"
    )
    parser.add_argument("--transparent", action="store_true", help="transparent background")
    parser.add_argument(
        "--descriptor",
        default="SDF",
        help="shading for --view shapes (default SDF); one of SDF, 'SI-HKS 1'..'SI-HKS 6', AGD, or 'none'",
    )
    parser.add_argument("--cmap", default="viridis", help="matplotlib colormap (default viridis)")
    parser.add_argument(
        "--ring-vertex",
        type=v.non_negative_int,
        action="append",
        default=[],
        metavar="ID",
        help="draw the rings of this vertex of A (0-based file id; repeatable)",
    )
    parser.add_argument(
        "--feature-points",
        type=v.non_negative_int,
        default=0,
        metavar="N",
        help="draw N FPS feature points with their rings (default 0)",
    )
    parser.add_argument(
        "--radius", type=v.radius_fraction, default=0.08, help="ring radius / geodesic diameter (default 0.08)"
    )
    parser.add_argument("--rings", type=v.positive_int, default=4, help="Nr (default 4)")
    parser.add_argument("--samples", type=v.int_range(3), default=80, help="Ns (default 80)")
    parser.add_argument(
        "--feature",
        choices=("SI-RF", "SI-HKS"),
        default="SI-RF",
        help="feature for --view correspondence (default SI-RF)",
    )
    parser.add_argument(
        "--method",
        choices=("raw", "spectral", "refined"),
        default="raw",
        help="matching method for --view correspondence (default raw)",
    )
    parser.add_argument("--points", type=v.int_range(3), default=1000, help="FPS points matched (default 1000)")
    parser.add_argument(
        "--lines", type=v.non_negative_int, default=150, help="correspondence lines drawn (default 150)"
    )
    parser.add_argument(
        "--threshold",
        type=v.positive_float,
        default=0.15,
        help="geodesic error (fraction of the diameter) drawn green (default 0.15)",
    )
    parser.add_argument(
        "--ground-truth",
        metavar="MAP",
        help="map file 'source target' (0-based), or "
        "'A.vts,B.vts'; default: found next to the meshes (demo map, TOSCA corres/)",
    )
    parser.add_argument("--dictionary", help="SI-RF dictionary .npz (default: the shipped default_dictionary.npz)")
    parser.add_argument("--seed", type=v.seed, default=0, help="seed of FPS and matching (default 0)")
    return parser


def _check(args) -> str:
    view = args.view
    if view != "shapes" and not args.shape_b:
        raise CliError(f"--view {view} needs two shapes (A and B)")
    from ._io import check_output_file

    gt_files = (args.ground_truth or "").split(",")
    check_output_file(args.out, (".png",), [args.shape_a, args.shape_b, args.dictionary, *gt_files])
    from . import _memory as memory

    memory.require(
        memory.render_bytes(args.size[0], args.size[1], args.scale),
        f"--size {args.size[0]}x{args.size[1]} --scale {args.scale:g}",
    )
    if args.feature_points:
        memory.require(
            memory.rings_bytes(args.feature_points, args.rings, args.samples),
            f"--feature-points {args.feature_points} x --rings {args.rings} x --samples {args.samples}",
        )
    if view != "shapes":
        memory.require(2 * memory.codes_bytes(args.points, 8, 80, 80), f"--points {args.points}")
    return view


def _shapes_views(args, a, b):
    import numpy as np

    from sirf_viewer import scene
    from sirf_viewer.engine.api import viewer
    from sirf_viewer.scene.build import bbox_diagonal, tube_radius_for

    names = viewer.descriptor_names()
    column = None
    if args.descriptor.lower() != "none":
        if args.descriptor not in names:
            raise CliError(f"--descriptor {args.descriptor!r} is not one of: {', '.join(names)}, none")
        column = names.index(args.descriptor)
    params = None
    if args.ring_vertex or args.feature_points:
        try:
            params = viewer.ring_params(args.rings, args.samples, args.radius)
        except ValueError as exc:
            raise CliError(str(exc)) from exc
    views = []
    for shape, ring_ids in ((a, args.ring_vertex), (b, [])):
        if shape is None:
            continue
        values = None
        if column is not None:
            with progress_bar() as bars:
                values = viewer.shading_values(shape, progress=bars)[:, column]
        view = scene.shape_view(
            shape.mesh, values, title=args.descriptor if column is not None else None, cmap=args.cmap
        )
        view.layers[0].scalar_bar_title = None if column is None else f"{args.descriptor} ({len(views) + 1})"
        tube = tube_radius_for(shape.mesh.vertices)
        if ring_ids:
            centers = shape.mesh.clean_ids(ring_ids)
            with progress_bar() as bars:
                rings = viewer.compute_ring_set(shape, centers, params, progress=bars)
            for layer in scene.rings_layers(rings.positions, rings.ok, tube, prefix="rings/click"):
                view.put(layer)
            view.put(
                scene.point_layer(
                    shape.mesh.vertices[centers], "pick", radius=0.006 * bbox_diagonal(shape.mesh.vertices)
                )
            )
        if args.feature_points:
            with progress_bar() as bars:
                rings = viewer.feature_rings(shape, args.feature_points, params, seed=args.seed, progress=bars)
            for layer in scene.rings_layers(rings.positions, rings.ok, tube, prefix="rings/fps"):
                view.put(layer)
            view.put(
                scene.point_layer(
                    shape.mesh.vertices[rings.centers], "fps", radius=0.005 * bbox_diagonal(shape.mesh.vertices)
                )
            )
        views.append(view)
    del np
    return views


def _ground_truth(args, a, b):
    from sirf_viewer.engine.api import viewer

    if args.ground_truth:
        if "," in args.ground_truth:
            va, vb = args.ground_truth.split(",", 1)
            return viewer.ground_truth_from_vts(va, vb, a.mesh, b.mesh)
        return viewer.ground_truth_from_map(args.ground_truth, a.mesh, b.mesh)
    return viewer.find_ground_truth(a.path, b.path, a.mesh, b.mesh, viewer.demo_files())


def _match_view(args, a, b, gt, descriptor: str, method: str, dictionary):
    from sirf_viewer import scene
    from sirf_viewer.engine.api import viewer

    settings = viewer.MatchSettings(
        descriptor=descriptor, method=method, n_samples=args.points, seed=args.seed, dictionary=args.dictionary or ""
    )
    with progress_bar() as bars:
        result = viewer.run_match(a, b, settings, dictionary, progress=bars)
    errors = None
    if gt is not None:
        errors = viewer.match_errors(b, gt, result.source_vertices, result.target_vertices, a.mesh)
    title = f"{descriptor} {method}"
    if errors is not None:
        title += f"  {float((errors <= args.threshold).mean()):.1%} correct"
    view = scene.correspondence_view(
        a.mesh,
        b.mesh,
        result.source_vertices,
        result.target_vertices,
        errors=errors,
        threshold=args.threshold,
        n_lines=args.lines,
        title=title,
        seed=args.seed,
        aspect=args.size[0] / args.size[1],
    )  # 2x2 panels keep the figure's aspect
    return view, errors


def run(args: argparse.Namespace) -> int:
    from sirf_viewer.engine.geometry.mesh import MeshError

    try:
        return _run(args)
    except (CliError, MeshError):
        raise
    except ValueError as exc:  # engine errors (bad data, missing ground truth, ...) are the user's to fix
        raise CliError(str(exc)) from exc


def _run(args: argparse.Namespace) -> int:
    view_kind = _check(args)
    from sirf_viewer.scene.export import use_egl_if_headless

    use_egl_if_headless()
    from sirf_viewer.engine.api import viewer
    from sirf_viewer.scene.export import export_png

    a = viewer.load_shape(args.shape_a)
    b = viewer.load_shape(args.shape_b) if args.shape_b else None
    shape = (1, 1)
    if view_kind == "shapes":
        views = _shapes_views(args, a, b)
        shape = (1, len(views))
    else:
        from .match import resolve_dictionary

        dictionary = resolve_dictionary(args.dictionary, "sirf") if args.dictionary else None
        gt = _ground_truth(args, a, b)
        panels = [(args.feature, args.method)] if view_kind == "correspondence" else list(FIG5_PANELS)
        views = []
        for descriptor, method in panels:
            view, errors = _match_view(args, a, b, gt, descriptor, method, dictionary)
            views.append(view)
            if errors is not None:
                print(
                    f"{descriptor} {method}: {float((errors <= args.threshold).mean()):.3f} of "
                    f"{errors.size} matches within {args.threshold:g} of the geodesic diameter"
                )
        if view_kind == "figure5":
            shape = (2, 2)
    width, height = export_png(views, args.out, args.size, scale=args.scale, shape=shape, transparent=args.transparent)
    print(f"wrote {args.out} ({width}x{height})")
    return 0
