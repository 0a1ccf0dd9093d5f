"""The viewer's state, without Qt or pyvista (napari's ``ViewerModel`` pattern).

The Qt window (:mod:`sirf_viewer.gui.main_window`) subscribes to :attr:`ViewerModel.events`,
draws what the model holds and hands user actions back as method calls. Everything a user
can change -- the two shapes, the selected vertex and its rings, ring parameters, shading
(descriptor, colormap, colour range, surface style), the match shown, its selected point,
the error threshold and the number of lines -- lives here, so its rules are tested without a
display (tests/test_model.py).

Events (each carries the keyword arguments named):

* ``shape(key)``: a shape was loaded into side ``key`` ("A" or "B") or cleared;
* ``values(key)``: its per-vertex descriptors arrived;
* ``selection(key)``: the selected vertex of side ``key`` changed (rings are now stale);
* ``rings(key)``: the rings of the selected vertex arrived;
* ``ring_settings()``, ``shading(keys)``, ``representation(key)``;
* ``match()``: a match was shown or cleared; ``highlight()``: its selected point or the feature
  distances changed; ``threshold()``: the threshold or the number of lines changed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from .events import EmitterGroup

if TYPE_CHECKING:  # engine types, named only (the model imports no engine module at run time)
    from sirf_viewer.engine.api.viewer import (
        FeatureField,
        GroundTruth,
        LoadedShape,
        MatchSettings,
        RingResult,
    )
    from sirf_viewer.engine.matching.pipeline import MatchResult

SIDES = ("A", "B")
CORRESPONDENCE = "correspondence"  # the key of the correspondence view (where a view is meant)
RANGE_MODES = ("shared", "auto", "manual")
REPRESENTATIONS = ("smooth", "flat", "wireframe")
AUTO_PERCENTILES = (2.0, 98.0)


@dataclass
class ShapeState:
    """One side: the loaded shape (engine ``LoadedShape``), its descriptors, selection and rings."""

    shape: LoadedShape | None = None
    values: np.ndarray | None = None  # (n_vertices, n_descriptors) float64
    picked: int | None = None  # selected cleaned vertex id
    rings: RingResult | None = None  # the rings of ``picked``
    representation: str = "smooth"

    @property
    def mesh(self):
        return None if self.shape is None else self.shape.mesh


@dataclass
class RingSettings:
    """Nr, Ns and the outer radius as a fraction of the geodesic diameter (paper: 4, 80, 0.08)."""

    n_rings: int = 4
    n_samples: int = 80
    radius: float = 0.08

    def check(self) -> None:
        if self.n_rings < 1:
            raise ValueError(f"Nr must be at least 1, got {self.n_rings}")
        if self.n_samples < 3:
            raise ValueError(f"Ns must be at least 3, got {self.n_samples}")
        if not 0.0 < self.radius < 1.0:
            raise ValueError(f"ring radius must be in (0, 1) of the diameter, got {self.radius}")


@dataclass
class Shading:
    """Which descriptor colours the shapes and how.

    ``range_mode``: ``"shared"`` (one range over A and B, so equal colours mean equal values),
    ``"auto"`` (each shape its own 2nd-98th percentile) or ``"manual"`` (``manual_range``).
    """

    descriptor: int = 0
    cmap: str = "viridis"
    color_bar: bool = True
    range_mode: str = "shared"
    manual_range: tuple[float, float] = (0.0, 1.0)


@dataclass
class MatchState:
    """The match shown in the correspondence view.

    ``errors`` (n_matches,) are geodesic errors as fractions of B's diameter (None: no ground
    truth); ``highlight`` indexes the selected match; ``field`` is the engine ``FeatureField``
    (None until computed) from which ``distance_b`` (n_vertices_b,) is taken.
    """

    settings: MatchSettings
    result: MatchResult
    errors: np.ndarray | None = None
    highlight: int | None = None
    field: FeatureField | None = None
    distance_b: np.ndarray | None = None
    shapes: tuple = ()  # the (A, B) LoadedShapes it was computed on


def _percentiles(values: np.ndarray) -> tuple[float, float] | None:
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return None
    lo, hi = np.percentile(finite, AUTO_PERCENTILES)
    return float(lo), float(hi)


class ViewerModel:
    """The state of a two-shape viewing session.

    Parameters
    ----------
    descriptor_names : sequence of str
        Names of the per-vertex descriptor columns (engine ``DESCRIPTOR_NAMES``).
    """

    def __init__(self, descriptor_names) -> None:
        self.descriptor_names = tuple(descriptor_names)
        self.events = EmitterGroup(
            "shape",
            "values",
            "selection",
            "rings",
            "ring_settings",
            "shading",
            "representation",
            "match",
            "highlight",
            "threshold",
        )
        self.sides: dict[str, ShapeState] = {key: ShapeState() for key in SIDES}
        self.rings = RingSettings()
        self.shading = Shading()
        self.match: MatchState | None = None
        self.threshold = 0.15
        self.n_lines = 150
        #: surface style of the two shapes in the correspondence view (one of REPRESENTATIONS)
        self.correspondence_representation = "smooth"
        self.ground_truth: GroundTruth | None = None

    # ------------------------------------------------------------ shapes

    def shape(self, key: str) -> LoadedShape | None:
        return self.sides[key].shape

    def set_shape(self, key: str, shape: LoadedShape | None) -> None:
        """Show ``shape`` on side ``key``; its old values, selection and rings go, and so does the match."""
        self.sides[key] = ShapeState(shape=shape, representation=self.sides[key].representation)
        self.events.shape(key=key)
        self.clear_match()

    def set_values(self, key: str, shape: LoadedShape, values: np.ndarray) -> bool:
        """Per-vertex descriptors of ``shape``; ignored (False) when side ``key`` shows another shape."""
        side = self.sides[key]
        if side.shape is not shape:
            return False
        side.values = np.asarray(values, dtype=np.float64)
        self.events.values(key=key)
        return True

    def both_loaded(self) -> bool:
        return all(self.sides[k].shape is not None for k in SIDES)

    # --------------------------------------------------------- selection

    def select_vertex(self, key: str, vertex: int | None) -> None:
        """Select cleaned vertex ``vertex`` of side ``key`` (None clears); raises ValueError out of range."""
        side = self.sides[key]
        if vertex is not None:
            n = side.mesh.n_vertices if side.shape is not None else 0
            if not 0 <= int(vertex) < n:
                raise ValueError(
                    f"shape {key}: vertex {vertex} is out of range (0..{n - 1})" if n else f"shape {key} is not loaded"
                )
            vertex = int(vertex)
        side.picked, side.rings = vertex, None
        self.events.selection(key=key)

    def set_rings(self, key: str, shape: LoadedShape, vertex: int, rings: RingResult) -> bool:
        """Rings of ``vertex`` on ``shape``; ignored (False) when stale (another shape or vertex)."""
        side = self.sides[key]
        if side.shape is not shape or side.picked != vertex:
            return False
        side.rings = rings
        self.events.rings(key=key)
        return True

    def file_id(self, key: str, vertex: int) -> int:
        """The 0-based id in the file of cleaned vertex ``vertex`` of side ``key`` (what users type)."""
        return int(self.sides[key].mesh.original_ids[int(vertex)])

    def select_file_vertex(self, key: str, file_id: int) -> int:
        """Select the vertex with 0-based file id ``file_id`` (go to vertex); returns its cleaned id.

        Raises ValueError (naming the shape and the id) when it is out of range or was removed on load.
        """
        side = self.sides[key]
        if side.shape is None:
            raise ValueError(f"shape {key} is not loaded")
        vertex = int(side.mesh.clean_ids([int(file_id)])[0])
        self.select_vertex(key, vertex)
        return vertex

    def set_ring_settings(
        self, n_rings: int | None = None, n_samples: int | None = None, radius: float | None = None
    ) -> bool:
        """Change Nr / Ns / radius; emits ``ring_settings`` only when something changed (returns that)."""
        new = RingSettings(
            self.rings.n_rings if n_rings is None else int(n_rings),
            self.rings.n_samples if n_samples is None else int(n_samples),
            self.rings.radius if radius is None else float(radius),
        )
        new.check()
        if new == self.rings:
            return False
        self.rings = new
        for side in self.sides.values():
            side.rings = None
        self.events.ring_settings()
        return True

    # ----------------------------------------------------------- shading

    def set_shading(self, **changes: Any) -> bool:
        """Change fields of :class:`Shading` (``descriptor``, ``cmap``, ``color_bar``, ``range_mode``,
        ``manual_range``); emits ``shading`` when something changed."""
        current = self.shading
        for name, value in changes.items():
            if not hasattr(current, name):
                raise TypeError(f"unknown shading field {name!r}")
        if "range_mode" in changes and changes["range_mode"] not in RANGE_MODES:
            raise ValueError(f"range mode must be one of {RANGE_MODES}, got {changes['range_mode']!r}")
        if "manual_range" in changes:
            lo, hi = (float(v) for v in changes["manual_range"])
            if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo):
                raise ValueError(f"colour range needs min < max, got {lo:g} .. {hi:g}")
            changes["manual_range"] = (lo, hi)
        if "descriptor" in changes and not 0 <= int(changes["descriptor"]) < len(self.descriptor_names):
            raise ValueError(f"descriptor index {changes['descriptor']} out of range")
        new = Shading(**{**current.__dict__, **changes})
        if new == current:
            return False
        self.shading = new
        self.events.shading(keys=SIDES)
        return True

    def descriptor_name(self) -> str:
        return self.descriptor_names[self.shading.descriptor]

    def scalars(self, key: str) -> np.ndarray | None:
        """(n_vertices,) values of the shown descriptor on side ``key`` (None before they arrive)."""
        values = self.sides[key].values
        return None if values is None else values[:, self.shading.descriptor]

    def color_range(self, key: str) -> tuple[float, float] | None:
        """The (min, max) colour range of side ``key`` under the range mode (None without values).

        ``shared``: the union of both shapes' 2nd-98th percentile ranges when both have values
        (the same descriptor colours both), else the shape's own; ``auto``: the shape's own;
        ``manual``: the typed range.
        """
        own = self.scalars(key)
        if own is None:
            return None
        mode = self.shading.range_mode
        if mode == "manual":
            return self.shading.manual_range
        ranges = [_percentiles(own)]
        if mode == "shared":
            other = self.scalars("B" if key == "A" else "A")
            if other is not None:
                ranges.append(_percentiles(other))
        ranges = [r for r in ranges if r is not None]
        if not ranges:
            return None
        lo, hi = min(r[0] for r in ranges), max(r[1] for r in ranges)
        return (lo, hi) if hi > lo else (lo, lo + 1.0)

    def representation(self, key: str) -> str:
        """Surface style of view ``key`` ("A", "B" or "correspondence")."""
        return self.correspondence_representation if key == CORRESPONDENCE else self.sides[key].representation

    def set_representation(self, key: str, representation: str) -> None:
        """Surface style of view ``key`` ("A", "B" or "correspondence"); emits ``representation(key=...)``."""
        if representation not in REPRESENTATIONS:
            raise ValueError(f"representation must be one of {REPRESENTATIONS}, got {representation!r}")
        if self.representation(key) == representation:
            return
        if key == CORRESPONDENCE:
            self.correspondence_representation = representation
        else:
            self.sides[key].representation = representation
        self.events.representation(key=key)

    # ------------------------------------------------------------- match

    def set_match(self, match: MatchState | None) -> None:
        """Show ``match`` (None clears it)."""
        self.match = match
        self.events.match()

    def clear_match(self) -> None:
        if self.match is not None:
            self.set_match(None)

    def match_applies(self, shape_a: LoadedShape, shape_b: LoadedShape) -> bool:
        """True when A and B still show ``shape_a`` and ``shape_b`` (a result for them may be shown)."""
        return self.sides["A"].shape is shape_a and self.sides["B"].shape is shape_b

    def select_match_near(self, vertex: int) -> int | None:
        """Select the match whose A point is nearest to A's vertex ``vertex``; returns its index."""
        mv = self.match
        if mv is None:
            return None
        V = self.sides["A"].mesh.vertices
        src = np.asarray(mv.result.source_vertices)
        d = np.einsum("ij,ij->i", V[src] - V[int(vertex)], V[src] - V[int(vertex)])
        mv.highlight = int(np.argmin(d))
        self._update_distance()
        self.events.highlight()
        return mv.highlight

    def select_match_of_file_vertex(self, file_id: int) -> int:
        """Select the match whose A point is nearest to A's vertex with 0-based file id ``file_id``
        (go to vertex in the correspondence view); returns the match's index.

        Raises ValueError (naming the id) without a match or when the id is not a vertex of A.
        """
        if self.match is None:
            raise ValueError("no correspondence shown yet: run Match first")
        vertex = int(self.sides["A"].mesh.clean_ids([int(file_id)])[0])
        return int(self.select_match_near(vertex))

    def set_feature_field(self, match: MatchState, feature_field: FeatureField) -> bool:
        """The feature field of ``match`` arrived; ignored (False) when another match is shown."""
        if self.match is not match:
            return False
        match.field = feature_field
        self._update_distance()
        if match.highlight is not None:
            self.events.highlight()
        return True

    def _update_distance(self) -> None:
        mv = self.match
        if mv is None or mv.field is None or mv.highlight is None:
            if mv is not None:
                mv.distance_b = None
            return
        vertex = int(np.asarray(mv.result.source_vertices)[mv.highlight])
        mv.distance_b = mv.field.distances_from(vertex, self.sides["A"].mesh.vertices)

    def set_threshold(self, threshold: float | None = None, n_lines: int | None = None) -> bool:
        """Change the correct/wrong threshold and/or the number of lines drawn; emits ``threshold``."""
        new_t = self.threshold if threshold is None else float(threshold)
        new_n = self.n_lines if n_lines is None else int(n_lines)
        if not 0.0 <= new_t <= 1.0:
            raise ValueError(f"threshold must be in [0, 1], got {new_t}")
        if (new_t, new_n) == (self.threshold, self.n_lines):
            return False
        self.threshold, self.n_lines = new_t, new_n
        self.events.threshold()
        return True

    def accuracy(self) -> float | None:
        """Fraction of all matches with error <= threshold (None without a match or ground truth)."""
        if self.match is None or self.match.errors is None:
            return None
        errors = np.asarray(self.match.errors)
        return float(np.mean(errors <= self.threshold)) if errors.size else 0.0

    # ------------------------------------------------------------ readout

    def readout(self, key: str, vertex: int | None) -> str:
        """The status-bar text for the cursor over vertex ``vertex`` of side ``key`` ("" over nothing).

        The vertex's id in the file, the shown descriptor's value; after a match, on A the matched
        point nearest to the vertex and its match on B (with ground truth: its error); on B the
        feature distance to the selected match's A point when it is known.
        """
        side = self.sides[key]
        if vertex is None or side.shape is None:
            return ""
        vertex = int(vertex)
        parts = [f"{key}: vertex {self.file_id(key, vertex)}"]
        values = self.scalars(key)
        if values is not None:
            parts.append(f"{self.descriptor_name()} = {values[vertex]:.4g}")
        mv = self.match
        if mv is not None and key == "A":
            src = np.asarray(mv.result.source_vertices)
            V = side.mesh.vertices
            k = int(np.argmin(np.einsum("ij,ij->i", V[src] - V[vertex], V[src] - V[vertex])))
            target = int(np.asarray(mv.result.target_vertices)[k])
            where = "" if int(src[k]) == vertex else f" (of the nearest matched point {self.file_id('A', src[k])})"
            text = f"match -> B vertex {self.file_id('B', target)}{where}"
            if mv.errors is not None and np.isfinite(mv.errors[k]):
                verdict = "correct" if mv.errors[k] <= self.threshold else "wrong"
                text += f", error {mv.errors[k]:.3f} of the diameter ({verdict})"
            parts.append(text)
        elif mv is not None and key == "B" and mv.distance_b is not None:
            parts.append(f"feature distance {mv.distance_b[vertex]:.3g}")
        return "  |  ".join(parts)
