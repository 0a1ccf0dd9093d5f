"""Speed and behaviour of farthest point sampling and iso-geodesic rings.

Prints: FPS of 1000 points on a 5k TOSCA mesh; rings at 1000 FPS points on 5k and 20k;
interpolating 8 per-vertex values on them; ring status counts on several TOSCA shapes; the
rings of one clicked vertex on an ~80k mesh, cold (per-mesh structures built first, shown
separately) and warm. Times are wall clock (perf_counter) and CPU (process_time); on a shared
machine the CPU column is the more reliable one.

With ``--processes`` it prints instead serial against worker processes
(:mod:`sirf_viewer.engine.parallel.pool`): the pool's start-up; the rings of a few centres with a
warm pool (where processes start to pay off); rings at 1000 FPS points on 5k and 20k; and two
shapes at once in two threads, as ``engine.pipeline._both_shapes`` runs a pair. Each figure is
the median of ``--repeats`` runs; CPU is the parent's ``process_time`` plus the workers'
(``parallel.pool.worker_cpu_seconds``). Parallel results are checked bit-identical to serial.

With ``--compare OLD_CHECKOUT`` it prints instead the serial cost per point of this checkout's
ring code against another checkout's (``git archive`` of an older commit, say), run alternately
in fresh subprocesses (``PYTHONPATH`` = the checkout) so that both see the same load: ms of CPU
(``process_time``) and of wall clock per point, for ``--points`` FPS centres of each
``--meshes`` entry (TOSCA names or .off paths), ``--rounds`` rounds of old then new, each
round the best of ``--repeats`` runs; and whether the two RingSets are bit-identical (every
array's bytes).

Usage::

    python benchmarks/bench_rings.py [--shapes cat0 david0 ...] [--skip-20k]
    python benchmarks/bench_rings.py --processes [N] [--repeats 3] [--skip-20k] [--skip-scan]
    python benchmarks/bench_rings.py --compare /tmp/old [--points 300] [--rounds 3] [--meshes cat0 michael13 ...]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _meshes import subdivided_mesh, tosca_path

from sirf_viewer.engine.geometry.geodesic import GeodesicSolver, geodesic_diameter
from sirf_viewer.engine.geometry.mesh import load_mesh
from sirf_viewer.engine.parallel import pool
from sirf_viewer.engine.geometry.patch import patch_index
from sirf_viewer.engine.rings import RingParams, RingStatus, compute_rings, compute_rings_parallel
from sirf_viewer.engine.geometry.sampling import farthest_point_sampling

PARAMS = RingParams()


def timed(label: str, fn, *args, **kwargs):
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn(*args, **kwargs)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    print(f"  {label:<52s} {wall:8.3f} s wall {cpu:8.3f} s cpu", flush=True)
    return out


def alignment(mesh, rings) -> str:
    """Angle between sample k of the first and of the last ring, in the centre's tangent plane.

    Only points whose rings all project to loops around the centre count (elsewhere the
    surface is too curved for a projected angle to mean anything); median and 95th percentile
    over those points and all samples.
    """
    from sirf_viewer.engine.geometry.patch import center_frame

    index = patch_index(mesh)
    gaps, first, used = [], [], 0
    for k in np.flatnonzero(rings.ok):
        e1, e2, _ = center_frame(mesh, index, int(rings.centers[k]))
        rel = rings.positions[k] - mesh.vertices[rings.centers[k]]
        angle = np.arctan2(rel @ e2, rel @ e1)  # (Nr, Ns)
        turns = np.angle(np.exp(1j * (np.roll(angle, -1, axis=1) - angle))).sum(axis=1) / (2 * np.pi)
        if not np.allclose(turns, 1.0):
            continue
        used += 1
        gaps.append(np.abs(np.angle(np.exp(1j * (angle[0] - angle[-1])))))
        first.append(gaps[-1][0])
    gaps, first = np.degrees(np.concatenate(gaps)), np.degrees(first)
    return (
        f"ring 1 vs ring {rings.radii.size}, {used} of {int(rings.ok.sum())} valid points: "
        f"start sample median {np.median(first):.1f} deg, 95% {np.quantile(first, 0.95):.1f} deg; "
        f"all samples median {np.median(gaps):.1f} deg, 95% {np.quantile(gaps, 0.95):.1f} deg"
    )


def status_counts(rings) -> str:
    return ", ".join(f"{s.name} {int((rings.status == s).sum())}" for s in RingStatus)


def rings_block(name: str, mesh, values: bool = True) -> None:
    print(f"{name}: {mesh.n_vertices} vertices", flush=True)
    solver = GeodesicSolver(mesh)
    graph = timed("edge graph", lambda: solver.edge_graph)
    radius = PARAMS.radius_fraction * timed("geodesic diameter (heat, 3 sweeps)", geodesic_diameter, solver)
    points = timed("FPS 1000 points", farthest_point_sampling, mesh, 1000, graph=graph)
    timed("per-mesh ring structures (patch_index)", patch_index, mesh, graph)
    rings = timed("rings at 1000 points", compute_rings, mesh, points, radius, PARAMS, graph=graph)
    if values:
        rng = np.random.default_rng(0)
        per_vertex = rng.normal(size=(mesh.n_vertices, 8))
        timed("interpolate 8 per-vertex values", rings.interpolate, mesh.faces, per_vertex)
    print(f"  status: {status_counts(rings)}", flush=True)
    print(f"  alignment, tangent-plane angle gap {alignment(mesh, rings)}", flush=True)


def click_block(mesh) -> None:
    print(f"one click on {mesh.n_vertices} vertices", flush=True)
    solver = GeodesicSolver(mesh)
    graph = timed("cold: edge graph", lambda: solver.edge_graph)
    radius = PARAMS.radius_fraction * timed("cold: geodesic diameter (once per mesh)", geodesic_diameter, solver)
    timed("cold: patch_index (edge tables)", patch_index, mesh, graph)
    rng = np.random.default_rng(1)
    clicks = rng.integers(mesh.n_vertices, size=21)
    timed("first click: rings of 1 vertex", compute_rings, mesh, clicks[:1], radius, PARAMS, graph=graph)
    wall, cpu = [], []
    for c in clicks[1:]:
        w, p = time.perf_counter(), time.process_time()
        compute_rings(mesh, [int(c)], radius, PARAMS, graph=graph)
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - p)
    print(
        f"  {'warm click: rings of 1 vertex (median of 20)':<52s} {np.median(wall):8.3f} s wall "
        f"{np.median(cpu):8.3f} s cpu (max {max(wall):.3f} s wall)",
        flush=True,
    )


# ------------------------------------------------------------------ --processes


def _clock():
    """(wall, parent CPU + workers' CPU) now."""
    return time.perf_counter(), time.process_time() + pool.worker_cpu_seconds()


def _median_run(fn, repeats: int):
    """(result of the last run, median wall s, median CPU s) over ``repeats`` runs of ``fn()``."""
    walls, cpus, out = [], [], None
    for _ in range(repeats):
        w, c = _clock()
        out = fn()
        w2, c2 = _clock()
        walls.append(w2 - w)
        cpus.append(c2 - c)
    return out, float(np.median(walls)), float(np.median(cpus))


def _same(a, b) -> bool:
    return all(
        getattr(a, k).dtype == getattr(b, k).dtype
        and getattr(a, k).shape == getattr(b, k).shape
        and getattr(a, k).tobytes() == getattr(b, k).tobytes()
        for k in ("centers", "radii", "positions", "faces", "barycentric", "status")
    )


def _prepared(mesh):
    solver = GeodesicSolver(mesh)
    graph = solver.edge_graph
    radius = PARAMS.radius_fraction * geodesic_diameter(solver)
    points = farthest_point_sampling(mesh, 1000, graph=graph)
    return mesh, graph, radius, points


def _line(label: str, serial: tuple, parallel: tuple, same: bool) -> None:
    print(
        f"  {label:<34s} serial {serial[0]:7.3f} s wall {serial[1]:7.3f} s cpu | parallel "
        f"{parallel[0]:7.3f} s wall {parallel[1]:7.3f} s cpu | x{serial[0] / parallel[0]:4.2f} wall"
        f"{'' if same else '  RESULTS DIFFER'}",
        flush=True,
    )


def processes_block(processes: int, repeats: int, skip_20k: bool, scan: bool = True) -> None:
    print(
        f"rings in {processes} worker processes vs serial, median of {repeats} "
        f"(machine shared with other jobs: wall times are under contention)",
        flush=True,
    )
    cat0, cat1 = _prepared(load_mesh(tosca_path("cat0"))), _prepared(load_mesh(tosca_path("cat1")))
    pool.shutdown_pool()
    w, c = _clock()
    compute_rings_parallel(cat0[0], cat0[3][:processes], cat0[2], PARAMS, graph=cat0[1], processes=processes)
    w2, c2 = _clock()
    print(f"  {'pool start-up + first call (2 pts)':<34s} {w2 - w:7.3f} s wall", flush=True)
    mesh, graph, radius, points = cat0
    for n in (10, 50, 100, 200, 400) if scan else ():
        serial = _median_run(lambda: compute_rings(mesh, points[:n], radius, PARAMS, graph=graph, processes=1), repeats)
        par = _median_run(
            lambda: compute_rings_parallel(mesh, points[:n], radius, PARAMS, graph=graph, processes=processes), repeats
        )
        _line(f"5k, {n} centres (warm pool)", serial[1:], par[1:], _same(serial[0], par[0]))
    pairs = [("5k", cat0, cat1)]
    if not skip_20k:
        pairs.append(
            (
                "20k",
                _prepared(subdivided_mesh(tosca_path("cat0"), 20000)),
                _prepared(subdivided_mesh(tosca_path("cat1"), 20000)),
            )
        )
    for size, first, second in pairs:
        mesh, graph, radius, points = first
        serial = _median_run(lambda: compute_rings(mesh, points, radius, PARAMS, graph=graph, processes=1), repeats)
        par = _median_run(
            lambda: compute_rings(mesh, points, radius, PARAMS, graph=graph, processes=processes), repeats
        )
        _line(f"{size}, 1000 centres, one shape", serial[1:], par[1:], _same(serial[0], par[0]))
        serial = _median_run(lambda: _two_shapes(first, second, 1), repeats)
        par = _median_run(lambda: _two_shapes(first, second, processes), repeats)
        same = _same(serial[0][0], par[0][0]) and _same(serial[0][1], par[0][1])
        _line(f"{size}, 1000 centres, 2 shapes 2 threads", serial[1:], par[1:], same)


def _two_shapes(first, second, processes: int):
    """Rings of two shapes at once in two threads, as ``engine.pipeline._both_shapes`` runs a pair."""
    from concurrent.futures import ThreadPoolExecutor

    def one(shape):
        mesh, graph, radius, points = shape
        return compute_rings(mesh, points, radius, PARAMS, graph=graph, processes=processes)

    with ThreadPoolExecutor(max_workers=2, thread_name_prefix="sirf-shape") as executor:
        futures = [executor.submit(one, first), executor.submit(one, second)]
        return futures[0].result(), futures[1].result()


# ------------------------------------------------------------------ --compare

_RING_ARRAYS = ("centers", "radii", "positions", "faces", "barycentric", "status")


def _mesh_path(name: str) -> str:
    return name if name.endswith(".off") else str(tosca_path(name))


def time_rings_child(path: str, n_points: int, repeats: int) -> dict:
    """Serial rings at ``n_points`` FPS centres of ``path`` with the code on ``sys.path``: best-of
    CPU and wall seconds (the per-mesh tables warmed first) and a digest of every RingSet array."""
    mesh = load_mesh(path)
    solver = GeodesicSolver(mesh)
    graph = solver.edge_graph
    radius = PARAMS.radius_fraction * geodesic_diameter(solver)
    points = farthest_point_sampling(mesh, n_points, graph=graph)
    compute_rings(mesh, points[:5], radius, PARAMS, graph=graph, processes=1)  # tables, imports
    best_cpu = best_wall = np.inf
    rings = None
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        rings = compute_rings(mesh, points, radius, PARAMS, graph=graph, processes=1)
        best_wall = min(best_wall, time.perf_counter() - wall)
        best_cpu = min(best_cpu, time.process_time() - cpu)
    digest = hashlib.sha256()
    for key in _RING_ARRAYS:
        array = np.ascontiguousarray(getattr(rings, key))
        digest.update(f"{key}{array.dtype}{array.shape}".encode())
        digest.update(array.tobytes())
    return {"cpu": best_cpu, "wall": best_wall, "n": int(points.size), "digest": digest.hexdigest()}


def _run_child(code: Path, path: str, n_points: int, repeats: int) -> dict:
    env = dict(os.environ, PYTHONPATH=str(code), SIRF_RING_PROCESSES="1")
    command = [sys.executable, str(Path(__file__).resolve()), "--child", path, str(n_points), str(repeats)]
    out = subprocess.run(command, env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _load() -> str:
    try:
        return "load %.2f %.2f %.2f" % os.getloadavg()
    except OSError:
        return "load n/a"


def compare_block(old: Path, meshes: list[str], n_points: int, rounds: int, repeats: int) -> None:
    new = Path(__file__).resolve().parents[1]
    print(f"serial rings, ms per point (best of {repeats} per run), old = {old}, new = {new}", flush=True)
    for name in meshes:
        path = _mesh_path(name)
        rows = {"old": [], "new": []}
        digests = set()
        for r in range(rounds):
            for label, code in (("old", old), ("new", new)):
                res = _run_child(code, path, n_points, repeats)
                rows[label].append(res)
                digests.add((label, res["digest"]))
                ms = 1000.0 / res["n"]
                print(
                    f"  {name:<12s} round {r + 1} {label}: {res['cpu'] * ms:6.3f} ms CPU {res['wall'] * ms:6.3f} ms wall"
                    f" per point ({res['n']} points; {_load()})",
                    flush=True,
                )
        same = len({d for _, d in digests}) == 1
        for stat in (np.median, np.min):
            cpu = {k: float(stat([x["cpu"] for x in v])) * 1000.0 / v[0]["n"] for k, v in rows.items()}
            wall = {k: float(stat([x["wall"] for x in v])) * 1000.0 / v[0]["n"] for k, v in rows.items()}
            print(
                f"  {name:<12s} {stat.__name__} old {cpu['old']:.3f} ms CPU ({wall['old']:.3f} wall), new "
                f"{cpu['new']:.3f} ms CPU ({wall['new']:.3f} wall): {100 * (cpu['new'] / cpu['old'] - 1):+.1f}% CPU",
                flush=True,
            )
        print(f"  {name:<12s} RingSets {'bit-identical' if same else 'DIFFER'} (old and new, every run)", flush=True)


def main() -> None:
    if len(sys.argv) == 5 and sys.argv[1] == "--child":
        print(json.dumps(time_rings_child(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))))
        return
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shapes", nargs="*", default=["cat0", "david0", "horse0", "michael0", "wolf0", "centaur0"])
    parser.add_argument("--skip-20k", action="store_true")
    parser.add_argument(
        "--processes",
        nargs="?",
        type=int,
        const=0,
        default=None,
        help="compare serial with N worker processes (default: all cores)",
    )
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--skip-scan", action="store_true", help="with --processes: only the 1000-point runs")
    parser.add_argument("--compare", type=Path, help="time this checkout's serial rings against another checkout's")
    parser.add_argument(
        "--meshes", nargs="*", default=["cat0", "michael13"], help="with --compare: TOSCA names or .off"
    )
    parser.add_argument("--points", type=int, default=300, help="with --compare: FPS centres per mesh")
    parser.add_argument("--rounds", type=int, default=3, help="with --compare: old/new alternations")
    args = parser.parse_args()
    if args.compare is not None:
        compare_block(args.compare.resolve(), args.meshes, args.points, args.rounds, args.repeats)
        return
    if args.processes is not None:
        processes_block(
            args.processes or pool.default_processes(), args.repeats, args.skip_20k, scan=not args.skip_scan
        )
        return
    base = tosca_path("cat0")
    rings_block("cat0 (5k)", load_mesh(base))
    if not args.skip_20k:
        rings_block("cat0 subdivided (~20k)", subdivided_mesh(base, 20000))
    print("ring status on TOSCA shapes (1000 FPS points, r = 0.08 diameter)")
    for name in args.shapes:
        mesh = load_mesh(tosca_path(name))
        solver = GeodesicSolver(mesh)
        radius = PARAMS.radius_fraction * geodesic_diameter(solver)
        points = farthest_point_sampling(mesh, 1000, graph=solver.edge_graph)
        rings = compute_rings(mesh, points, radius, PARAMS, graph=solver.edge_graph)
        print(f"  {name:<10s} {status_counts(rings)}", flush=True)
    click_block(subdivided_mesh(base, 80000))


if __name__ == "__main__":
    main()
