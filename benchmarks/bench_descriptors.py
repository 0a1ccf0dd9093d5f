"""Benchmark of the per-vertex descriptors: speed, AGD estimate error, SI-HKS scale invariance.

Run:  python benchmarks/bench_descriptors.py [--quick] [--shape cat0]

Prints, for the TOSCA 5k shape and its midpoint subdivisions (~20k, ~80k vertices),
the CPU (process) time and wall time of eigenpairs (k=100), SI-HKS, SDF and AGD
(64 FPS sources, fast marching); the AGD estimate error against the exact value
(all 5000 sources) for several numbers of sources, with and without Voronoi
weights; and the SI-HKS error under scaling by 2 for several choices of t0.
Errors of SI-HKS are "relative to the spread": mean over vertices of
||f(x) - f'(x)|| divided by the mean distance between f at different vertices.
Data are read from ../shared/data relative to the repository (never copied).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # single-threaded BLAS: CPU times are single-core work, no spinning

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sirf_viewer.engine.features import hks
from sirf_viewer.engine.features.agd import average_geodesic_distance, geodesic_fps_fields
from sirf_viewer.engine.geometry.geodesic import GeodesicSolver
from sirf_viewer.engine.geometry.mesh import Mesh, load_mesh, mesh_from_arrays
from sirf_viewer.engine.features.sdf import shape_diameter

TOSCA = REPO.parent / "shared" / "data" / "tosca_isometric_5k" / "vtx_5k"


def timed(fn, *args, **kwargs):
    cpu, wall = time.process_time(), time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.process_time() - cpu, time.perf_counter() - wall


def subdivide(mesh: Mesh, iterations: int) -> Mesh:
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(mesh.vertices, mesh.faces))
    ms.meshing_surface_subdivision_midpoint(iterations=iterations, threshold=pymeshlab.PercentageValue(0.0))
    m = ms.current_mesh()
    return mesh_from_arrays(m.vertex_matrix(), m.face_matrix(), source=f"{mesh.source} x{4**iterations}")


def spread_error(a: np.ndarray, b: np.ndarray) -> float:
    spread = np.linalg.norm(a[:, None, :] - a[None, ::25, :], axis=2).mean()
    return float(np.linalg.norm(a - b, axis=1).mean() / spread)


def bench_speed(meshes: list[Mesh]) -> None:
    print("\n== speed (CPU s / wall s; 2 shared cores, other jobs running: wall times are noisy)")
    print(f"{'vertices':>9} {'eigenpairs k=100':>18} {'SI-HKS':>14} {'SDF 30 rays':>14} {'AGD 64 fmm':>14}")
    for mesh in meshes:
        (evals, evecs), c1, w1 = timed(hks.eigenpairs, mesh, 100)
        _, c2, w2 = timed(hks.si_hks, evals, evecs)
        _, c3, w3 = timed(shape_diameter, mesh)
        _, c4, w4 = timed(average_geodesic_distance, mesh, GeodesicSolver(mesh), 64)
        print(
            f"{mesh.n_vertices:>9} {c1:>8.2f} / {w1:<7.2f} {c2:>6.2f} / {w2:<5.2f} {c3:>6.2f} / {w3:<5.2f} "
            f"{c4:>6.2f} / {w4:<5.2f}"
        )


def bench_agd(mesh: Mesh) -> None:
    print(f"\n== AGD estimate vs exact ({mesh.source}, {mesh.n_vertices} vertices, fast marching)")
    solver = GeodesicSolver(mesh)
    exact, cpu, _ = timed(average_geodesic_distance, mesh, solver, mesh.n_vertices)
    print(f"exact (all {mesh.n_vertices} sources): {cpu:.1f} s CPU")
    print(f"{'sources':>8} {'mean err':>9} {'max err':>9} {'mean err unweighted':>20} {'CPU s':>6}")
    for n in (16, 32, 64, 128, 256):
        est, cpu, _ = timed(average_geodesic_distance, mesh, solver, n)
        sources, fields = geodesic_fps_fields(solver, n, seed=0)
        plain = fields.mean(axis=0)
        plain /= plain.mean()  # plain mean over the same sources (no Voronoi weights), normalised
        err = np.abs(est - exact)
        print(f"{n:>8} {err.mean():>9.4f} {err.max():>9.4f} {np.abs(plain - exact).mean():>20.4f} {cpu:>6.2f}")
    print("(errors in units of the mean AGD, which is 1)")


def bench_si_hks(names: list[str]) -> None:
    print("\n== SI-HKS under scaling (error relative to the spread between vertices)")
    print(
        "adaptive: t0 recomputed from each mesh's own spectrum; frozen: the original's t0 kept "
        "(only the |FFT| can absorb the shift)"
    )
    header = (
        f"{'shape':>10} {'t0=0.01 x2':>11} {'notes t0 x2':>12} {'ours x2':>9} "
        f"{'ours frz x1.1':>14} {'notes frz x1.1':>15} {'ours frz x2':>12} {'notes frz x2':>13} "
        f"{'ends/peak':>10}"
    )
    print(header)
    for name in names:
        mesh = load_mesh(TOSCA / f"{name}.off")
        evals, evecs = hks.eigenpairs(mesh, 100)
        big = mesh_from_arrays(mesh.vertices * 2.0, mesh.faces)
        evals2, evecs2 = hks.eigenpairs(big, 100)
        notes = lambda ev: 1.0 / (np.sqrt(ev[1] * ev[-1]) * 2**10.5)  # noqa: E731
        ours0 = hks.spectral_t0(evals, evecs)
        ref = hks.si_hks(evals, evecs)
        fixed = spread_error(hks.si_hks(evals, evecs, t0=0.01), hks.si_hks(evals2, evecs2, t0=0.01))
        notes_x2 = spread_error(hks.si_hks(evals, evecs, t0=notes(evals)), hks.si_hks(evals2, evecs2, t0=notes(evals2)))
        ours_x2 = spread_error(ref, hks.si_hks(evals2, evecs2))
        n_ref = hks.si_hks(evals, evecs, t0=notes(evals))

        def frozen(t0, base, f):
            return spread_error(base, hks.si_hks(evals / f**2, evecs / f, t0=t0))

        g = np.abs(hks.log_derivative(evals, evecs**2, ours0 * 2.0 ** hks.tau_grid()))
        ends = max(np.percentile(g[:, 0], 99), np.percentile(g[:, -1], 99)) / g.max(axis=1).mean()
        print(
            f"{name:>10} {fixed:>11.4f} {notes_x2:>12.2e} {ours_x2:>9.2e} {frozen(ours0, ref, 1.1):>14.4f} "
            f"{frozen(notes(evals), n_ref, 1.1):>15.4f} {frozen(ours0, ref, 2.0):>12.4f} "
            f"{frozen(notes(evals), n_ref, 2.0):>13.4f} {ends:>10.4f}"
        )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shape", default="cat0")
    parser.add_argument("--quick", action="store_true", help="5k and 20k only, fewer SI-HKS shapes")
    args = parser.parse_args(argv)
    if not (TOSCA / f"{args.shape}.off").is_file():
        print(f"missing {TOSCA / (args.shape + '.off')}: the benchmark needs ../shared/data", file=sys.stderr)
        return 1
    base = load_mesh(TOSCA / f"{args.shape}.off")
    meshes = [base, subdivide(base, 1)] + ([] if args.quick else [subdivide(base, 2)])
    bench_speed(meshes)
    bench_si_hks(["cat0", "david0"] if args.quick else ["cat0", "david0", "horse0", "centaur0", "michael0"])
    bench_agd(base)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
