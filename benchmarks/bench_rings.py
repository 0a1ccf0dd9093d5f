"""Speed and behaviour of farthest point sampling and iso-geodesic rings.

Prints: FPS of 1000 points on a 5k TOSCA mesh; rings at 1000 FPS points on 5k and 20k;
interpolating 8 per-vertex values on them; ring status counts on several TOSCA shapes; the
rings of one clicked vertex on an ~80k mesh, cold (per-mesh structures built first, shown
separately) and warm. Times are wall clock (perf_counter) and CPU (process_time); on a shared
machine the CPU column is the more reliable one.

Usage::

    python benchmarks/bench_rings.py [--shapes cat0 david0 ...] [--skip-20k]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _meshes import subdivided_mesh, tosca_path  # noqa: E402

from sirf_viewer.engine.geodesic import GeodesicSolver, geodesic_diameter  # noqa: E402
from sirf_viewer.engine.mesh import load_mesh  # noqa: E402
from sirf_viewer.engine.patch import patch_index  # noqa: E402
from sirf_viewer.engine.rings import RingParams, RingStatus, compute_rings  # noqa: E402
from sirf_viewer.engine.sampling import farthest_point_sampling  # noqa: E402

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
    from sirf_viewer.engine.patch import center_frame

    index = patch_index(mesh)
    gaps, first, used = [], [], 0
    for k in np.flatnonzero(rings.ok):
        e1, e2, _ = center_frame(mesh, index, int(rings.centers[k]))
        rel = rings.positions[k] - mesh.vertices[rings.centers[k]]
        angle = np.arctan2(rel @ e2, rel @ e1)                               # (Nr, Ns)
        turns = np.angle(np.exp(1j * (np.roll(angle, -1, axis=1) - angle))).sum(axis=1) / (2 * np.pi)
        if not np.allclose(turns, 1.0):
            continue
        used += 1
        gaps.append(np.abs(np.angle(np.exp(1j * (angle[0] - angle[-1])))))
        first.append(gaps[-1][0])
    gaps, first = np.degrees(np.concatenate(gaps)), np.degrees(first)
    return (f"ring 1 vs ring {rings.radii.size}, {used} of {int(rings.ok.sum())} valid points: "
            f"start sample median {np.median(first):.1f} deg, 95% {np.quantile(first, 0.95):.1f} deg; "
            f"all samples median {np.median(gaps):.1f} deg, 95% {np.quantile(gaps, 0.95):.1f} deg")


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
    index = timed("cold: patch_index (edge tables)", patch_index, mesh, graph)
    timed("cold: geodesic tracer (first use)", index.tracer, mesh)
    rng = np.random.default_rng(1)
    clicks = rng.integers(mesh.n_vertices, size=21)
    timed("first click: rings of 1 vertex", compute_rings, mesh, clicks[:1], radius, PARAMS, graph=graph)
    wall, cpu = [], []
    for c in clicks[1:]:
        w, p = time.perf_counter(), time.process_time()
        compute_rings(mesh, [int(c)], radius, PARAMS, graph=graph)
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - p)
    print(f"  {'warm click: rings of 1 vertex (median of 20)':<52s} {np.median(wall):8.3f} s wall "
          f"{np.median(cpu):8.3f} s cpu (max {max(wall):.3f} s wall)", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shapes", nargs="*", default=["cat0", "david0", "horse0", "michael0", "wolf0", "centaur0"])
    parser.add_argument("--skip-20k", action="store_true")
    args = parser.parse_args()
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
