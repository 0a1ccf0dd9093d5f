"""Put :mod:`~sirf_viewer.scene.layers` into any ``pyvista.Plotter`` (Qt or off-screen)."""

from __future__ import annotations

import numpy as np
import pyvista as pv

from .colorbar import color_bar_title, remove_color_bar, remove_legend, show_color_bar, show_legend
from .layers import LegendLayer, LineLayer, PointLayer, RingLayer, ShapeLayer, TextLayer, ViewSpec


def mesh_polydata(vertices: np.ndarray, faces: np.ndarray) -> pv.PolyData:
    """A ``pyvista.PolyData`` of a triangle mesh: ``vertices (n, 3) float64``, ``faces (m, 3) int64``."""
    F = np.asarray(faces, dtype=np.int64)
    cells = np.column_stack([np.full(len(F), 3, dtype=np.int64), F]).ravel()
    return pv.PolyData(np.asarray(vertices, dtype=np.float64), cells)


def _clim(layer: ShapeLayer) -> tuple[float, float]:
    if layer.clim is not None:
        return float(layer.clim[0]), float(layer.clim[1])
    finite = layer.scalars[np.isfinite(layer.scalars)]
    if finite.size == 0:
        return 0.0, 1.0
    lo, hi = np.percentile(finite, [2, 98])
    return (float(lo), float(hi)) if hi > lo else (float(lo), float(lo) + 1.0)


def _draw_shape(plotter: pv.Plotter, layer: ShapeLayer, scale: float):
    poly = mesh_polydata(np.asarray(layer.vertices) + np.asarray(layer.offset), layer.faces)
    style = "wireframe" if layer.representation == "wireframe" else "surface"
    kwargs = dict(
        name=layer.name,
        smooth_shading=layer.smooth_shading and layer.representation == "smooth",
        opacity=layer.opacity,
        reset_camera=False,
        pickable=True,
        style=style,
        render=False,
        show_scalar_bar=False,
    )
    if layer.scalars is None:
        actor = plotter.add_mesh(poly, color=layer.color, **kwargs)
        _flat(actor, layer)
        remove_color_bar(plotter, layer.name)
        return actor
    poly.point_data["values"] = np.asarray(layer.scalars, dtype=np.float64)
    actor = plotter.add_mesh(
        poly, scalars="values", cmap=layer.cmap, clim=_clim(layer), nan_color="lightgray", **kwargs
    )
    _flat(actor, layer)
    if layer.scalar_bar_title is not None:
        show_color_bar(plotter, actor, layer.scalar_bar_title, layer.name, font_px=layer.font_px, scale=scale)
    else:
        remove_color_bar(plotter, layer.name)
    return actor


def _flat(actor, layer: ShapeLayer) -> None:
    if layer.representation == "flat":
        actor.GetProperty().SetInterpolationToFlat()


def _ring_polydata(polylines: np.ndarray) -> pv.PolyData:
    rings = np.asarray(polylines, dtype=np.float64)
    n_lines, n_samples = rings.shape[:2]
    points = rings.reshape(-1, 3)
    ids = np.arange(n_lines * n_samples).reshape(n_lines, n_samples)
    closed = np.column_stack([ids, ids[:, :1]])
    cells = np.column_stack([np.full(n_lines, n_samples + 1), closed]).ravel()
    return pv.PolyData(points, lines=cells)


def _draw_rings(plotter: pv.Plotter, layer: RingLayer, scale: float):
    rings = np.asarray(layer.polylines, dtype=np.float64)
    rings = rings[np.isfinite(rings).all(axis=(1, 2))] if rings.size else rings
    if rings.size == 0:
        plotter.remove_actor(layer.name, render=False)
        return None
    centre = _ring_polydata(rings + np.asarray(layer.offset))
    tubes = centre.tube(radius=float(layer.tube_radius), n_sides=10, capping=False)
    tubes.field_data["ring_count"] = np.array([len(rings)])
    return plotter.add_mesh(
        tubes, color=layer.color, name=layer.name, smooth_shading=True, reset_camera=False, pickable=False, render=False
    )


def _draw_points(plotter: pv.Plotter, layer: PointLayer, scale: float):
    points = np.asarray(layer.points, dtype=np.float64).reshape(-1, 3) + np.asarray(layer.offset)
    if points.size == 0:
        plotter.remove_actor(layer.name, render=False)
        return None
    if layer.radius is not None:
        glyphs = pv.PolyData(points).glyph(
            geom=pv.Sphere(radius=float(layer.radius), theta_resolution=16, phi_resolution=12),
            scale=False,
            orient=False,
        )
        return plotter.add_mesh(
            glyphs,
            color=layer.color,
            name=layer.name,
            smooth_shading=True,
            reset_camera=False,
            pickable=False,
            render=False,
        )
    return plotter.add_mesh(
        pv.PolyData(points),
        color=layer.color,
        name=layer.name,
        reset_camera=False,
        point_size=layer.size_px * scale,
        render_points_as_spheres=True,
        pickable=False,
    )


def _draw_lines(plotter: pv.Plotter, layer: LineLayer, scale: float):
    starts = np.asarray(layer.starts, dtype=np.float64).reshape(-1, 3)
    if starts.size == 0:
        plotter.remove_actor(layer.name, render=False)
        return None
    ends = np.asarray(layer.ends, dtype=np.float64).reshape(-1, 3)
    n = len(starts)
    points = np.empty((2 * n, 3))
    points[0::2], points[1::2] = starts, ends
    cells = np.column_stack([np.full(n, 2), np.arange(0, 2 * n, 2), np.arange(1, 2 * n, 2)]).ravel()
    poly = pv.PolyData(points, lines=cells)
    poly.cell_data["colors"] = np.asarray(layer.colors, dtype=np.uint8).reshape(n, 3)
    return plotter.add_mesh(
        poly,
        scalars="colors",
        rgb=True,
        line_width=layer.width_px * scale,
        name=layer.name,
        reset_camera=False,
        pickable=False,
        lighting=False,
        render=False,
    )


def _draw_text(plotter: pv.Plotter, layer: TextLayer, scale: float):
    return plotter.add_text(
        layer.text,
        position=layer.position,
        font_size=max(4, int(round(layer.font_px * scale))),
        color=layer.color,
        name=layer.name,
        render=False,
    )


def _draw_legend(plotter: pv.Plotter, layer: LegendLayer, scale: float):
    if not layer.entries:
        remove_legend(plotter)
        return None
    return show_legend(plotter, layer.entries, font_px=layer.font_px, scale=scale)


_DRAWERS = {
    ShapeLayer: _draw_shape,
    RingLayer: _draw_rings,
    PointLayer: _draw_points,
    LineLayer: _draw_lines,
    TextLayer: _draw_text,
    LegendLayer: _draw_legend,
}


def draw_layer(plotter: pv.Plotter, layer, scale: float = 1.0):
    """Draw (or replace, by name) one layer; returns the vtk actor or None when the layer is empty.

    ``add_text``'s ``font_size`` is in points at 72 dpi in pyvista, so ``font_px`` is passed through
    unchanged at scale 1 and multiplied by ``scale`` on export.
    """
    return _DRAWERS[type(layer)](plotter, layer, float(scale))


def remove_layer(plotter: pv.Plotter, name: str) -> None:
    """Remove the actor of layer ``name`` (and its colour bar) if present."""
    plotter.remove_actor(name, render=False)
    remove_color_bar(plotter, name)


def apply_camera(plotter: pv.Plotter, view: ViewSpec) -> None:
    """Set the plotter's active camera from ``view`` (reset to fit when it has none)."""
    if view.camera is None:
        if view.default_view == "xy":
            plotter.view_xy(render=False)
        elif view.default_view == "axes" and view.toward is not None:
            plotter.view_vector(tuple(map(float, view.toward)), viewup=tuple(map(float, view.view_up)), render=False)
        else:
            plotter.reset_camera(render=False)
        return
    plotter.camera_position = [tuple(map(float, row)) for row in view.camera]
    if view.view_angle is not None:
        plotter.camera.view_angle = float(view.view_angle)
    if view.parallel_scale is not None:
        plotter.camera.parallel_scale = float(view.parallel_scale)
    plotter.reset_camera_clipping_range()


def draw_view(plotter: pv.Plotter, view: ViewSpec, scale: float = 1.0, camera: bool = True) -> None:
    """Clear the active renderer and draw every layer of ``view``; then set its camera if ``camera``."""
    plotter.renderer.clear_actors()
    remove_color_bar(plotter)
    plotter.set_background(view.background)
    for layer in view.layers:
        draw_layer(plotter, layer, scale)
    if camera:
        apply_camera(plotter, view)


__all__ = ["mesh_polydata", "draw_layer", "draw_view", "remove_layer", "apply_camera", "color_bar_title"]
