"""Colour bars in a strip of their own under the 3D view, so they never cover the mesh.

A scalar bar drawn inside the 3D renderer overlaps the shape whenever the shape reaches that
corner (and after any zoom). Here the renderer's viewport is shrunk to the part above a strip
(:data:`STRIP_FRACTION` of its height) and the bar is drawn in a second, non-interactive
renderer that fills the strip. The mesh is clipped to its own viewport, so no camera, zoom or
export scale can make the two overlap. Plain VTK: the same in the Qt window and off-screen.
"""

from __future__ import annotations

STRIP_FRACTION = 0.13  # of the view's height
_ATTR = "_sirf_color_strip"


class _Strip:
    """The strip renderer of one 3D renderer and the bars it holds (by layer name)."""

    def __init__(self, plotter, renderer) -> None:
        from vtkmodules.vtkRenderingCore import vtkRenderer

        self.renderer = renderer
        self.full = tuple(renderer.GetViewport())
        x0, y0, x1, y1 = self.full
        split = y0 + STRIP_FRACTION * (y1 - y0)
        self.strip = vtkRenderer()
        self.strip.SetViewport(x0, y0, x1, split)
        self.strip.SetBackground(*renderer.GetBackground())
        self.strip.InteractiveOff()
        renderer.SetViewport(x0, split, x1, y1)
        plotter.render_window.AddRenderer(self.strip)
        self.bars: dict[str, object] = {}
        self.titles: dict[str, str] = {}
        self.legend = None

    def layout(self) -> None:
        left = 0.02
        if self.legend is not None:
            # the legend box scales its text to fit: a narrow box keeps the text at label size
            self.legend.SetPosition(0.01, 0.08)
            self.legend.SetPosition2(0.2, 0.84)
            left = 0.3
        n = max(len(self.bars), 1)
        span = 0.97 - left
        for i, bar in enumerate(self.bars.values()):
            width = span / n
            bar.SetPosition(left + i * width + 0.05 * width, 0.02)
            bar.SetPosition2(0.9 * width, 0.96)

    @property
    def empty(self) -> bool:
        return not self.bars and self.legend is None

    def close(self, plotter) -> None:
        plotter.render_window.RemoveRenderer(self.strip)
        self.renderer.SetViewport(*self.full)


def _strip(plotter, renderer, create: bool) -> _Strip | None:
    strip = getattr(renderer, _ATTR, None)
    if strip is None and create:
        strip = _Strip(plotter, renderer)
        setattr(renderer, _ATTR, strip)
    return strip


def show_color_bar(plotter, actor, title: str, name: str, font_px: int = 11, scale: float = 1.0, renderer=None):
    """Show (or update) the horizontal colour bar of ``actor``'s lookup table under the view.

    ``name`` is the layer's name (one bar per layer); returns the ``vtkScalarBarActor``.
    """
    from vtkmodules.vtkRenderingAnnotation import vtkScalarBarActor

    renderer = renderer or plotter.renderer
    strip = _strip(plotter, renderer, create=True)
    bar = strip.bars.get(name)
    if bar is None:
        bar = vtkScalarBarActor()
        bar.SetOrientationToHorizontal()
        bar.SetNumberOfLabels(5)
        bar.SetLabelFormat("%.3g")
        bar.SetBarRatio(0.28)
        bar.SetTextPositionToPrecedeScalarBar()
        bar.UnconstrainedFontSizeOn()
        strip.bars[name] = bar
        strip.strip.AddViewProp(bar)
    bar.SetLookupTable(actor.GetMapper().GetLookupTable())
    bar.SetTitle(title)
    strip.titles[name] = title
    font = max(6, int(round(font_px * scale)))
    for prop in (bar.GetTitleTextProperty(), bar.GetLabelTextProperty()):
        prop.SetColor(0.0, 0.0, 0.0)
        prop.SetFontSize(font)
        prop.BoldOff()
        prop.ItalicOff()
        prop.ShadowOff()
    strip.strip.SetBackground(*renderer.GetBackground())
    strip.layout()
    return bar


def remove_color_bar(plotter, name: str | None = None, renderer=None) -> None:
    """Remove layer ``name``'s colour bar (None: every bar and the legend); the view gets its full
    height back when the strip is empty."""
    renderer = renderer or plotter.renderer
    strip = _strip(plotter, renderer, create=False)
    if strip is None:
        return
    if name is None and strip.legend is not None:
        strip.strip.RemoveViewProp(strip.legend)
        strip.legend = None
    for key in [name] if name is not None else list(strip.bars):
        bar = strip.bars.pop(key, None)
        strip.titles.pop(key, None)
        if bar is not None:
            strip.strip.RemoveViewProp(bar)
    _close_if_empty(plotter, renderer, strip)


def _close_if_empty(plotter, renderer, strip: _Strip) -> None:
    if not strip.empty:
        strip.layout()
        return
    strip.close(plotter)
    setattr(renderer, _ATTR, None)


def show_legend(plotter, entries, font_px: int = 11, scale: float = 1.0, renderer=None):
    """Show a legend ``[(label, (r, g, b) floats), ...]`` in the strip under the view (left of any bar)."""
    from vtkmodules.vtkFiltersSources import vtkRegularPolygonSource
    from vtkmodules.vtkRenderingAnnotation import vtkLegendBoxActor

    renderer = renderer or plotter.renderer
    strip = _strip(plotter, renderer, create=True)
    if strip.legend is not None:
        strip.strip.RemoveViewProp(strip.legend)
    import numpy as np
    from vtkmodules.util.numpy_support import numpy_to_vtk

    legend = vtkLegendBoxActor()
    legend.SetNumberOfEntries(len(entries))
    legend.ScalarVisibilityOn()  # swatches coloured by their own scalars, text stays black
    for i, (label, color) in enumerate(entries):
        square = vtkRegularPolygonSource()
        square.SetNumberOfSides(4)
        square.Update()
        swatch = square.GetOutput()
        rgb = np.round(np.array(color, dtype=float).reshape(1, 3) * 255).astype(np.uint8)
        colours = numpy_to_vtk(np.repeat(rgb, swatch.GetNumberOfCells(), axis=0), deep=True)
        colours.SetName("colors")
        swatch.GetCellData().SetScalars(colours)
        legend.SetEntry(i, swatch, str(label), (0.0, 0.0, 0.0))
    legend.BorderOff()
    legend.UseBackgroundOff()
    legend.LockBorderOff()
    prop = legend.GetEntryTextProperty()
    prop.SetColor(0.0, 0.0, 0.0)
    prop.SetFontSize(max(6, int(round(font_px * scale))))
    prop.BoldOff()
    prop.ItalicOff()
    prop.ShadowOff()
    strip.legend = legend
    strip.strip.AddViewProp(legend)
    strip.layout()
    return legend


def remove_legend(plotter, renderer=None) -> None:
    """Remove the strip's legend (and the strip when nothing is left in it)."""
    renderer = renderer or plotter.renderer
    strip = _strip(plotter, renderer, create=False)
    if strip is None or strip.legend is None:
        return
    strip.strip.RemoveViewProp(strip.legend)
    strip.legend = None
    _close_if_empty(plotter, renderer, strip)


def legend_labels(plotter, renderer=None) -> list[str]:
    """The labels of the legend under the view (empty when none is shown)."""
    strip = _strip(plotter, renderer or plotter.renderer, create=False)
    if strip is None or strip.legend is None:
        return []
    return [strip.legend.GetEntryString(i) for i in range(strip.legend.GetNumberOfEntries())]


def color_bar_title(plotter, name: str | None = None, renderer=None) -> str | None:
    """The title of layer ``name``'s colour bar (None: of any bar), or None when no bar is shown."""
    strip = _strip(plotter, renderer or plotter.renderer, create=False)
    if strip is None or not strip.titles:
        return None
    if name is None:
        return next(iter(strip.titles.values()))
    return strip.titles.get(name)


def color_bar_viewport(plotter, renderer=None) -> tuple[float, float, float, float] | None:
    """Normalised ``(x0, y0, x1, y1)`` of the colour-bar strip, or None when no bar is shown."""
    strip = _strip(plotter, renderer or plotter.renderer, create=False)
    return None if strip is None else tuple(strip.strip.GetViewport())
