"""Render views off-screen at any resolution and save PNG figures.

``Plotter.screenshot(scale=3)`` enlarges the image but not line widths or fonts, so
export re-draws each view in an off-screen plotter of the target size with every
pixel size multiplied by the scale, using the on-screen camera. Headless machines
render through EGL: set ``VTK_DEFAULT_OPENGL_WINDOW=vtkEGLRenderWindow`` before the
first plotter is made (see :func:`use_egl_if_headless`).
"""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from .layers import ViewSpec

MAX_SCALE = 4.0


def use_egl_if_headless() -> None:
    """Select VTK's EGL window when there is no X display (call before making a plotter)."""
    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")


def camera_of(plotter) -> dict:
    """The active camera of ``plotter`` as ``dict(camera=, view_angle=, parallel_scale=)`` for a ViewSpec."""
    cam = plotter.camera
    return dict(
        camera=[tuple(map(float, row)) for row in plotter.camera_position],
        view_angle=float(cam.view_angle),
        parallel_scale=float(cam.parallel_scale),
    )


def render_views(
    views: Sequence[ViewSpec],
    size: tuple[int, int],
    scale: float = 1.0,
    shape: tuple[int, int] = (1, 1),
    transparent: bool = False,
) -> np.ndarray:
    """Render ``views`` into one image.

    Parameters
    ----------
    views : sequence of ViewSpec
        One per subplot, row-major; a view without a camera is fitted to its contents.
    size : (width, height) int
        Figure size in pixels at scale 1 (for a view exported from the window: the view's size).
    scale : float
        Resolution multiplier in [1, 4]; widths, point sizes and fonts are multiplied too.
    shape : (rows, cols)
        Subplot grid.
    transparent : bool
        Give the background alpha 0 (the image then has 4 channels).

    Returns
    -------
    (round(height * scale), round(width * scale), 3 or 4) uint8
    """
    import pyvista as pv

    if not 1.0 <= float(scale) <= MAX_SCALE:
        raise ValueError(f"scale must be between 1 and {MAX_SCALE:g}, got {scale}")
    rows, cols = shape
    if len(views) != rows * cols:
        raise ValueError(f"{len(views)} views for a {rows}x{cols} layout")
    width, height = int(round(size[0] * scale)), int(round(size[1] * scale))
    if width < 8 or height < 8:
        raise ValueError(f"figure size {width}x{height} is too small")
    use_egl_if_headless()
    from .draw import draw_view

    plotter = pv.Plotter(off_screen=True, window_size=(width, height), shape=shape, border=False, lighting="light kit")
    try:
        for k, view in enumerate(views):
            plotter.subplot(k // cols, k % cols)
            draw_view(plotter, view, scale=scale, camera=True)
        image = plotter.screenshot(transparent_background=transparent, return_img=True)
    finally:
        plotter.close()
    return np.asarray(image)


def save_png(image: np.ndarray, path: str | os.PathLike) -> None:
    """Write ``image (h, w, 3|4) uint8`` as a compressed PNG, atomically."""
    from PIL import Image

    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = os.path.join(folder, f".tmp-{os.getpid()}-{os.path.basename(path)}")
    try:
        Image.fromarray(np.ascontiguousarray(image)).save(tmp, format="PNG", optimize=True)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def export_png(
    views: Sequence[ViewSpec],
    path: str | os.PathLike,
    size: tuple[int, int],
    scale: float = 1.0,
    shape: tuple[int, int] = (1, 1),
    transparent: bool = False,
) -> tuple[int, int]:
    """:func:`render_views` then :func:`save_png`; returns the (width, height) written."""
    image = render_views(views, size, scale=scale, shape=shape, transparent=transparent)
    save_png(image, path)
    return int(image.shape[1]), int(image.shape[0])
