"""The ring start ray (engine/geometry/geodesic_ray.py) against potpourri3d's GeodesicTracer.

For each TOSCA shape, at FPS centres (the pipeline's points) and the pipeline's ring radii
``d_i = i r / 4``, prints how far the start targets (points at ``d_i`` along the ray) of
:func:`trace_ray` lie from those of potpourri3d's tracer, which runs in a child process (it
segfaults on some valid meshes, so it never runs in this one):

* ``same direction``: potpourri3d is given polar angle 0 (``center_frame``'s ``e1`` as that
  tracer reads a 3-D direction) with length ``r`` in its own tangent frame, and random angles
  the same way: the two tracers compared as tracers;
* ``as rings used it``: the 3-D vector ``e1 * r``, as ``iso_rings`` passed it to potpourri3d
  before it was replaced. potpourri3d projects that vector onto its own tangent plane
  (angle-weighted normal, ``e1`` lies in the area-weighted one), so its rays came out shorter
  than ``r`` at some points; the lengths are printed, and the outer targets compared again with
  our ray traced to the same length.

Then the CPU time per ray (best of 5, rows already converted; one ray per FPS centre), and the
rays from every vertex of ``crash_repro/shrec07_302.off`` in this process (where potpourri3d's
tracer kills the process).

Usage::

    python benchmarks/bench_ray.py [--shapes cat0 victoria0 ...] [--points 300] [--skip-crash]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _meshes import SHARED, TOSCA_5K

from sirf_viewer.engine.geometry.geodesic import GeodesicSolver
from sirf_viewer.engine.geometry.geodesic_ray import points_along, trace_ray
from sirf_viewer.engine.geometry.mesh import load_mesh
from sirf_viewer.engine.geometry.patch import center_frame, patch_index
from sirf_viewer.engine.geometry.sampling import farthest_point_sampling
from sirf_viewer.engine.rings import ring_radius

CRASH_MESH = SHARED / "data" / "crash_repro" / "shrec07_302.off"

CHILD = """
import sys
import numpy as np
import potpourri3d as pp3d

data = np.load(sys.argv[1])
V, F, r, radii = data["V"], data["F"], float(data["r"]), data["radii"]
bx, by, _ = pp3d.MeshVectorHeatSolver(V, F).get_tangent_frames()  # the tracer's tangent frames
tracer = pp3d.GeodesicTracer(V, F)


def targets(c, direction):
    path = np.asarray(tracer.trace_geodesic_from_vertex(int(c), direction)).reshape(-1, 3)
    along = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))]
    return np.stack([np.interp(radii, along, path[:, k]) for k in range(3)], axis=1), along[-1]


same, legacy, lengths = [], [], []
for c, e1, angle in zip(data["centers"], data["e1"], data["angles"]):
    turn = np.arctan2(e1 @ by[c], e1 @ bx[c]) + angle
    same.append(targets(c, r * (np.cos(turn) * bx[c] + np.sin(turn) * by[c]))[0])
    if angle == 0:
        t, length = targets(c, r * e1)
        legacy.append(t)
        lengths.append(length)
np.savez(sys.argv[2], same=np.asarray(same), legacy=np.asarray(legacy), lengths=np.asarray(lengths))
"""


def potpourri3d_targets(mesh, centers, e1, angles, r, radii) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        inp, out = Path(tmp) / "in.npz", Path(tmp) / "out.npz"
        np.savez(inp, V=mesh.vertices, F=mesh.faces, centers=centers, e1=e1, angles=angles, r=r, radii=radii)
        subprocess.run([sys.executable, "-c", CHILD, str(inp), str(out)], check=True, timeout=600)
        return dict(np.load(out))


def line(label: str, ours: np.ndarray, theirs: np.ndarray, r: float) -> None:
    d = np.linalg.norm(ours[:, -1] - theirs[:, -1], axis=1) / r
    print(
        f"  {label:<44s} outer target apart / r: median {np.median(d):.1e}, max {d.max():.3f}; "
        f"within 1e-3 r {np.mean(d < 1e-3):.3f}, 1% {np.mean(d < 0.01):.3f}, 5% {np.mean(d < 0.05):.3f}",
        flush=True,
    )


def one_shape(name: str, n_points: int) -> None:
    mesh = load_mesh(TOSCA_5K / f"{name}.off")
    solver = GeodesicSolver(mesh)
    r = ring_radius(mesh, solver=solver)
    radii = r * np.arange(1, 5) / 4
    centers = np.asarray(farthest_point_sampling(mesh, n_points, graph=solver.edge_graph), dtype=np.int64)
    index = patch_index(mesh, solver.edge_graph)
    e1 = np.stack([center_frame(mesh, index, int(c))[0] for c in centers])
    random = np.random.default_rng(0).uniform(0, 2 * np.pi, centers.size)
    angles = np.r_[np.zeros(centers.size), random]
    theirs = potpourri3d_targets(mesh, np.r_[centers, centers], np.r_[e1, e1], angles, r, radii)

    def ours(angle_of, length_of):
        return np.stack(
            [
                points_along(trace_ray(mesh, index, int(c), float(angle_of[k]), float(length_of[k])), radii)
                for k, c in enumerate(centers)
            ]
        )

    full = np.full(centers.size, r)
    print(f"{name}: {mesh.n_vertices} vertices, {centers.size} FPS centres, r = {r:.3f}", flush=True)
    line("same direction, angle 0", ours(np.zeros(centers.size), full), theirs["same"][: centers.size], r)
    line("same direction, random angles", ours(random, full), theirs["same"][centers.size :], r)
    lengths = theirs["lengths"]
    print(
        f"  as rings used it: potpourri3d's ray shorter than 0.999 r at {np.mean(lengths < 0.999 * r):.3f} of the "
        f"centres (shortest {lengths.min() / r:.3f} r)"
    )
    line("as rings used it (e1 * r), ours to r", ours(np.zeros(centers.size), full), theirs["legacy"], r)
    line("as rings used it, ours to the same length", ours(np.zeros(centers.size), lengths), theirs["legacy"], r)
    best = None
    for _ in range(5):
        cpu, wall = time.process_time(), time.perf_counter()
        for c in centers:
            trace_ray(mesh, index, int(c), 0.0, r)
        cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
        best = (cpu, wall) if best is None or cpu < best[0] else best
    print(f"  time per ray: {best[0] / centers.size * 1e3:.3f} ms CPU ({best[1] / centers.size * 1e3:.3f} ms wall)")


def crash_mesh() -> None:
    if not CRASH_MESH.is_file():
        print("crash mesh absent")
        return
    mesh = load_mesh(CRASH_MESH)
    index = patch_index(mesh)
    length = 0.08 * float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
    cpu, wall = time.process_time(), time.perf_counter()
    short = failed = 0
    for c in range(mesh.n_vertices):
        try:
            path = trace_ray(mesh, index, c, 0.0, length)
        except ValueError:
            failed += 1
            continue
        short += float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()) < length * (1 - 1e-9)
    cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
    print(
        f"{CRASH_MESH.name}: rays of 0.08 x bbox diagonal from all {mesh.n_vertices} vertices in this process: "
        f"{failed} could not start, {short} stopped short; {cpu:.1f} s CPU ({wall:.1f} s wall), "
        f"{cpu / mesh.n_vertices * 1e3:.3f} ms CPU per ray"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--shapes", nargs="+", default=["cat0", "victoria0", "dog0", "horse0", "david0"])
    parser.add_argument("--points", type=int, default=300)
    parser.add_argument("--skip-crash", action="store_true")
    args = parser.parse_args()
    with open("/proc/loadavg") as f:
        print(f"load average: {f.read().split()[0]}")
    for name in args.shapes:
        one_shape(name, args.points)
    if not args.skip_crash:
        crash_mesh()


if __name__ == "__main__":
    main()
