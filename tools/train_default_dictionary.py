"""Train the shipped default dictionary, sirf_viewer/assets/default_dictionary.npz.

It is trained only on shapes the project makes itself (never on ../shared data):
the procedurally generated figures of :func:`sirf_viewer.engine.data.demo.make_training_shapes`
(quadrupeds and humanoids in random poses; the demo pair itself is NOT among them, so
matching the demo pair is a fair test). The figures are written to a temporary folder as
OFF files and passed to ``sirf learn``, so the shipped file is exactly what the CLI makes;
the metadata records the content hash of every training mesh.

Usage::

    python tools/train_default_dictionary.py [--shapes 6] [--seed 0] [-o sirf_viewer/assets/default_dictionary.npz]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def write_off(path: Path, V: np.ndarray, F: np.ndarray) -> None:
    lines = ["OFF", f"{len(V)} {len(F)} 0"]
    lines += [f"{x:.6f} {y:.6f} {z:.6f}" for x, y, z in V]
    lines += [f"3 {a} {b} {c}" for a, b, c in F]
    path.write_text("\n".join(lines) + "\n")


def main() -> int:
    from sirf_viewer.cli import main as sirf
    from sirf_viewer.engine.data.demo import make_training_shapes

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shapes", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--points", type=int, default=300, help="FPS points per training shape")
    parser.add_argument("-o", "--output", default=str(REPO / "sirf_viewer" / "assets" / "default_dictionary.npz"))
    args, extra = parser.parse_known_args()
    with tempfile.TemporaryDirectory() as folder:
        paths = []
        for k, (V, F) in enumerate(make_training_shapes(n_shapes=args.shapes, seed=args.seed)):
            path = Path(folder) / f"training_figure_{k}.off"
            write_off(path, V, F)
            paths.append(str(path))
        # the shipped file was made with q = 16, before the (q, lam) sweep moved the CLI default
        # to 32; "--q 32" among the extra arguments overrides it (argparse keeps the last one)
        return sirf(
            [
                "learn",
                *paths,
                "-o",
                args.output,
                "--seed",
                str(args.seed),
                "--points",
                str(args.points),
                "--q",
                str(SHIPPED_Q),
                *extra,
            ]
        )


SHIPPED_Q = 16


if __name__ == "__main__":
    sys.exit(main())
