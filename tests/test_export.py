"""Figure export: size, non-blank pixels, transparency, line widths scaled with the resolution, sirf render."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import icosphere
from sirf_viewer import scene
from sirf_viewer.engine.geometry.mesh import mesh_from_arrays
from sirf_viewer.scene.export import render_views, save_png

scene.export.use_egl_if_headless()
PIL = pytest.importorskip("PIL.Image")


@pytest.fixture(scope="module")
def sphere():
    V, F = icosphere(3)
    return mesh_from_arrays(V, F, "sphere")


def _line_view(width_px: float) -> scene.ViewSpec:
    line = scene.LineLayer(
        "lines",
        starts=np.array([[-1.0, 0.0, 0.0]]),
        ends=np.array([[1.0, 0.0, 0.0]]),
        colors=np.array([[255, 0, 0]], dtype=np.uint8),
        width_px=width_px,
    )
    view = scene.ViewSpec(layers=[line], default_view="xy")
    return view


def _red_rows(image: np.ndarray) -> int:
    """Rows of the middle column that are red (the thickness of a horizontal red line)."""
    col = image[:, image.shape[1] // 2, :3].astype(int)
    return int(((col[:, 0] > 150) & (col[:, 1] < 100) & (col[:, 2] < 100)).sum())


def test_export_has_the_asked_size_and_is_not_blank(sphere, tmp_path):
    view = scene.shape_view(sphere, scalars=sphere.vertices[:, 2], title="SDF")
    image = render_views([view], (160, 120), scale=2.0)
    assert image.shape[:2] == (240, 320)
    background = np.all(image[..., :3] == 255, axis=-1)
    assert 0.1 < 1 - background.mean() < 0.9  # a shape, and a background around it
    assert image[..., :3].reshape(-1, 3).std(axis=0).max() > 20  # shaded, not flat
    path = tmp_path / "fig.png"
    save_png(image, path)
    with PIL.open(path) as png:
        assert png.size == (320, 240)


def test_transparent_background_has_alpha_zero(sphere):
    image = render_views([scene.shape_view(sphere)], (100, 80), transparent=True)
    assert image.shape == (80, 100, 4)
    assert image[0, 0, 3] == 0 and image[-1, -1, 3] == 0
    assert image[40, 50, 3] == 255  # the sphere is opaque


def test_line_width_scales_with_resolution():
    thin = _red_rows(render_views([_line_view(2.0)], (120, 80), scale=1.0))
    thick = _red_rows(render_views([_line_view(2.0)], (120, 80), scale=3.0))
    assert thin >= 1
    assert 2.0 * thin <= thick <= 4.5 * thin  # ~3x (screenshot(scale=3) would keep it at 1x)


def test_two_by_two_layout_and_bad_scale(sphere):
    views = [scene.shape_view(sphere) for _ in range(4)]
    image = render_views(views, (200, 160), scale=1.5, shape=(2, 2))
    assert image.shape[:2] == (240, 300)
    quads = [image[:120, :150], image[:120, 150:], image[120:, :150], image[120:, 150:]]
    assert all((q[..., :3] < 250).any() for q in quads)  # every panel shows the sphere
    with pytest.raises(ValueError, match="scale"):
        render_views(views[:1], (100, 100), scale=5.0)
    with pytest.raises(ValueError, match="2x2"):
        render_views(views[:3], (100, 100), shape=(2, 2))


def test_same_camera_as_given(sphere):
    view = scene.shape_view(sphere)
    view.put(scene.point_layer([1.0, 0.0, 0.0], "pick", radius=0.15))
    view.camera = [(5.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)]  # looking at the red point
    front = render_views([view], (100, 100))
    view.camera = [(-5.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)]  # from behind: hidden
    back = render_views([view], (100, 100))
    red = lambda im: ((im[..., 0] > 150) & (im[..., 1] < 80) & (im[..., 2] < 80)).sum()  # noqa: E731
    assert red(front) > 50 and red(back) == 0


def _run_cli(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env.pop("DISPLAY", None)  # headless: EGL, no X server
    return subprocess.run(
        [sys.executable, "-c", "import sys; from sirf_viewer.cli import main; sys.exit(main())", "render", *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )


@pytest.mark.slow
def test_sirf_render_writes_the_png_headless(tmp_path):
    from sirf_viewer.engine.data.demo import write_off

    V, F = icosphere(3)
    mesh_path = tmp_path / "s.off"
    write_off(mesh_path, V, F)
    out = tmp_path / "out.png"
    done = _run_cli(
        str(mesh_path),
        "--out",
        str(out),
        "--size",
        "160x100",
        "--scale",
        "2",
        "--descriptor",
        "none",
        "--ring-vertex",
        "3",
        "--transparent",
    )
    assert done.returncode == 0, done.stderr
    with PIL.open(out) as png:
        assert png.size == (320, 200) and png.mode == "RGBA"
        pixels = np.asarray(png)
    assert pixels[0, 0, 3] == 0 and (pixels[..., 3] == 255).mean() > 0.05
    bad = _run_cli(str(mesh_path), "--out", str(tmp_path / "x.png"), "--scale", "9")
    assert bad.returncode == 2 and "--scale" in bad.stderr
    missing = _run_cli(str(tmp_path / "nope.off"), "--out", str(tmp_path / "y.png"))
    assert missing.returncode == 2 and "nope.off" in missing.stderr
    assert not (tmp_path / "x.png").exists() and not (tmp_path / "y.png").exists()
