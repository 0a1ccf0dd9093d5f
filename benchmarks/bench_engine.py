"""Per-stage time and peak memory of the engine foundation (issue 2's table).

For a 5k-vertex TOSCA mesh and the same mesh subdivided to ~20k and ~80k vertices:
load, FPS of 1000 points, 100 eigenpairs, SI-HKS, SDF, AGD, rings at 1000 points,
ring descriptors (interpolation), and the rings of one clicked vertex (cold = first
click, including the per-mesh edge graph; warm = later clicks).

Each mesh size runs in its own process so that the peak resident memory
(``ru_maxrss``, native allocations of potpourri3d/embree included) belongs to that
size alone. Per-stage ``tracemalloc`` was dropped: tracing every numpy allocation
doubled the time of the ring stage.

Usage::

    python benchmarks/bench_engine.py [--mesh PATH] [--sizes 5k 20k 80k]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
DEFAULT_MESH = HERE.parents[1] / "shared" / "data" / "tosca_isometric_5k" / "vtx_5k" / "cat0.off"


class Stages:
    """Collects (stage, wall seconds, CPU seconds) rows."""

    def __init__(self) -> None:
        self.rows: list[tuple[str, float, float]] = []

    def run(self, name, fn, *args, **kwargs):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn(*args, **kwargs)
        self.rows.append((name, time.perf_counter() - t0, time.process_time() - c0))
        return out


def measure(mesh_path: str, size: str) -> dict:
    from _meshes import subdivided_mesh  # benchmarks/_meshes.py
    from sirf_viewer.engine.features.agd import average_geodesic_distance
    from sirf_viewer.engine.api.shape import ShapeAnalysis
    from sirf_viewer.engine.geometry.geodesic import GeodesicSolver, edge_graph
    from sirf_viewer.engine.features.hks import eigenpairs, si_hks
    from sirf_viewer.engine.geometry.mesh import load_mesh
    from sirf_viewer.engine.rings.iso_rings import RingParams, compute_rings
    from sirf_viewer.engine.geometry.sampling import farthest_point_sampling
    from sirf_viewer.engine.features.sdf import shape_diameter

    st = Stages()
    if size == "5k":
        mesh = st.run("load", load_mesh, mesh_path)
    else:
        target = {"20k": 20000, "80k": 80000}[size]
        mesh = st.run("load + subdivide", subdivided_mesh, mesh_path, target)
    shape = ShapeAnalysis(mesh)
    graph = st.run("edge graph", edge_graph, mesh)
    shape.solver._graph = graph
    diameter = st.run("geodesic diameter", lambda: shape.diameter)
    centers = st.run("FPS 1000 points", farthest_point_sampling, mesh, 1000, seed=0, graph=graph)
    evals, evecs = st.run("100 eigenpairs", eigenpairs, mesh, k=100)
    hks = st.run("SI-HKS", si_hks, evals, evecs)
    sdf = st.run("SDF", shape_diameter, mesh)
    agd = st.run("AGD", average_geodesic_distance, mesh, solver=shape.solver)
    values = np.column_stack([sdf, hks, agd])
    radius = RingParams().radius_fraction * diameter
    rings = st.run("rings at 1000 points", compute_rings, mesh, centers, radius, graph=graph)
    st.run("ring descriptors (interpolate 8 values)", rings.interpolate, mesh.faces, values)
    # one clicked vertex, as the app does it (the edge graph is built once per mesh)
    cold = GeodesicSolver(mesh)
    st.run("click: edge graph (once per mesh)", lambda: cold.edge_graph)
    st.run("click: rings of 1 vertex (first)", compute_rings, mesh, centers[:1], radius, graph=cold.edge_graph)
    clicks = []
    for c in centers[1:21]:
        t0, c0 = time.perf_counter(), time.process_time()
        compute_rings(mesh, np.array([c]), radius, graph=cold.edge_graph)
        clicks.append((time.perf_counter() - t0, time.process_time() - c0))
    wall, cpu = np.median(np.array(clicks), axis=0)
    st.rows.append(("click: rings of 1 vertex (median of 20)", float(wall), float(cpu)))
    status = {int(s): int((rings.status == s).sum()) for s in np.unique(rings.status)}
    return {
        "size": size,
        "n_vertices": mesh.n_vertices,
        "rows": st.rows,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "ring_status": status,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mesh", default=str(DEFAULT_MESH))
    parser.add_argument("--sizes", nargs="+", default=["5k", "20k", "80k"])
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(measure(args.mesh, args.child)))
        return
    if not os.path.isfile(args.mesh):
        sys.exit(f"bench_engine: {args.mesh}: no such mesh (needs ../shared/data)")
    results = []
    for size in args.sizes:
        out = subprocess.run(
            [sys.executable, __file__, "--mesh", args.mesh, "--child", size], check=True, capture_output=True, text=True
        ).stdout
        results.append(json.loads(out.strip().splitlines()[-1]))
    names = [row[0] for row in results[0]["rows"]]
    print("wall-clock seconds (CPU seconds of the process in brackets)")
    header = "| stage | " + " | ".join(f"{r['size']} ({r['n_vertices']} v)" for r in results) + " |"
    print(header)
    print("|---" * (len(results) + 1) + "|")
    for k, name in enumerate(names):
        cells = [f"{r['rows'][k][1]:.3f} s ({r['rows'][k][2]:.3f} s CPU)" for r in results]
        print(f"| {name} | " + " | ".join(cells) + " |")
    print("| peak memory (process RSS) | " + " | ".join(f"{r['peak_rss_mb']:.0f} MB" for r in results) + " |")
    print(
        "| ring status counts (0=OK,1=multi-piece kept,2=boundary,3=failed) | "
        + " | ".join(str(r["ring_status"]) for r in results)
        + " |"
    )


if __name__ == "__main__":
    main()
