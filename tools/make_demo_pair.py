#!/usr/bin/env python
"""Regenerate the bundled demo pair: sirf_viewer/assets/demo_a.off, demo_b.off, demo_map.txt.

Usage: python tools/make_demo_pair.py [--seed N] [--out FOLDER]

The figure, its poses and the shuffle of B's vertices are fixed by the code in
sirf_viewer/engine/data/demo.py and the seed, so running this again gives byte-identical
files (on the same platform and library versions: pymeshlab's remeshing and numpy's
floating point are deterministic, but not guaranteed identical across versions).
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from sirf_viewer.engine.data.demo import DEMO_SEED, write_demo_pair


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=DEMO_SEED, help=f"shuffle seed (default {DEMO_SEED})")
    parser.add_argument(
        "--out", type=Path, default=REPO_ROOT / "sirf_viewer" / "assets", help="output folder (default assets/)"
    )
    args = parser.parse_args(argv)
    paths = write_demo_pair(args.out, seed=args.seed)
    for path in paths:
        digest = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
        print(f"{path}  {path.stat().st_size:>8d} bytes  sha256 {digest}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
