"""Scene building on the plain ``pyvista.Plotter`` API (no Qt).

The same code draws in the Qt window (a ``pyvistaqt.QtInteractor`` *is* a
``pyvista.Plotter``) and in headless export (``pyvista.Plotter(off_screen=True)``).
A view is described by a :class:`~sirf_viewer.scene.layers.ViewSpec` (a list of
layers plus a camera); :func:`~sirf_viewer.scene.draw.draw_view` puts it into any
plotter, scaling pixel sizes (line widths, point sizes, fonts) by ``scale`` so an
export at 3x the window looks like the window, only sharper.
"""

from .layers import (
    LineLayer,
    PointLayer,
    RingLayer,
    ShapeLayer,
    TextLayer,
    ViewSpec,
    CORRECT_COLOR,
    WRONG_COLOR,
    NEUTRAL_COLOR,
    PICK_COLOR,
)
from .draw import draw_layer, draw_view, remove_layer
from .build import (
    shape_layer,
    rings_layers,
    point_layer,
    correspondence_view,
    correspondence_colors,
    side_by_side_offset,
    mesh_polydata,
    shape_view,
)
from .export import render_views, save_png, camera_of

__all__ = [
    "LineLayer",
    "PointLayer",
    "RingLayer",
    "ShapeLayer",
    "TextLayer",
    "ViewSpec",
    "CORRECT_COLOR",
    "WRONG_COLOR",
    "NEUTRAL_COLOR",
    "PICK_COLOR",
    "draw_layer",
    "draw_view",
    "remove_layer",
    "shape_layer",
    "rings_layers",
    "point_layer",
    "correspondence_view",
    "correspondence_colors",
    "side_by_side_offset",
    "mesh_polydata",
    "shape_view",
    "render_views",
    "save_png",
    "camera_of",
]
