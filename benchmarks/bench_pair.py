"""Where one pair's time and memory go: a stage-by-stage table at 5k / 20k / 80k, end to end, vs pyFM.

For a TOSCA 5k pair (default cat0 -> cat1; skipped cleanly when ../shared/data is absent) and
the same pair midpoint-subdivided on the fly (~20k, ~80k vertices; the surface, geodesics and
ground truth at the original vertices are unchanged), this prints:

1. **Stages** (``--stages``): each stage of the refined SI-RF pipeline run *one after the
   other* for both shapes, in a fresh process per size, worker processes on as in ``sirf``:
   load, proxy (meshes above ``MAX_VERTICES``: the decimated copies the rest runs on, as
   ``sirf match`` does), diameter, FPS, eigenpairs, SDF, SI-HKS, AGD, handedness fields, rings, ring
   descriptors, coding, SI-RF, point distances, self-symmetries (sides), raw, spectral,
   refinement, writing. Wall seconds, CPU seconds of the whole process tree (parent + ring
   workers) and its peak summed RSS during the stage (:mod:`_proctree`). In the real run
   stages of the two shapes overlap on two cores, so the sum here is more than the
   end-to-end wall time: the table says where the work is, the next part what a user waits.
   The later stages reuse what the earlier ones cached (as ``match_shapes`` does); "raw",
   "spectral" and "refinement" are ``match_shapes`` calls on those caches, so "spectral"
   includes the mirror test and "refinement" is the refined call's own ``refining`` time.
2. **End to end** (``--cli``): ``sirf match SRC TGT -o MAP --method M`` as a user runs it, in
   a subprocess: wall, CPU and peak summed RSS of its whole tree (start-up included), and the
   accuracy of the written map (fraction within 0.15 of the geodesic diameter and mean error
   at 1000 original source vertices against the 5k ground truth).
3. **pyFM** (``--pyfm``, when ``pyfmaps`` is importable; ``pip install .[bench]``): the same
   pair through pyFM 1.3.x as NOTES.md describes it (WKS descriptors + orientation term +
   ZoomOut, 150 eigenpairs, 35 -> 115 dimensions), one BLAS thread by default, also in a
   subprocess, scored the same way.

Usage::

    python benchmarks/bench_pair.py                       # 5k and 20k, all parts
    python benchmarks/bench_pair.py --sizes 5k,20k,80k --repeat 3 --markdown docs/speed-run.md
    python benchmarks/bench_pair.py --sizes 5k --no-stages --methods raw,spectral,refined

Timings depend on the machine's load: the load average is printed with every table.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))

from _meshes import subdivide_arrays
from _proctree import TreeMonitor, run_measured

SHARED = Path(os.environ.get("SIRF_SHARED", REPO.parent / "shared"))
TOSCA = SHARED / "data" / "tosca_isometric_5k"
LEVELS = {"5k": 0, "20k": 1, "80k": 2}
PYFM_EIGENPAIRS = 150
PYFM_K = 35
PYFM_ZOOMOUT = (16, 5)  # 16 steps of 5: 35 -> 115 dimensions


def load_average() -> str:
    return "load average " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


# ----------------------------------------------------------------------------- meshes


def write_off(path: Path, V: np.ndarray, F: np.ndarray) -> None:
    with open(path, "w") as handle:
        handle.write(f"OFF\n{len(V)} {len(F)} 0\n")
        np.savetxt(handle, V, fmt="%.9g")
        np.savetxt(handle, np.c_[np.full(len(F), 3), F], fmt="%d")


def pair_files(pair: tuple[str, str], level: int, workdir: Path) -> tuple[Path, Path]:
    """The pair's OFF files subdivided ``level`` times (level 0: the shared files themselves)."""
    from sirf_viewer.engine.geometry.mesh import load_mesh

    paths = [TOSCA / "vtx_5k" / f"{name}.off" for name in pair]
    if level == 0:
        return paths[0], paths[1]
    out = []
    for name, path in zip(pair, paths):
        target = workdir / f"{name}_x{4**level}.off"
        if not target.is_file():
            mesh = load_mesh(path)
            if mesh.n_vertices != mesh.n_original:
                raise SystemExit(f"{path}: cleaning removed vertices; pick another pair")
            V, F = mesh.vertices, mesh.faces
            for _ in range(level):
                V, F = subdivide_arrays(V, F)
            write_off(target, V, F)
        out.append(target)
    return out[0], out[1]


# ----------------------------------------------------------------------------- scoring


class Scorer:
    """Scores a map in file vertex ids at 1000 seeded original source vertices (5k ground truth)."""

    def __init__(self, pair: tuple[str, str], n_probe: int = 1000) -> None:
        from scipy.spatial import cKDTree

        from sirf_viewer.engine.api.shape import ShapeAnalysis
        from sirf_viewer.engine.data.datasets import TOSCADataset
        from sirf_viewer.engine.geometry.mesh import load_mesh

        ds = TOSCADataset.open(TOSCA)
        self.base = [load_mesh(ds.mesh_path(name)) for name in pair]
        self.gt = ds.ground_truth(pair[0], pair[1], self.base[0], self.base[1])
        self.target = ShapeAnalysis(self.base[1])
        n = self.base[0].n_vertices
        self.probe = np.sort(np.random.default_rng(0).choice(n, min(n_probe, n), replace=False))
        self.tree = cKDTree(self.base[1].vertices)

    def score(self, src_file: np.ndarray, tgt_file: np.ndarray, target_vertices: np.ndarray) -> dict:
        """``src_file -> tgt_file`` (file ids); ``target_vertices`` are the target file's positions."""
        from sirf_viewer.engine.matching.evaluation import score_matches

        lookup = np.full(int(max(src_file.max(), self.probe.max())) + 1, -1, dtype=np.int64)
        lookup[src_file] = tgt_file
        probe = self.probe[lookup[self.probe] >= 0]
        if probe.size == 0:
            return {"within": float("nan"), "mean_error": float("nan"), "n": 0}
        predicted = self.tree.query(target_vertices[lookup[probe]])[1]
        scored = score_matches(self.target.solver, self.target.diameter, probe, predicted, self.gt)
        return {"within": float(scored["within"]), "mean_error": float(scored["mean_error"]), "n": int(probe.size)}


def read_off_vertices(path: Path) -> np.ndarray:
    from sirf_viewer.engine.geometry.mesh import load_mesh

    mesh = load_mesh(path)
    V = np.empty((mesh.n_original, 3))
    V[mesh.original_ids] = mesh.vertices
    return V


# ----------------------------------------------------------------------------- stages (child process)


class StageClock:
    """Records wall, tree CPU and peak tree RSS of consecutive stages."""

    def __init__(self, monitor: TreeMonitor) -> None:
        self.monitor = monitor
        self.rows: list[dict] = []

    def run(self, name: str, function, *args, **kwargs):
        self.monitor.take_peak()
        cpu, clock = self.monitor.cpu(), time.perf_counter()
        value = function(*args, **kwargs)
        wall = time.perf_counter() - clock
        self.rows.append(
            {"stage": name, "wall": wall, "cpu": self.monitor.cpu() - cpu, "peak_mb": self.monitor.take_peak()}
        )
        return value


def stages_child(src: str, tgt: str, out_map: str, samples: int) -> dict:
    """Runs in a fresh process: every stage in turn, returns the rows and the refined map."""
    from sirf_viewer.cli.match import resolve_dictionary
    from sirf_viewer.engine.matching import pipeline as pl
    from sirf_viewer.engine.features import jobs as agd_jobs
    from sirf_viewer.engine.parallel import pool
    from sirf_viewer.engine.api.shape import ShapeAnalysis
    from sirf_viewer.engine.features.descriptors import DescriptorParams
    from sirf_viewer.engine.features.hks import si_hks
    from sirf_viewer.engine.rings.iso_rings import fill_failed_rings
    from sirf_viewer.engine.features.sdf import sdf_normalized, shape_diameter
    from sirf_viewer.engine.coding.sirf import RECOMMENDED, sirf_features
    from sirf_viewer.engine.coding.sisc import encode

    from sirf_viewer.engine.parallel.threads import single_threaded_blas

    pool.use_processes_by_default()  # as the sirf command
    params = DescriptorParams()
    with TreeMonitor() as monitor, single_threaded_blas():  # as match_shapes
        clock = StageClock(monitor)
        dictionary = clock.run("load", resolve_dictionary, None, "sirf")
        shapes = clock.run("load", lambda: [ShapeAnalysis.from_file(p) for p in (src, tgt)])
        clock.rows[1]["wall"] += clock.rows[0]["wall"]
        clock.rows[1]["cpu"] += clock.rows[0]["cpu"]
        clock.rows[1]["peak_mb"] = max(clock.rows[0]["peak_mb"], clock.rows[1]["peak_mb"])
        del clock.rows[0]
        full = shapes  # above pl.MAX_VERTICES a shape is matched on its decimated copy, as sirf match does
        if any(pl.matched_on_copy(s, pl.MatchOptions()) for s in full):
            proxied = clock.run("proxy", lambda: [pl.matching_shape(s, pl.MatchOptions()) for s in full])
            shapes = [coarse for coarse, _ in proxied]
        else:
            proxied = [(s, None) for s in full]
        each = lambda f: [f(s) for s in shapes]
        clock.run("diameter", each, lambda s: s.diameter)
        counts = pl.sample_counts("refined", samples) if hasattr(pl, "sample_counts") else (samples, samples)
        points = clock.run("FPS", lambda: [pl.feature_points(s, n) for s, n in zip(shapes, counts)])
        eig = clock.run("eigenpairs", each, lambda s: s.eigenpairs(params.n_eigenpairs))
        desc = [np.empty((s.mesh.n_vertices, 8)) for s in shapes]
        clock.run(
            "SDF",
            each,
            lambda s: desc[shapes.index(s)].__setitem__(
                (slice(None), 0),
                sdf_normalized(
                    s.mesh,
                    shape_diameter(s.mesh, n_rays=params.n_rays, cone_degrees=params.cone_degrees, seed=s.seed),
                    params.sdf_normalization,
                ),
            ),
        )
        clock.run(
            "SI-HKS",
            lambda: [
                desc[i].__setitem__(
                    (slice(None), slice(1, 7)), si_hks(*eig[i], n_frequencies=6, include_dc=params.include_dc)
                )
                for i in range(2)
            ],
        )

        def agd(s):
            future = agd_jobs.start_agd_in_worker(
                s.mesh, s.solver.edge_graph, params.agd_sources, s.seed, params.agd_method, params.agd_weighting
            )
            value = None if future is None else agd_jobs.agd_result(future, s.mesh)
            if value is None:
                from sirf_viewer.engine.features.agd import average_geodesic_distance

                value = average_geodesic_distance(
                    s.mesh,
                    s.solver,
                    params.agd_sources,
                    s.seed,
                    method=params.agd_method,
                    weighting=params.agd_weighting,
                )
            desc[shapes.index(s)][:, 7] = value

        clock.run("AGD", each, agd)
        for s, d in zip(shapes, desc):  # what vertex_descriptors() would have cached
            s._cache["descriptors"] = d
        clock.run("handedness fields", each, lambda s: s.handedness())
        clock.run("rings", lambda: [s.rings(p) for s, p in zip(shapes, points)])
        rds = clock.run(
            "ring descriptors", lambda: [fill_failed_rings(s.ring_descriptors(p))[0] for s, p in zip(shapes, points)]
        )
        coding = {"wall": 0.0, "cpu": 0.0, "peak_mb": 0.0}
        feature_rows = {"wall": 0.0, "cpu": 0.0, "peak_mb": 0.0}
        feats = []
        for s, p, rd in zip(shapes, points, rds):
            bad = ~np.isfinite(rd).all(axis=(1, 2, 3))
            rd = np.where(bad[:, None, None, None], 0.0, rd)
            blocks = []
            for start in range(0, rd.shape[0], pl.CODING_CHUNK):
                part = rd[start : start + pl.CODING_CHUNK]
                codes = clock.run("coding", encode, dictionary, part)
                blocks.append(
                    clock.run("SI-RF", sirf_features, codes, RECOMMENDED, dictionary=dictionary, ring_descriptors=part)
                )
                del codes
                for row, total in ((clock.rows[-2], coding), (clock.rows[-1], feature_rows)):
                    total["wall"] += row["wall"]
                    total["cpu"] += row["cpu"]
                    total["peak_mb"] = max(total["peak_mb"], row["peak_mb"])
                del clock.rows[-2:]
            f = np.concatenate(blocks)
            hand = np.asarray(s.handedness())[p]
            hand = hand * (pl.HANDEDNESS_WEIGHT / np.sqrt(hand.shape[1]))
            f = np.concatenate([f, hand.astype(np.float32)], axis=1)
            f[bad] = np.nan
            key = pl._feature_key("sirf", p, dictionary, None, None, pl.HANDEDNESS_WEIGHT)
            s.memo("sirf", key, lambda f=f: f)  # what sirf_features_at() would have kept
            feats.append(f)
        clock.rows.append({"stage": "coding", **coding})
        clock.rows.append({"stage": "SI-RF", **feature_rows})
        clock.run("point distances", lambda: [s.point_distances(p) for s, p in zip(shapes, points)])
        from sirf_viewer.engine.matching.correspondence import SpectralParams, turning_sense

        def symmetry(i):
            s, p = shapes[i], points[i]
            turn = turning_sense(s.mesh.vertices, s.mesh.faces, pl._orientation_scalar(s), p)
            key = pl._feature_key("sirf", p, dictionary, None, None, pl.HANDEDNESS_WEIGHT)
            return pl._shape_symmetry(
                s,
                key,
                feats[i],
                pl._handedness_columns("sirf", pl.HANDEDNESS_WEIGHT),
                s.point_distances(p),
                turn,
                SpectralParams(n_candidates=10, sigma=0.05),
                0,
            )

        clock.run("self-symmetries (sides)", lambda: [symmetry(i) for i in range(2)])
        results = {}
        for method in ("raw", "spectral", "refined"):
            sizes = (
                {"n_samples": samples}
                if method == "refined"
                else {"n_samples": counts[0], "n_target_samples": counts[1]}
            )
            results[method] = clock.run(
                method if method != "refined" else "refinement",
                pl.match_shapes,
                shapes[0],
                shapes[1],
                pl.MatchOptions(method=method, **sizes),
                dictionary=dictionary,
            )
        refined_row = clock.rows[-1]
        spectral_wall = clock.rows[-2]["wall"]
        refined_row["note"] = (
            f"refined call {refined_row['wall']:.2f} s, its refining "
            f"{results['refined'].timings.get('refining', float('nan')):.2f} s"
        )
        share = results["refined"].timings.get("refining", refined_row["wall"]) / max(refined_row["wall"], 1e-9)
        refined_row["wall"] *= share
        refined_row["cpu"] *= share
        del spectral_wall
        result = results["refined"]

        def write():
            (_, proxy_src), (_, proxy_tgt) = proxied
            dense = np.asarray(result.target_vertices)  # every vertex of the (copy of the) source
            tgt = pl._full_dense_map(full[0], proxy_src, full[1], proxy_tgt, dense)  # as sirf match lifts it
            src_file, tgt_file = full[0].mesh.original_ids, full[1].mesh.original_ids[tgt]
            np.savetxt(out_map, np.column_stack([src_file, tgt_file]), fmt="%d")

        clock.run("writing", write)
        total_peak = max(r["peak_mb"] for r in clock.rows)
    return {
        "rows": clock.rows,
        "peak_mb": total_peak,
        "n_vertices": [s.mesh.n_vertices for s in full],
        "matched_on": [s.mesh.n_vertices for s in shapes],
        "n_points": list(counts),
        "timings": {m: r.timings for m, r in results.items()},
    }


# ----------------------------------------------------------------------------- pyFM (child process)


def pyfm_child(src: str, tgt: str, out_map: str) -> dict:
    """pyFM 1.3.x on the pair; writes ``src_vertex tgt_vertex`` for every source vertex."""
    from pyFM.functional import FunctionalMapping
    from pyFM.mesh import TriMesh

    clock = time.perf_counter()
    source = TriMesh.load(src, area_normalize=True, center=True)
    target = TriMesh.load(tgt, area_normalize=True, center=True)
    # mesh1 = target, mesh2 = source: get_p2p gives each mesh2 (source) vertex its mesh1 (target) vertex
    model = FunctionalMapping(target, source)
    model.preprocess(n_descr=100, descr_type="WKS", subsample_step=5, k_process=PYFM_EIGENPAIRS)
    model.fit(K=(PYFM_K, PYFM_K), w_descr=1.0, w_lap=1e-2, w_dcomm=1e-1, w_orient=1e-1)
    refined = model.zoomout_refine(nit=PYFM_ZOOMOUT[0], step=PYFM_ZOOMOUT[1])
    p2p = np.asarray(model.get_p2p(FM=refined), dtype=np.int64)
    np.savetxt(out_map, np.column_stack([np.arange(p2p.size), p2p]), fmt="%d")
    return {"seconds": time.perf_counter() - clock}


# ----------------------------------------------------------------------------- parent


def child_command(*args: str) -> list[str]:
    return [sys.executable, str(Path(__file__).resolve()), *args]


def child_env(blas_threads: Optional[int] = None, code: Optional[str] = None) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(code or REPO) + os.pathsep + env.get("PYTHONPATH", "")
    if blas_threads:
        for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            env[name] = str(blas_threads)
    return env


def sirf_command() -> list[str]:
    return [sys.executable, "-c", "import sys; from sirf_viewer.cli import main; sys.exit(main())"]


def matched_on(figures: dict) -> str:
    """ ", matched on decimated copies of a / b" when the stages ran on proxies (above MAX_VERTICES)."""
    coarse = figures.get("matched_on", figures["n_vertices"])
    if coarse == figures["n_vertices"]:
        return ""
    return f", matched on decimated copies of {coarse[0]} / {coarse[1]}"


def print_stage_table(size: str, figures: dict, e2e_refined: Optional[dict]) -> list[str]:
    rows = figures["rows"]
    lines = [
        f"### {size}: stages one after the other ({figures['n_vertices'][0]} / {figures['n_vertices'][1]} "
        f"vertices{matched_on(figures)}, {figures['n_points'][0]} / {figures['n_points'][1]} FPS points as refined matching "
        f"samples them; {figures['load']})",
        "",
        "| stage (both shapes) | wall s | CPU s (tree) | peak MB (tree) |",
        "|---|---|---|---|",
    ]
    for r in rows:
        note = f" ({r['note']})" if r.get("note") else ""
        lines.append(f"| {r['stage']}{note} | {r['wall']:.2f} | {r['cpu']:.2f} | {r['peak_mb']:.0f} |")
    lines.append(
        f"| **sum** | **{sum(r['wall'] for r in rows):.2f}** | **{sum(r['cpu'] for r in rows):.2f}** | "
        f"**{figures['peak_mb']:.0f}** |"
    )
    lines.append("")
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="5k,20k", help="comma list of 5k, 20k, 80k (default 5k,20k)")
    parser.add_argument(
        "--pair",
        nargs=2,
        default=("cat0", "cat1"),
        metavar=("SRC", "TGT"),
        help="TOSCA 5k shape names (default cat0 cat1)",
    )
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--methods", default="refined", help="end-to-end sirf match methods (comma list)")
    parser.add_argument("--repeat", type=int, default=1, help="end-to-end runs per method (and of pyFM)")
    parser.add_argument("--no-stages", dest="stages", action="store_false")
    parser.add_argument("--no-cli", dest="cli", action="store_false")
    parser.add_argument("--no-pyfm", dest="pyfm", action="store_false")
    parser.add_argument("--pyfm-threads", type=int, default=1, help="BLAS threads for pyFM (default 1)")
    parser.add_argument("--sirf-args", default="", help="extra arguments for sirf match (e.g. '--cache DIR')")
    parser.add_argument(
        "--code",
        action="append",
        default=[],
        metavar="DIR",
        help="also run the end-to-end sirf match with this checkout's sirf_viewer (e.g. an older "
        "release unpacked with git archive), alternating with this one; repeatable",
    )
    parser.add_argument("--workdir", default=None, help="where subdivided meshes and maps go (default: a temp dir)")
    parser.add_argument("--markdown", default=None, help="also append the tables to this file")
    parser.add_argument("--_stages", nargs=4, help=argparse.SUPPRESS)
    parser.add_argument("--_pyfm", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args._stages:
        src, tgt, out_map, samples = args._stages
        print("JSON " + json.dumps(stages_child(src, tgt, out_map, int(samples))))
        return 0
    if args._pyfm:
        print("JSON " + json.dumps(pyfm_child(*args._pyfm)))
        return 0
    if not (TOSCA / "vtx_5k").is_dir():
        print(f"skipped: no TOSCA data at {TOSCA}", file=sys.stderr)
        return 0
    try:
        import pyFM  # noqa: F401

        have_pyfm = True
    except ImportError:
        have_pyfm = False
    sizes = [s.strip() for s in args.sizes.split(",") if s.strip()]
    bad = [s for s in sizes if s not in LEVELS]
    if bad:
        parser.error(f"unknown size {bad[0]!r} (use 5k, 20k, 80k)")
    work = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="sirf-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    scorer = Scorer(tuple(args.pair))
    out: list[str] = [
        f"## bench_pair.py {' '.join(args.pair)} {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}",
        "",
        f"`python benchmarks/bench_pair.py {' '.join(sys.argv[1:])}`",
        "",
    ]

    def emit(lines: list[str]) -> None:
        print("\n".join(lines), flush=True)
        out.extend(lines)

    for size in sizes:
        src, tgt = pair_files(tuple(args.pair), LEVELS[size], work)
        target_positions = read_off_vertices(tgt)
        if args.stages:
            load = load_average()
            run = run_measured(
                child_command("--_stages", str(src), str(tgt), str(work / f"stages_{size}.txt"), str(args.samples)),
                env=child_env(),
            )
            if run.returncode != 0:
                print(run.stderr, file=sys.stderr)
                return 1
            figures = json.loads(run.stdout.split("JSON ", 1)[1])
            figures["load"] = load
            emit(print_stage_table(size, figures, None))
        summary = [
            f"### {size}: end to end, whole process tree ({load_average()} at the start)",
            "",
            "| run | wall s | CPU s | peak MB (RSS sum) | peak MB (PSS sum) | within 0.15 | mean error |",
            "|---|---|---|---|---|---|---|",
        ]
        if args.cli:
            for method in args.methods.split(","):
                for k in range(args.repeat):
                    for code in [None] + args.code:
                        label = "" if code is None else f" [{code}]"
                        out_map = work / f"map_{size}_{method}.txt"
                        command = sirf_command() + [
                            "match",
                            str(src),
                            str(tgt),
                            "-o",
                            str(out_map),
                            "--method",
                            method,
                            "--samples",
                            str(args.samples),
                        ]
                        command += args.sirf_args.split() if code is None else []
                        # from the work folder: `python -c` puts the current folder first on sys.path
                        run = run_measured(command, env=child_env(code=code), cwd=str(work))
                        if run.returncode != 0:
                            print(run.stderr, file=sys.stderr)
                            return 1
                        pairs = np.loadtxt(out_map, dtype=np.int64).reshape(-1, 2)
                        acc = scorer.score(pairs[:, 0], pairs[:, 1], target_positions)
                        summary.append(
                            f"| sirf match --method {method}{label} (run {k + 1}) | {run.wall:.2f} | {run.cpu:.2f} | "
                            f"{run.peak_mb:.0f} | {run.peak_pss_mb:.0f} | {acc['within']:.3f} | {acc['mean_error']:.4f} |"
                        )
                        print(summary[-1], "  ", run.stdout.strip().splitlines()[-1][-160:], flush=True)
        if args.pyfm and have_pyfm:
            for k in range(args.repeat):
                out_map = work / f"map_{size}_pyfm.txt"
                run = run_measured(
                    child_command("--_pyfm", str(src), str(tgt), str(out_map)), env=child_env(args.pyfm_threads)
                )
                if run.returncode != 0:
                    print(run.stderr[-2000:], file=sys.stderr)
                    summary.append(f"| pyFM (run {k + 1}) | failed | | | | | |")
                    continue
                pairs = np.loadtxt(out_map, dtype=np.int64).reshape(-1, 2)
                acc = scorer.score(pairs[:, 0], pairs[:, 1], target_positions)
                summary.append(
                    f"| pyFM WKS + orientation + ZoomOut, {args.pyfm_threads} BLAS thread(s) (run {k + 1}) "
                    f"| {run.wall:.2f} | {run.cpu:.2f} | {run.peak_mb:.0f} | {run.peak_pss_mb:.0f} | {acc['within']:.3f} | "
                    f"{acc['mean_error']:.4f} |"
                )
                print(summary[-1], flush=True)
        elif args.pyfm:
            summary.append("| pyFM | not installed (pip install .[bench]) | | | | | |")
        if len(summary) > 4:
            emit(summary + [""])
    if args.markdown:
        with open(args.markdown, "a") as handle:
            handle.write("\n".join(out) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
