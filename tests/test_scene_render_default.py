"""``sirf render A B`` with no --view draws the shapes (seconds), not the four matches of figure5."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

import numpy as np
from conftest import icosphere


def test_render_defaults_to_shapes_and_says_so():
    from sirf_viewer.cli import render

    parser = argparse.ArgumentParser()
    render_parser = render.add_parser(parser.add_subparsers())
    args = parser.parse_args(["render", "a.off", "b.off", "--out", "x.png"])
    assert args.view == "shapes"
    helptext = " ".join(render_parser.format_help().split())  # undo argparse's line wrapping
    view_help = helptext.split("--view {shapes,correspondence,figure5} ")[-1].split(" --")[0]  # its own entry
    assert "default: shapes" in view_help and "figure5" in view_help


def test_render_of_two_shapes_writes_both_side_by_side(tmp_path):
    from PIL import Image

    from sirf_viewer.engine.data.demo import write_off

    V, F = icosphere(3)
    write_off(tmp_path / "a.off", V, F)
    write_off(tmp_path / "b.off", V * [1.0, 0.7, 0.5], F)
    env = dict(os.environ)
    env.pop("DISPLAY", None)
    out = tmp_path / "pair.png"
    done = subprocess.run(
        [
            sys.executable,
            "-c",
            "import sys; from sirf_viewer.cli import main; sys.exit(main())",
            "render",
            str(tmp_path / "a.off"),
            str(tmp_path / "b.off"),
            "--out",
            str(out),
            "--size",
            "200x100",
            "--descriptor",
            "none",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    with Image.open(out) as png:
        pixels = np.asarray(png.convert("RGB")).astype(int)
    shaded = (pixels < 245).any(axis=-1)
    columns = np.flatnonzero(shaded.any(axis=0))
    assert columns.size and shaded[:, : pixels.shape[1] // 2].any() and shaded[:, pixels.shape[1] // 2 :].any()
