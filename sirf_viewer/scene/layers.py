"""Plain data describing what a view shows; drawn by :mod:`sirf_viewer.scene.draw`.

Sizes given in pixels (``width_px``, ``size_px``, ``font_px``) are multiplied by the
export scale; sizes in mesh units (tube radii) scale with the geometry by themselves.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence, Union

import numpy as np

RGB = tuple[float, float, float]

CORRECT_COLOR: RGB = (0.10, 0.75, 0.15)  # green: geodesic error <= threshold
WRONG_COLOR: RGB = (0.90, 0.10, 0.10)  # red: error above the threshold
NEUTRAL_COLOR: RGB = (0.20, 0.45, 0.85)  # blue: no ground truth
PICK_COLOR: RGB = (1.0, 0.0, 0.0)  # the clicked point (paper Fig. 1: red)
SELECTED_COLOR: RGB = (1.0, 0.80, 0.0)  # the selected match in the correspondence view (amber, not red)
SHAPE_COLOR: RGB = (0.82, 0.82, 0.78)


@dataclass
class ShapeLayer:
    """A triangle mesh, optionally shaded by a per-vertex scalar.

    Attributes
    ----------
    name : str
        Actor name (unique within a view; re-drawing a name replaces the actor).
    vertices : (n_vertices, 3) float64
    faces : (n_faces, 3) int64
    scalars : (n_vertices,) float64 or None
        Per-vertex values; ``None`` draws a plain surface in ``color``.
    cmap : str
        Matplotlib colormap name.
    clim : (2,) float or None
        Colour range; ``None`` uses the 2nd-98th percentile of ``scalars``.
    scalar_bar_title : str or None
        Title of the colour bar; ``None`` hides the bar.
    offset : (3,) float64
        Translation added to every vertex (used for side-by-side correspondence views).
    representation : str
        ``"smooth"`` (interpolated normals), ``"flat"`` (one normal per face) or ``"wireframe"``.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    scalars: Optional[np.ndarray] = None
    cmap: str = "viridis"
    clim: Optional[tuple[float, float]] = None
    scalar_bar_title: Optional[str] = None
    color: RGB = SHAPE_COLOR
    opacity: float = 1.0
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    smooth_shading: bool = True
    font_px: int = 11
    representation: str = "smooth"  # "smooth" (Gouraud), "flat" (per face) or "wireframe"


@dataclass
class RingLayer:
    """Closed polylines drawn as tubes (one actor per layer).

    Attributes
    ----------
    polylines : (n_lines, n_samples, 3) float64
        Each row is one closed ring (the last sample connects back to the first).
    tube_radius : float
        Tube radius in mesh units.
    """

    name: str
    polylines: np.ndarray
    tube_radius: float
    color: RGB = (0.95, 0.55, 0.05)
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))


@dataclass
class PointLayer:
    """Points drawn as spheres of a fixed radius in mesh units (``radius``) or as pixel sprites."""

    name: str
    points: np.ndarray  # (n_points, 3) float64
    color: RGB = PICK_COLOR
    radius: Optional[float] = None  # mesh units: real spheres (scale with geometry)
    size_px: float = 10.0  # used when radius is None
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))


@dataclass
class LineLayer:
    """Straight segments with one RGB colour each (correspondence lines).

    Attributes
    ----------
    starts, ends : (n_lines, 3) float64
    colors : (n_lines, 3) uint8
    width_px : float
        Line width in pixels at scale 1.
    """

    name: str
    starts: np.ndarray
    ends: np.ndarray
    colors: np.ndarray
    width_px: float = 2.0


@dataclass
class TextLayer:
    """A text label at a corner ("upper_left", "upper_edge", "lower_right", ...)."""

    name: str
    text: str
    position: str = "upper_left"
    font_px: int = 14
    color: RGB = (0.1, 0.1, 0.1)


@dataclass
class LegendLayer:
    """Colour swatches with labels, drawn in the strip under the view (never over the shapes)."""

    name: str
    entries: list  # [(label, (r, g, b) floats 0-1), ...]
    font_px: int = 11


Layer = Union[ShapeLayer, RingLayer, PointLayer, LineLayer, TextLayer, LegendLayer]


@dataclass
class ViewSpec:
    """Everything one renderer shows.

    Attributes
    ----------
    layers : list of layers, drawn in order
    camera : camera position ``[(position), (focal point), (view up)]`` or None (reset to fit)
    view_angle : float or None
        Camera view angle in degrees (kept on export).
    background : RGB
    """

    layers: list = field(default_factory=list)
    camera: Optional[Sequence] = None
    view_angle: Optional[float] = None
    parallel_scale: Optional[float] = None
    background: RGB = (1.0, 1.0, 1.0)
    default_view: str = "fit"  # "fit": keep the direction; "xy": look down -z; "axes": from toward, view_up
    toward: Optional[np.ndarray] = None  # "axes": direction from the scene to the camera
    view_up: Optional[np.ndarray] = None  # "axes": screen up
    offset_b: Optional[np.ndarray] = None  # correspondence views: the translation of shape B

    def layer(self, name: str):
        """The layer called ``name``, or None."""
        for item in self.layers:
            if item.name == name:
                return item
        return None

    def put(self, layer) -> None:
        """Add ``layer``, replacing any layer with the same name (keeping its place)."""
        for i, item in enumerate(self.layers):
            if item.name == layer.name:
                self.layers[i] = layer
                return
        self.layers.append(layer)

    def drop(self, prefix: str) -> list[str]:
        """Remove every layer whose name starts with ``prefix``; returns the removed names."""
        gone = [item.name for item in self.layers if item.name.startswith(prefix)]
        self.layers = [item for item in self.layers if not item.name.startswith(prefix)]
        return gone
