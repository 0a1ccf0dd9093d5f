"""Build layers from engine results (meshes, ring sets, matches). No drawing here."""

from __future__ import annotations

from typing import Optional

import numpy as np

from .draw import mesh_polydata
from .layers import (
    CORRECT_COLOR,
    NEUTRAL_COLOR,
    PICK_COLOR,
    SELECTED_COLOR,
    WRONG_COLOR,
    LegendLayer,
    LineLayer,
    PointLayer,
    RingLayer,
    ShapeLayer,
    TextLayer,
    ViewSpec,
)

__all__ = [
    "shape_layer",
    "rings_layers",
    "point_layer",
    "correspondence_colors",
    "side_by_side_offset",
    "correspondence_view",
    "shape_view",
    "mesh_polydata",
    "bbox_diagonal",
    "natural_axes",
]


def bbox_diagonal(vertices: np.ndarray) -> float:
    """Length of the bounding-box diagonal of ``vertices (n, 3)``, mesh units."""
    V = np.asarray(vertices, dtype=np.float64)
    return float(np.linalg.norm(V.max(axis=0) - V.min(axis=0))) or 1.0


def shape_layer(
    mesh,
    scalars: Optional[np.ndarray] = None,
    title: Optional[str] = None,
    cmap: str = "viridis",
    name: str = "shape",
    offset: Optional[np.ndarray] = None,
    clim=None,
) -> ShapeLayer:
    """A :class:`ShapeLayer` of an engine ``Mesh`` shaded by ``scalars (n_vertices,)`` (None: plain)."""
    return ShapeLayer(
        name=name,
        vertices=mesh.vertices,
        faces=mesh.faces,
        scalars=None if scalars is None else np.asarray(scalars, dtype=np.float64),
        cmap=cmap,
        clim=clim,
        scalar_bar_title=title if scalars is not None else None,
        offset=np.zeros(3) if offset is None else np.asarray(offset, dtype=np.float64),
    )


def tube_radius_for(vertices: np.ndarray) -> float:
    """A tube radius that reads well at window size: 0.25% of the bounding-box diagonal."""
    return 0.0025 * bbox_diagonal(vertices)


def rings_layers(
    positions: np.ndarray,
    ok: Optional[np.ndarray],
    tube_radius: float,
    prefix: str = "rings",
    offset: Optional[np.ndarray] = None,
    cmap: str = "autumn",
) -> list[RingLayer]:
    """One :class:`RingLayer` per ring level (ring 1 = innermost) of a ring set.

    Parameters
    ----------
    positions : (n_points, n_rings, n_samples, 3) float64
        ``RingSet.positions``.
    ok : (n_points,) bool or None
        ``RingSet.ok``; failed points are left out.
    tube_radius : float
        Mesh units.

    Returns
    -------
    list of RingLayer, named ``f"{prefix}/{i}"`` for ring level ``i`` (0-based), each holding that
    level's ring of every usable point.
    """
    P = np.asarray(positions, dtype=np.float64)
    if P.ndim != 4 or P.shape[-1] != 3:
        raise ValueError(f"ring positions must be (n_points, n_rings, n_samples, 3), got {P.shape}")
    if ok is not None:
        P = P[np.asarray(ok, dtype=bool)]
    n_rings = P.shape[1]
    import matplotlib

    colours = matplotlib.colormaps[cmap](np.linspace(0.0, 0.75, max(n_rings, 1)))[:, :3]
    off = np.zeros(3) if offset is None else np.asarray(offset, dtype=np.float64)
    return [
        RingLayer(
            name=f"{prefix}/{i}",
            polylines=P[:, i],
            tube_radius=tube_radius,
            color=tuple(map(float, colours[i])),
            offset=off,
        )
        for i in range(n_rings)
    ]


def point_layer(
    points: np.ndarray, name: str, color=PICK_COLOR, radius: Optional[float] = None, size_px: float = 10.0, offset=None
) -> PointLayer:
    """A :class:`PointLayer` of ``points (n, 3)`` (spheres of ``radius`` mesh units when given)."""
    return PointLayer(
        name=name,
        points=np.asarray(points, dtype=np.float64).reshape(-1, 3),
        color=color,
        radius=radius,
        size_px=size_px,
        offset=np.zeros(3) if offset is None else np.asarray(offset, dtype=np.float64),
    )


def correspondence_colors(errors: Optional[np.ndarray], threshold: float, n_lines: int) -> np.ndarray:
    """(n_lines, 3) uint8 line colours: green where ``errors <= threshold``, red otherwise.

    ``errors`` are geodesic errors as fractions of the target's geodesic diameter (NaN = unknown);
    ``None`` (no ground truth) gives the neutral colour everywhere.
    """
    neutral = np.round(np.array(NEUTRAL_COLOR) * 255).astype(np.uint8)
    out = np.tile(neutral, (n_lines, 1))
    if errors is None:
        return out
    err = np.asarray(errors, dtype=np.float64).reshape(-1)
    if err.size != n_lines:
        raise ValueError(f"{err.size} errors for {n_lines} lines")
    known = np.isfinite(err)
    good = known & (err <= threshold)
    out[good] = np.round(np.array(CORRECT_COLOR) * 255).astype(np.uint8)
    out[known & ~good] = np.round(np.array(WRONG_COLOR) * 255).astype(np.uint8)
    return out


def natural_axes(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(toward_camera, view_up)`` unit (3,) vectors showing a shape's side silhouette.

    The camera looks along the thinnest bounding-box axis; of the two others the shorter is "up"
    (a quadruped or a standing figure is then upright in most files; nothing in a mesh file says
    which way is up, so this is a guess the user can change by rotating).
    """
    extent = np.ptp(np.asarray(vertices, dtype=np.float64), axis=0)
    order = np.argsort(extent, kind="stable")
    toward, up = np.zeros(3), np.zeros(3)
    toward[order[0]] = 1.0
    up[order[1]] = 1.0
    return toward, up


def side_by_side_offset(
    vertices_a: np.ndarray,
    vertices_b: np.ndarray,
    gap: float = 0.25,
    aspect: Optional[float] = None,
    toward: Optional[np.ndarray] = None,
    up: Optional[np.ndarray] = None,
) -> np.ndarray:
    """(3,) float64 translation of shape B placing it beside shape A on screen.

    The screen is seen from ``toward`` (unit vector from the scene to the camera, default +z)
    with ``up`` upwards (default +y). B goes to the right of A, or below it when that makes the
    pair's outline closer to ``aspect`` (viewport width / height; None: always to the right).
    The gap is ``gap`` times the larger bounding-box diagonal; B is centred on A otherwise.
    """
    A, B = np.asarray(vertices_a, dtype=np.float64), np.asarray(vertices_b, dtype=np.float64)
    toward = np.array([0.0, 0.0, 1.0]) if toward is None else np.asarray(toward, dtype=np.float64)
    up = np.array([0.0, 1.0, 0.0]) if up is None else np.asarray(up, dtype=np.float64)
    right = np.cross(up, toward)
    space = gap * max(bbox_diagonal(A), bbox_diagonal(B))
    centre = ((A.max(0) + A.min(0)) - (B.max(0) + B.min(0))) / 2  # B's centre onto A's
    Bc = B + centre
    shift_right = centre + right * (float((A @ right).max() - (Bc @ right).min()) + space)
    if aspect is None:
        return shift_right
    shift_below = centre - up * (float((Bc @ up).max() - (A @ up).min()) + space)

    def mismatch(shift: np.ndarray) -> float:
        both = np.vstack([A, B + shift])
        width, height = np.ptp(both @ right), np.ptp(both @ up)
        return abs(np.log(max(width, 1e-12) / max(height, 1e-12) / aspect))

    return shift_right if mismatch(shift_right) <= mismatch(shift_below) else shift_below


def choose_lines(n_matches: int, n_lines: int, seed: int = 0) -> np.ndarray:
    """(k,) int64 indices of the matches to draw: all when ``n_lines >= n_matches``, else an even spread.

    Deterministic for a given ``seed``; ``n_lines <= 0`` draws none.
    """
    if n_lines >= n_matches:
        return np.arange(n_matches)
    if n_lines <= 0:
        return np.zeros(0, dtype=np.int64)
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n_matches, size=n_lines, replace=False))


def correspondence_view(
    mesh_a,
    mesh_b,
    source_vertices: np.ndarray,
    target_vertices: np.ndarray,
    errors: Optional[np.ndarray] = None,
    threshold: float = 0.15,
    n_lines: int = 200,
    title: Optional[str] = None,
    seed: int = 0,
    width_px: float = 1.5,
    scalars_b: Optional[np.ndarray] = None,
    scalars_b_title: Optional[str] = None,
    highlight: Optional[int] = None,
    aspect: Optional[float] = 1.6,
) -> ViewSpec:
    """Both shapes in one renderer, B offset to the right, with lines between matched vertices.

    Parameters
    ----------
    mesh_a, mesh_b : engine ``Mesh``
    source_vertices, target_vertices : (n_matches,) int64
        Cleaned vertex ids on A and their matches on B.
    errors : (n_matches,) float64 or None
        Geodesic error of each match as a fraction of B's geodesic diameter; None = no ground truth.
    threshold : float
        Errors at most this are drawn green, larger ones red.
    n_lines : int
        How many lines to draw (an even random spread of the matches).
    scalars_b : (n_vertices_b,) float64 or None
        Optional shading of B (e.g. feature distance to a clicked point of A).
    highlight : int or None
        Index into the matches to highlight (its two ends drawn as spheres and its line thick, in
        :data:`~.layers.SELECTED_COLOR`, which no correct / wrong / neutral line uses).
    aspect : float or None
        Width / height of the viewport: B goes right of A or below it, whichever fits better
        (see :func:`side_by_side_offset`); None: always to the right.
    """
    src = np.asarray(source_vertices, dtype=np.int64).reshape(-1)
    tgt = np.asarray(target_vertices, dtype=np.int64).reshape(-1)
    if src.shape != tgt.shape:
        raise ValueError(f"{src.size} source vertices but {tgt.size} target vertices")
    toward, up = natural_axes(mesh_a.vertices)
    offset = side_by_side_offset(mesh_a.vertices, mesh_b.vertices, aspect=aspect, toward=toward, up=up)
    view = ViewSpec(default_view="axes", toward=toward, view_up=up)
    view.put(shape_layer(mesh_a, name="shape/a"))
    view.put(
        shape_layer(mesh_b, scalars=scalars_b, title=scalars_b_title, cmap="magma_r", name="shape/b", offset=offset)
    )
    chosen = choose_lines(src.size, int(n_lines), seed=seed)
    colours = correspondence_colors(None if errors is None else np.asarray(errors)[chosen], threshold, chosen.size)
    view.put(
        LineLayer(
            name="lines",
            starts=mesh_a.vertices[src[chosen]],
            ends=mesh_b.vertices[tgt[chosen]] + offset,
            colors=colours,
            width_px=width_px,
        )
    )
    radius = 0.006 * max(bbox_diagonal(mesh_a.vertices), bbox_diagonal(mesh_b.vertices))
    if highlight is not None:
        k = int(highlight)
        selected = np.round(np.array(SELECTED_COLOR) * 255).astype(np.uint8)[None]
        view.put(point_layer(mesh_a.vertices[src[k]], "pick/a", color=SELECTED_COLOR, radius=2 * radius))
        view.put(point_layer(mesh_b.vertices[tgt[k]], "pick/b", color=SELECTED_COLOR, radius=2 * radius, offset=offset))
        view.put(
            LineLayer(
                name="pick/line",
                starts=mesh_a.vertices[src[k]][None],
                ends=(mesh_b.vertices[tgt[k]] + offset)[None],
                colors=selected,
                width_px=4 * width_px,
            )
        )
    if title:
        view.put(TextLayer(name="title", text=title, position="upper_edge", font_px=10))
    view.put(correspondence_legend(errors is not None, threshold, highlight is not None))
    view.offset_b = offset
    return view


def correspondence_legend(with_errors: bool, threshold: float, selected: bool) -> LegendLayer:
    """What the line colours mean: green / red against ground truth (or one neutral colour), and the
    selected match."""
    if with_errors:
        entries = [
            (f"correct (error <= {threshold:g})", CORRECT_COLOR),
            (f"wrong (error > {threshold:g})", WRONG_COLOR),
        ]
    else:
        entries = [("match (no ground truth)", NEUTRAL_COLOR)]
    if selected:
        entries.append(("selected match", SELECTED_COLOR))
    return LegendLayer(name="legend", entries=entries)


def shape_view(
    mesh, scalars: Optional[np.ndarray] = None, title: Optional[str] = None, cmap: str = "viridis"
) -> ViewSpec:
    """A one-shape view (a :class:`ViewSpec` with the layer ``"shape"``)."""
    toward, up = natural_axes(mesh.vertices)
    view = ViewSpec(default_view="axes", toward=toward + 0.6 * np.cross(up, toward) + 0.3 * up, view_up=up)
    view.put(shape_layer(mesh, scalars=scalars, title=title, cmap=cmap))
    return view
