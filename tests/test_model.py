"""The Qt-free ViewerModel: events, selection, colour ranges, threshold, readout, feature distances."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from conftest import icosphere

from sirf_viewer.engine.geometry.mesh import mesh_from_arrays
from sirf_viewer.engine.api.viewer import FeatureField
from sirf_viewer.model import MatchState, ViewerModel
from sirf_viewer.model.events import EmitterGroup

NAMES = ("SDF", "SI-HKS 1", "AGD")


@dataclass
class FakeShape:
    mesh: object
    path: str = "x.off"


@dataclass
class FakeMatch:
    source_vertices: np.ndarray
    target_vertices: np.ndarray


@pytest.fixture
def model():
    V, F = icosphere(2)
    m = ViewerModel(NAMES)
    log: list = []
    for name in m.events.names:
        getattr(m.events, name).connect(lambda e: log.append((e.type, getattr(e, "key", None))))
    m.log = log
    m.set_shape("A", FakeShape(mesh_from_arrays(V, F, "a")))
    m.set_shape("B", FakeShape(mesh_from_arrays(2.0 * V, F, "b")))
    log.clear()
    return m


def test_emitter_group_calls_callbacks_in_order_and_disconnects():
    group = EmitterGroup("x")
    seen = []
    first = group.x.connect(lambda e: seen.append(("first", e.value)))
    group.x.connect(lambda e: seen.append(("second", e.value)))
    group.x(value=3)
    group.x.disconnect(first)
    group.x(value=4)
    assert seen == [("first", 3), ("second", 3), ("second", 4)]
    group.disconnect_all()
    group.x(value=5)
    assert len(seen) == 3


def test_new_shape_clears_selection_rings_values_and_match(model):
    shape_a = model.shape("A")
    model.select_vertex("A", 5)
    assert model.set_rings("A", shape_a, 5, "rings") and model.sides["A"].rings == "rings"
    model.set_match(MatchState(None, FakeMatch(np.arange(3), np.arange(3))))
    model.log.clear()
    V, F = icosphere(1)
    model.set_shape("A", FakeShape(mesh_from_arrays(V, F, "c")))
    assert model.sides["A"].picked is None and model.sides["A"].rings is None and model.match is None
    assert model.log == [("shape", "A"), ("match", None)]
    assert not model.set_rings("A", shape_a, 5, "late")  # a stale result is dropped
    assert not model.set_values("A", shape_a, np.zeros((12, 3)))
    assert model.sides["A"].values is None


def test_selection_validates_and_makes_rings_stale(model):
    with pytest.raises(ValueError, match="out of range"):
        model.select_vertex("A", 10**6)
    model.select_vertex("A", 3)
    shape = model.shape("A")
    assert not model.set_rings("A", shape, 4, "other vertex")  # rings of a vertex no longer selected
    assert model.set_rings("A", shape, 3, "ok")
    model.select_vertex("A", 7)
    assert model.sides["A"].rings is None
    assert ("selection", "A") in model.log and ("rings", "A") in model.log


def test_go_to_vertex_uses_file_ids(model):
    assert model.select_file_vertex("B", 11) == int(model.shape("B").mesh.clean_ids([11])[0])
    with pytest.raises(ValueError):
        model.select_file_vertex("B", 10**6)


def test_ring_settings_validate_and_emit_only_on_change(model):
    assert not model.set_ring_settings(4, 80, 0.08)
    assert model.set_ring_settings(radius=0.1)
    assert model.log.count(("ring_settings", None)) == 1
    with pytest.raises(ValueError, match="Nr"):
        model.set_ring_settings(n_rings=0)
    assert model.rings.radius == 0.1 and model.rings.n_rings == 4


def test_colour_range_shared_auto_and_manual(model):
    n = model.shape("A").mesh.n_vertices
    a = np.column_stack([np.linspace(0, 1, n)] * 3)
    b = np.column_stack([np.linspace(2, 4, n)] * 3)
    model.set_values("A", model.shape("A"), a)
    assert model.color_range("B") is None  # no values yet
    model.set_values("B", model.shape("B"), b)
    lo, hi = model.color_range("A")
    assert model.color_range("B") == (lo, hi)  # shared by default: one range for both
    assert lo == pytest.approx(0.02) and hi == pytest.approx(2 + 2 * 0.98)
    assert model.set_shading(range_mode="auto")
    assert model.color_range("A") == pytest.approx((0.02, 0.98))
    assert model.color_range("B") == pytest.approx((2.04, 3.96))
    model.set_shading(range_mode="manual", manual_range=(0.5, 0.6))
    assert model.color_range("A") == model.color_range("B") == (0.5, 0.6)
    with pytest.raises(ValueError, match="min < max"):
        model.set_shading(manual_range=(1.0, 1.0))
    with pytest.raises(ValueError):
        model.set_shading(range_mode="bogus")
    assert not model.set_shading(range_mode="manual")  # unchanged: no event
    model.set_shading(descriptor=2)
    assert np.allclose(model.scalars("A"), a[:, 2]) and model.descriptor_name() == "AGD"


def test_threshold_accuracy_and_readout(model):
    ma, mb = model.shape("A").mesh, model.shape("B").mesh
    src = np.array([0, 5, 9])
    errors = np.array([0.01, 0.2, 0.5])
    model.set_values("A", model.shape("A"), np.full((ma.n_vertices, 3), 0.25))
    model.set_match(MatchState(None, FakeMatch(src, src + 1), errors=errors))
    assert model.accuracy() == pytest.approx(1 / 3)
    assert model.set_threshold(0.3)
    assert model.accuracy() == pytest.approx(2 / 3)
    with pytest.raises(ValueError):
        model.set_threshold(2.0)
    text = model.readout("A", 5)
    assert "A: vertex 5" in text and "SDF = 0.25" in text
    assert "match -> B vertex 6" in text and "error 0.200" in text and "correct" in text
    near = model.readout("A", int(np.argmin(np.linalg.norm(ma.vertices - ma.vertices[9] * 0.99, axis=1))))
    assert "B vertex 10" in near
    assert model.readout("B", 3) == "B: vertex 3"  # no values and no distances on B yet
    assert model.readout("A", None) == ""
    del mb


def test_selected_match_takes_feature_distances_from_the_field(model):
    ma, mb = model.shape("A").mesh, model.shape("B").mesh
    src = np.arange(0, ma.n_vertices, 3)
    state = MatchState(None, FakeMatch(src, src))
    model.set_match(state)
    k = model.select_match_near(int(src[4]) + 1 if int(src[4]) + 1 < ma.n_vertices else int(src[4]))
    assert k is not None and state.distance_b is None  # no field yet: nothing to shade
    features_a = ma.vertices[src]
    targets = np.arange(mb.n_vertices)
    field = FeatureField(src, features_a, mb.vertices[targets] / 2.0, targets)
    model.log.clear()
    assert model.set_feature_field(state, field)
    assert model.log == [("highlight", None)]
    expected = np.linalg.norm(
        mb.vertices / 2.0 - features_a[np.argmin(np.linalg.norm(ma.vertices[src] - ma.vertices[int(src[k])], axis=1))],
        axis=1,
    )
    assert np.allclose(state.distance_b, expected)
    assert "feature distance" in model.readout("B", 0)
    other = MatchState(None, FakeMatch(src, src))
    assert not model.set_feature_field(other, field)  # not the match shown
