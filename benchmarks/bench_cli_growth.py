"""How ``sirf describe`` grows with the vertex count: wall, CPU and peak memory at 5k/20k/80k.

A TOSCA 5k shape (cat0 by default) is midpoint-subdivided to ~20k and ~80k vertices (same
surface), written as OFF, and ``sirf describe MESH --points P`` runs on each in a fresh
process. CPU and peak memory are of the whole process tree (the command and its worker
processes, sampled by ``_proctree.run_measured``; memory as summed PSS).

    PYTHONPATH=. python benchmarks/bench_cli_growth.py [--points 100] [--sizes 5000,20000,80000]

Prints one line per size and the fitted exponents (time ~ n^a, memory ~ b + c n).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _meshes import subdivided_mesh, tosca_path  # noqa: E402
from _proctree import RunFigures, run_measured  # noqa: E402


def write_off(path: Path, mesh) -> None:
    with open(path, "w") as handle:
        handle.write(f"OFF\n{mesh.n_vertices} {mesh.n_faces} 0\n")
        np.savetxt(handle, mesh.vertices, fmt="%.9g")
        np.savetxt(handle, np.column_stack([np.full(mesh.n_faces, 3), mesh.faces]), fmt="%d")


def run(mesh_path: Path, points: int, out: Path, env: dict) -> RunFigures:
    """``sirf describe`` in a fresh process, measured over its whole process tree."""
    figures = run_measured(
        [
            sys.executable,
            "-c",
            "import sys; from sirf_viewer.cli import main; sys.exit(main())",
            "describe",
            str(mesh_path),
            "--points",
            str(points),
            "-o",
            str(out),
        ],
        env=env,
    )
    if figures.returncode != 0:
        print(figures.stderr[-2000:], file=sys.stderr)
    return figures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shape", default="cat0")
    parser.add_argument("--points", type=int, default=100)
    parser.add_argument("--sizes", default="5000,20000,80000")
    args = parser.parse_args()
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    print(f"load average: {os.getloadavg()[0]:.1f} (2 cores; timings are distorted above ~2)")
    rows = []
    with tempfile.TemporaryDirectory(prefix="sirf-growth-") as tmp:
        for target in (int(s) for s in args.sizes.split(",")):
            mesh = subdivided_mesh(tosca_path(args.shape), target)
            path = Path(tmp) / f"{args.shape}_{mesh.n_vertices}.off"
            write_off(path, mesh)
            f = run(path, args.points, Path(tmp) / "out.npz", env)
            rows.append((mesh.n_vertices, f.wall, f.cpu, f.peak_pss_mb))
            print(
                f"{mesh.n_vertices:>7} vertices: wall {f.wall:7.1f} s, cpu {f.cpu:7.1f} s, peak memory "
                f"{f.peak_pss_mb:7.0f} MB PSS ({f.peak_mb:.0f} MB RSS) of the process tree, exit {f.returncode}",
                flush=True,
            )
    if len(rows) >= 2:
        n, wall, cpu, peak = (np.array(c, float) for c in zip(*rows))
        a_wall = np.polyfit(np.log(n), np.log(wall), 1)[0]
        a_cpu = np.polyfit(np.log(n), np.log(cpu), 1)[0]
        slope, base = np.polyfit(n, peak, 1)
        print(
            f"time ~ n^{a_wall:.2f} (wall), n^{a_cpu:.2f} (cpu); memory ~ {base:.0f} MiB + "
            f"{slope * 1024 * 1024 / 1e3:.1f} kB per vertex"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
