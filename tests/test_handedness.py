"""Global handedness fields: odd under a mirror, even under a rotation, of unit RMS."""

from __future__ import annotations

import numpy as np
import pytest

from sirf_viewer.engine.matching.correspondence import laplacian_eigenpairs
from sirf_viewer.engine.features.handedness import HandednessError, handedness_fields, pseudo_scalars

from conftest import icosphere


def _bumpy_sphere():
    V, F = icosphere(3)
    rng = np.random.default_rng(5)
    centres = rng.standard_normal((6, 3))
    centres /= np.linalg.norm(centres, axis=1, keepdims=True)
    bumps = sum(0.3 * np.exp(-8.0 * np.sum((V - c) ** 2, axis=1)) for c in centres)
    return V * (1.0 + bumps)[:, None] * [1.6, 1.0, 0.8], F


def _intrinsic_functions(V):
    """Stand-ins for intrinsic descriptors: any per-vertex values shared by a shape and its isometric copy."""
    rng = np.random.default_rng(1)
    return np.column_stack([np.sin(V @ rng.standard_normal(3)) for _ in range(3)])


def _fields(V, F, values):
    evals, evecs, mass = laplacian_eigenpairs(V, F, k=30)
    return handedness_fields(V, F, values, evals, evecs, mass, pairs=((0, 2), (1, 2)), times=(0.5, 2.0))


def test_fields_change_sign_under_a_mirror_and_not_under_a_rotation():
    V, F = _bumpy_sphere()
    values = _intrinsic_functions(V)
    h = _fields(V, F, values)
    assert h.shape == (V.shape[0], 4)
    mirrored = _fields(V * [-1.0, 1.0, 1.0], F[:, ::-1], values)  # same intrinsic shape, reflected
    np.testing.assert_allclose(mirrored, -h, atol=1e-6)
    angle = 0.7
    R = np.array([[np.cos(angle), -np.sin(angle), 0.0], [np.sin(angle), np.cos(angle), 0.0], [0.0, 0.0, 1.0]])
    rotated = _fields(V @ R.T, F, values)
    np.testing.assert_allclose(rotated, h, atol=1e-6)
    flipped_winding = _fields(V, F[:, ::-1], values)  # the outward normal is found anyway
    np.testing.assert_allclose(flipped_winding, h, atol=1e-6)


def test_fields_have_unit_rms_and_no_constant_part():
    V, F = _bumpy_sphere()
    evals, evecs, mass = laplacian_eigenpairs(V, F, k=30)
    h = handedness_fields(V, F, _intrinsic_functions(V), evals, evecs, mass, pairs=((0, 1),), times=(1.0,))
    np.testing.assert_allclose(np.sum(mass * h[:, 0] ** 2) / mass.sum(), 1.0, rtol=1e-9)
    assert abs(np.sum(mass * h[:, 0])) / mass.sum() < 1e-8


def test_pseudo_scalar_of_a_function_with_itself_is_zero():
    V, F = _bumpy_sphere()
    values = _intrinsic_functions(V)
    tau = pseudo_scalars(V, F, values, [(0, 0), (0, 1)])
    assert np.abs(tau[:, 0]).max() < 1e-12 and np.abs(tau[:, 1]).max() > 1e-3


def test_bad_columns_are_refused():
    V, F = _bumpy_sphere()
    evals, evecs, mass = laplacian_eigenpairs(V, F, k=10)
    with pytest.raises(HandednessError, match="column"):
        handedness_fields(V, F, _intrinsic_functions(V), evals, evecs, mass, pairs=((0, 5),))
    with pytest.raises(HandednessError, match="descriptors"):
        handedness_fields(V, F, np.zeros((3, 2)), evals, evecs, mass)


def test_default_fields_tell_left_from_right_between_two_human_poses(tosca_dir):
    """victoria25 -> victoria7 (TOSCA): every default field agrees in sign at ground-truth
    corresponding vertices and disagrees at mirror-image ones. (With the earlier long
    diffusion times, 0.1 / 0.5 / 2, the mean left/right correlation here was negative.)"""
    from sirf_viewer.engine.api.shape import ShapeAnalysis
    from sirf_viewer.engine.data.datasets import TOSCADataset

    dataset = TOSCADataset.open(tosca_dir)
    A, B = (ShapeAnalysis.from_file(dataset.mesh_path(name)) for name in ("victoria25", "victoria7"))
    fields_a, fields_b = A.handedness(), B.handedness()
    correlation = []
    for symmetric in (False, True):
        src, tgt = dataset.ground_truth("victoria25", "victoria7", A.mesh, B.mesh, symmetric=symmetric)
        correlation.append(np.mean(fields_a[src] * fields_b[tgt], axis=0))  # (21,), fields have unit RMS
    left_right = 0.5 * (correlation[0] - correlation[1])
    assert left_right.mean() > 0.3
    assert np.all(correlation[0] > 0) and np.all(correlation[1] < 0)
