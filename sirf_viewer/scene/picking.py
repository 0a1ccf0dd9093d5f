"""Pick what the user sees: the front surface under a pixel, then the nearest vertex of that face.

A point picker (``vtkPointPicker``) returns the vertex closest to the pick *ray*, which is often a
vertex on the far side of the shape. :class:`SurfacePicker` casts the camera ray through the pixel
(near to far clipping plane) into a ``vtkStaticCellLocator`` of the shape's triangles, which
returns the first triangle along the ray, i.e. the visible surface; the picked vertex is the
corner of that triangle nearest to the hit point. (A ``vtkCellPicker`` gives the same hit but
tested every triangle: 0.1 s per pick at 150k faces, against well under a millisecond.) Plain
VTK: works in the Qt window and in an off-screen plotter alike.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Pick:
    """One pick: ``vertex`` (id in the actor's dataset), ``face`` (cell id), ``point`` (3,) hit position."""

    vertex: int
    face: int
    point: np.ndarray


class SurfacePicker:
    """Ray picks against one actor of one renderer.

    Parameters
    ----------
    renderer : vtkRenderer
        The renderer whose camera defines the ray.
    actor : vtkActor
        The surface actor (a triangle mesh); its dataset must stay the same object while the
        picker is used (make a new picker when the actor's mesh is replaced).
    """

    def __init__(self, renderer, actor) -> None:
        from vtkmodules.vtkCommonDataModel import vtkStaticCellLocator

        self.renderer = renderer
        self.actor = actor
        mapper = actor.GetMapper()
        mapper.Update()  # a mapper fed through a pipeline (shaded with scalars) is empty until it runs
        dataset = getattr(mapper, "dataset", None) or mapper.GetInputDataObject(0, 0)
        self._points = np.asarray(_points_of(dataset))
        self._faces = _faces_of(dataset)
        if len(self._faces) == 0:
            raise ValueError("SurfacePicker needs an actor with triangles")
        locator = vtkStaticCellLocator()
        locator.SetDataSet(dataset)
        locator.BuildLocator()
        self._locator = locator

    def pick(self, x: float, y: float) -> Pick | None:
        """The front surface at display pixel ``(x, y)`` (VTK convention: origin bottom-left), or None."""
        from vtkmodules.vtkCommonCore import reference

        near, far = self._ray(float(x), float(y))
        t, point, pcoords = reference(0.0), [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
        sub_id, cell = reference(0), reference(-1)
        if not self._locator.IntersectWithLine(near, far, 1e-9, t, point, pcoords, sub_id, cell):
            return None
        face = int(cell)
        if face < 0 or face >= len(self._faces):
            return None
        point = np.asarray(point, dtype=np.float64)
        corners = self._faces[face]
        d = np.linalg.norm(self._points[corners] - point, axis=1)
        return Pick(vertex=int(corners[int(np.argmin(d))]), face=face, point=point)

    def _ray(self, x: float, y: float) -> tuple[list, list]:
        """World points of pixel ``(x, y)`` on the near and far clipping planes (actor at identity)."""
        ends = []
        for z in (0.0, 1.0):
            self.renderer.SetDisplayPoint(x, y, z)
            self.renderer.DisplayToWorld()
            w = self.renderer.GetWorldPoint()
            ends.append([w[0] / w[3], w[1] / w[3], w[2] / w[3]])
        return ends[0], ends[1]


def _points_of(dataset) -> np.ndarray:
    from vtkmodules.util.numpy_support import vtk_to_numpy

    return vtk_to_numpy(dataset.GetPoints().GetData()).astype(np.float64)


def _faces_of(dataset) -> np.ndarray:
    """(n_faces, 3) int64 triangle corners of a triangle-only polydata."""
    from vtkmodules.util.numpy_support import vtk_to_numpy

    polys = dataset.GetPolys()
    offsets = vtk_to_numpy(polys.GetOffsetsArray()).astype(np.int64)
    conn = vtk_to_numpy(polys.GetConnectivityArray()).astype(np.int64)
    if offsets.size > 1 and not np.all(np.diff(offsets) == 3):
        raise ValueError("SurfacePicker needs a triangle mesh")
    return conn.reshape(-1, 3)


def world_to_display(renderer, point) -> tuple[float, float, float]:
    """Display coordinates ``(x, y, depth)`` of world ``point (3,)`` (origin bottom-left, depth in [0, 1])."""
    renderer.SetWorldPoint(float(point[0]), float(point[1]), float(point[2]), 1.0)
    renderer.WorldToDisplay()
    x, y, z = renderer.GetDisplayPoint()
    return float(x), float(y), float(z)


def screen_bounds(renderer, points: np.ndarray) -> tuple[float, float, float, float]:
    """``(x_min, y_min, x_max, y_max)`` display-pixel box of ``points (n, 3)`` (a subsample is enough)."""
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    step = max(1, len(P) // 4000)
    xy = np.array([world_to_display(renderer, p)[:2] for p in P[::step]])
    return float(xy[:, 0].min()), float(xy[:, 1].min()), float(xy[:, 0].max()), float(xy[:, 1].max())
