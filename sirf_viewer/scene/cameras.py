"""Linked cameras for views of shapes of different size and place.

Sharing one ``vtkCamera`` between two views blanks one of them whenever the meshes differ
in scale or position (the camera fits one shape only). Linked views here keep a camera
each and copy the *relative* pose: the viewing direction and view-up are copied as they
are, the focal point and the distance are mapped through each shape's bounding box
(centre and diagonal). A view that fits its shape therefore makes the other view fit its
own shape too, and a zoom onto a part of one shape zooms onto the same relative part of
the other.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Frame:
    """A shape's bounding-box ``centre (3,)`` and ``size`` (diagonal, mesh units)."""

    centre: np.ndarray
    size: float

    @classmethod
    def of(cls, vertices: np.ndarray) -> Frame:
        V = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
        lo, hi = V.min(axis=0), V.max(axis=0)
        return cls(centre=(lo + hi) / 2.0, size=float(np.linalg.norm(hi - lo)) or 1.0)


@dataclass(frozen=True)
class CameraPose:
    """``position``, ``focal_point``, ``view_up`` (each (3,) float64), ``parallel_scale`` (mesh units)."""

    position: np.ndarray
    focal_point: np.ndarray
    view_up: np.ndarray
    parallel_scale: float = 1.0


def get_pose(camera) -> CameraPose:
    """The pose of a ``vtkCamera``."""
    return CameraPose(
        np.array(camera.GetPosition(), float),
        np.array(camera.GetFocalPoint(), float),
        np.array(camera.GetViewUp(), float),
        float(camera.GetParallelScale()),
    )


def set_pose(camera, pose: CameraPose) -> None:
    """Apply ``pose`` to a ``vtkCamera``."""
    camera.SetPosition(*map(float, pose.position))
    camera.SetFocalPoint(*map(float, pose.focal_point))
    camera.SetViewUp(*map(float, pose.view_up))
    camera.SetParallelScale(float(pose.parallel_scale))


def transfer_pose(pose: CameraPose, source: Frame, target: Frame) -> CameraPose:
    """The pose that shows ``target`` as ``pose`` shows ``source`` (same direction, scaled distances)."""
    ratio = target.size / source.size
    focal = target.centre + (pose.focal_point - source.centre) * ratio
    position = focal + (pose.position - pose.focal_point) * ratio
    return CameraPose(position, focal, pose.view_up.copy(), pose.parallel_scale * ratio)


def fit_pose(
    frame: Frame, toward: np.ndarray, view_up: np.ndarray, view_angle_deg: float = 30.0, margin: float = 1.05
) -> CameraPose:
    """A pose looking at ``frame`` from direction ``toward`` with the whole bounding sphere in view.

    ``toward`` is the unit vector from the shape to the camera; the distance is chosen so the
    bounding sphere (radius ``size / 2``) fits the view angle with ``margin`` to spare.
    """
    toward = np.asarray(toward, dtype=np.float64)
    toward = toward / (np.linalg.norm(toward) or 1.0)
    up = np.asarray(view_up, dtype=np.float64)
    up = up - toward * float(up @ toward)
    up = up / (np.linalg.norm(up) or 1.0)
    radius = frame.size / 2.0
    distance = margin * radius / np.sin(np.radians(view_angle_deg) / 2.0)
    return CameraPose(frame.centre + toward * distance, frame.centre.copy(), up, margin * radius)
