"""The viewer model's correspondence-view state (no display): its surface style and go to vertex."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from conftest import icosphere

from sirf_viewer.engine.geometry.mesh import mesh_from_arrays
from sirf_viewer.engine.matching.pipeline import MatchResult
from sirf_viewer.model import CORRESPONDENCE, MatchState, ViewerModel


@dataclass
class Shape:
    mesh: object
    path: str = "x.off"


@pytest.fixture
def model():
    V, F = icosphere(2)
    m = ViewerModel(("SDF",))
    m.set_shape("A", Shape(mesh_from_arrays(V, F, "a")))
    m.set_shape("B", Shape(mesh_from_arrays(V, F, "b")))
    m.log = []
    m.events.representation.connect(lambda e: m.log.append(e.key))
    m.events.highlight.connect(lambda e: m.log.append("highlight"))
    return m


def test_the_correspondence_view_has_its_own_surface_style(model):
    model.set_representation(CORRESPONDENCE, "wireframe")
    assert model.representation(CORRESPONDENCE) == "wireframe" and model.representation("A") == "smooth"
    model.set_representation(CORRESPONDENCE, "wireframe")  # no change: no event
    model.set_representation("A", "flat")
    assert model.log == [CORRESPONDENCE, "A"] and model.representation(CORRESPONDENCE) == "wireframe"
    with pytest.raises(ValueError, match="representation must be one of"):
        model.set_representation(CORRESPONDENCE, "points")


def test_go_to_vertex_selects_the_match_nearest_to_a_file_id(model):
    with pytest.raises(ValueError, match="run Match first"):
        model.select_match_of_file_vertex(3)
    src = np.arange(0, model.sides["A"].mesh.n_vertices, 5)
    model.set_match(
        MatchState(None, MatchResult(src, src, "SI-RF", "raw"), shapes=(model.shape("A"), model.shape("B")))
    )
    V = model.sides["A"].mesh.vertices
    index = model.select_match_of_file_vertex(7)
    assert index == int(np.argmin(np.linalg.norm(V[src] - V[7], axis=1))) and model.match.highlight == index
    assert model.log == ["highlight"]
    with pytest.raises(ValueError, match="out of range"):
        model.select_match_of_file_vertex(10**6)
    assert model.match.highlight == index
