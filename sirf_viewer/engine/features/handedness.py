"""Global handedness fields: smooth, intrinsic functions that change sign under a mirror.

Every SI-RF channel is intrinsic and ``|FFT|`` is blind to the ring's direction, so the
paper's feature cannot tell a left hand from a right hand. On an oriented surface the
pseudo-scalar

    tau_fg(x) = n(x) . (grad f(x) x grad g(x))          (= <J grad f, grad g>)

of two intrinsic functions ``f, g`` is intrinsic too, but it *changes sign* under an
orientation-reversing isometry (a mirror). Locally it is noisy (gradients of nearby
descriptors are often almost parallel); its heat-diffused version

    h_fg,t = sum_{k >= 1} exp(-t lambda_k / lambda_1) <tau_fg, phi_k>_M phi_k

smooths and pools it (in the eigenfunctions given, 100 in ``ShapeAnalysis``, at the short
times of :data:`DEFAULT_TIMES`): on a shape with a left/right symmetry ``h`` is an odd
function of the symmetry, positive on one side and negative on the other, and it is
unchanged (up to the pose's deviation from an isometry) by orientation-preserving
deformations. The constant eigenvector is left out (``tau`` integrates to 0 on a closed
surface), and every field is divided by its area-weighted RMS (so it is scale invariant).

Used here as a per-point block appended to SI-RF for matching (beyond the paper). ``f`` is
the AGD and ``g`` each of the other descriptor channels (SDF, 6 SI-HKS) of
:func:`~.descriptors.vertex_descriptors`; ``t`` in 0.0025, 0.005, 0.01 (see
:data:`DEFAULT_TIMES`).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from sirf_viewer.engine.geometry.ops import outward_sign

DEFAULT_PAIRS: tuple[tuple[int, int], ...] = tuple((k, 7) for k in range(7))  # (SDF | SI-HKS_k, AGD)
#: Short times only: measured on 10 TOSCA pairs (all 8 classes), the fields' correlation between
#: ground-truth corresponding points, less that between mirror-image points, is 0.53 / 0.49 /
#: 0.42 at t = 0.0025 / 0.005 / 0.01, but 0.12 / 0.10 / 0.01 at the earlier 0.1 / 0.5 / 2 (with an
#: even part of 0.14 / 0.27 / 0.61, and the sign reversed on human poses from t = 0.05): long
#: diffusion leaves the pose-dependent part of the lowest eigenfunctions, not left and right.
DEFAULT_TIMES: tuple[float, ...] = (0.0025, 0.005, 0.01)
N_FIELDS = len(DEFAULT_PAIRS) * len(DEFAULT_TIMES)  # columns of the default fields (21)


class HandednessError(ValueError):
    """Inputs of the handedness fields do not fit (names the parameter and the problem)."""


def face_gradients(
    vertices: np.ndarray, faces: np.ndarray, values: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-face gradients of piecewise-linear functions.

    Parameters
    ----------
    vertices : (n_vertices, 3) float64
    faces : (n_faces, 3) int64
    values : (n_vertices, c) float64
        ``c`` functions, one per column.

    Returns
    -------
    gradients : (n_faces, c, 3) float64, units of ``values`` per mesh unit
    unit_normals : (n_faces, 3) float64, from the face winding
    areas : (n_faces,) float64
    """
    V, F = np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)
    f = np.asarray(values, dtype=np.float64)
    e0, e1, e2 = V[F[:, 2]] - V[F[:, 1]], V[F[:, 0]] - V[F[:, 2]], V[F[:, 1]] - V[F[:, 0]]
    normal = np.cross(e2, -e1)
    double_area = np.maximum(np.linalg.norm(normal, axis=1), 1e-300)
    unit = normal / double_area[:, None]
    rot = [np.cross(unit, e) / double_area[:, None] for e in (e0, e1, e2)]  # (n_faces, 3) each
    grads = sum(f[F[:, c]][:, :, None] * rot[c][:, None, :] for c in range(3))
    return grads, unit, 0.5 * double_area


def pseudo_scalars(
    vertices: np.ndarray, faces: np.ndarray, values: np.ndarray, pairs: Sequence[tuple[int, int]]
) -> np.ndarray:
    """``n . (grad f x grad g)`` for column pairs of ``values``, averaged onto vertices.

    The normal is the outward one (the sign of the enclosed volume fixes the winding).

    Returns
    -------
    (n_vertices, n_pairs) float64
    """
    V, F = np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)
    grads, unit, area = face_gradients(V, F, values)
    outward = outward_sign(V, F)
    tau = np.stack(
        [outward * np.einsum("ij,ij->i", unit, np.cross(grads[:, a], grads[:, b])) for a, b in pairs], axis=1
    )  # (n_faces, P)
    n = V.shape[0]
    total = np.zeros((n, tau.shape[1]))
    weight = np.zeros(n)
    for corner in range(3):
        np.add.at(total, F[:, corner], tau * area[:, None])
        np.add.at(weight, F[:, corner], area)
    return total / np.maximum(weight, 1e-300)[:, None]


def diffuse(fields: np.ndarray, evals: np.ndarray, evecs: np.ndarray, mass: np.ndarray, time: float) -> np.ndarray:
    """Heat-diffuse fields in the Laplace-Beltrami basis, without the constant component.

    Parameters
    ----------
    fields : (n_vertices, c) float64
    evals : (k,) float64 ascending, ``evals[0] ~ 0``
    evecs : (n_vertices, k) float64, M-orthonormal
    mass : (n_vertices,) float64 lumped vertex areas
    time : float
        Diffusion time in units of ``1 / lambda_1`` (scale invariant).

    Returns
    -------
    (n_vertices, c) float64
    """
    evals = np.asarray(evals, dtype=np.float64)
    if evals.size < 2 or not evals[1] > 0:
        raise HandednessError("diffusion needs at least 2 eigenpairs with lambda_1 > 0")
    phi = np.asarray(evecs, dtype=np.float64)[:, 1:]
    coeffs = phi.T @ (np.asarray(mass, dtype=np.float64)[:, None] * fields)
    return phi @ (np.exp(-float(time) * evals[1:] / evals[1])[:, None] * coeffs)


def handedness_fields(
    vertices: np.ndarray,
    faces: np.ndarray,
    descriptors: np.ndarray,
    evals: np.ndarray,
    evecs: np.ndarray,
    mass: np.ndarray,
    pairs: Sequence[tuple[int, int]] = DEFAULT_PAIRS,
    times: Sequence[float] = DEFAULT_TIMES,
) -> np.ndarray:
    """Per-vertex handedness fields (odd under a mirror), each of unit area-weighted RMS.

    Parameters
    ----------
    vertices : (n_vertices, 3) float64, faces : (n_faces, 3) int64
        A closed, consistently oriented mesh (on an open one ``tau`` has boundary terms).
    descriptors : (n_vertices, c) float64
        Intrinsic per-vertex functions (e.g. ``vertex_descriptors``); each column is
        standardised before its gradient is taken.
    evals, evecs, mass : Laplace-Beltrami eigenpairs and lumped areas (see :func:`diffuse`)
    pairs : column pairs ``(f, g)``
    times : diffusion times in units of ``1 / lambda_1``

    Returns
    -------
    (n_vertices, len(pairs) * len(times)) float64, time-major.
    """
    d = np.asarray(descriptors, dtype=np.float64)
    if d.ndim != 2 or d.shape[0] != np.asarray(vertices).shape[0]:
        raise HandednessError(f"descriptors: expected ({np.asarray(vertices).shape[0]}, c), got {d.shape}")
    if any(max(p) >= d.shape[1] or min(p) < 0 for p in pairs):
        raise HandednessError(f"pairs {list(pairs)} name a column outside 0..{d.shape[1] - 1}")
    spread = d.std(axis=0)
    d = (d - d.mean(axis=0)) / np.where(spread > 0, spread, 1.0)
    tau = pseudo_scalars(vertices, faces, d, pairs)
    mass = np.asarray(mass, dtype=np.float64)
    out = []
    for t in times:
        h = diffuse(tau, evals, evecs, mass, t)
        rms = np.sqrt((mass[:, None] * h**2).sum(axis=0) / mass.sum())
        out.append(h / np.where(rms > 0, rms, 1.0))
    return np.concatenate(out, axis=1)
