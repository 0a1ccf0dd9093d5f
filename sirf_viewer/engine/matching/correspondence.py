"""Point correspondence from per-point features: raw, spectral and refined (dense).

* :func:`match_raw` -- nearest neighbour in feature space (paper: "raw correspondence").
* :func:`match_spectral` -- Leordeanu & Hebert (2005) spectral matching on sparse
  candidates: each source point keeps its ``k`` nearest target features; two
  assignments agree when the geodesic distance between the two source points is
  close to that between the two target points (and, optionally, when the local
  turning sense agrees, which separates a shape from its mirror image). The leading
  eigenvector of the sparse affinity is discretised greedily, one-to-one.
* :func:`refine_dense` -- a dense vertex-to-vertex map seeded by sparse matches:
  a functional map fitted to the matches in a small Laplace-Beltrami basis, grown by
  ZoomOut (Melzi et al. 2019) with KD-tree nearest neighbours in the spectral embedding.

The functions take plain arrays (any per-point features, any distance matrices), so
SI-HKS and SI-RF go through the same code. All vertex ids are cleaned ids.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Iterator, Optional

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla
from scipy.spatial import cKDTree

from sirf_viewer.engine.geometry.ops import face_areas, outward_sign, vertex_normals
from sirf_viewer.engine.progress import ProgressCallback, report

BRUTE_FORCE_MIN_DIM = 16  # above this many feature dimensions, BLAS brute force beats a KD-tree


class CorrespondenceError(ValueError):
    """Inputs to a matching function do not fit together."""


# ----------------------------------------------------------------------------- raw


def _check_features(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    source = np.asarray(source)
    target = np.asarray(target)
    if source.ndim != 2 or target.ndim != 2 or source.shape[1] != target.shape[1]:
        raise CorrespondenceError(f"features must be (n, D) arrays of one D; got {source.shape} and {target.shape}")
    if source.shape[0] == 0 or target.shape[0] == 0:
        raise CorrespondenceError("no source or no target features")
    if not (np.isfinite(source).all() and np.isfinite(target).all()):
        raise CorrespondenceError("features contain NaN or infinite values")
    dtype = np.float32 if source.dtype == np.float32 and target.dtype == np.float32 else np.float64
    return source.astype(dtype, copy=False), target.astype(dtype, copy=False)


def nearest_features(
    source: np.ndarray, target: np.ndarray, k: int = 1, chunk: int = 2048
) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` nearest target features of each source feature (Euclidean).

    Parameters
    ----------
    source : (n_source, D) float
    target : (n_target, D) float
    k : int
        Neighbours per source point (clipped to ``n_target``).

    Returns
    -------
    index : (n_source, k) int64
        Rows of ``target``, nearest first.
    distance : (n_source, k) float64
    """
    source, target = _check_features(source, target)
    k = int(min(max(1, k), target.shape[0]))
    if source.shape[1] < BRUTE_FORCE_MIN_DIM:
        dist, index = cKDTree(target).query(source, k=k, workers=-1)
        return index.reshape(-1, k).astype(np.int64), dist.reshape(-1, k).astype(np.float64)
    target_sq = np.einsum("ij,ij->i", target, target)
    # -2 x target, exact (a power of two): each block's distances are then one product and one
    # in-place add, the same bits as ``target_sq - 2.0 * (block @ target.T)`` with two fewer
    # passes over the (chunk, n_target) block (about 40% of a 5000 x 6000 search)
    minus_twice = -2.0 * target
    index = np.empty((source.shape[0], k), dtype=np.int64)
    dist = np.empty((source.shape[0], k))
    n_threads = _row_threads(source.shape[0], target.shape[0], source.shape[1])
    if n_threads > 1:
        chunk = min(chunk, -(-source.shape[0] // (2 * n_threads)))

    def rows(start: int) -> None:
        block = source[start : start + chunk]
        d2 = block @ minus_twice.T
        d2 += target_sq[None, :]
        if k == 1:
            part = np.argmin(d2, axis=1)[:, None]
        else:
            part = (
                np.argpartition(d2, k - 1, axis=1)[:, :k]
                if k < target.shape[0]
                else np.tile(np.arange(target.shape[0]), (block.shape[0], 1))
            )
        vals = np.take_along_axis(d2, part, axis=1)
        order = np.argsort(vals, axis=1)
        index[start : start + chunk] = np.take_along_axis(part, order, axis=1)
        block_sq = np.einsum("ij,ij->i", block, block)[:, None]
        dist[start : start + chunk] = np.sqrt(np.maximum(np.take_along_axis(vals, order, axis=1) + block_sq, 0.0))

    starts = range(0, source.shape[0], chunk)
    if n_threads > 1:
        with ThreadPoolExecutor(max_workers=n_threads, thread_name_prefix="sirf-nearest") as pool:
            list(pool.map(rows, starts))
    else:
        for start in starts:
            rows(start)
    return index, dist


#: fewest multiply-adds (source rows x target rows x dimensions) for which nearest_features
#: splits its row blocks over threads
THREADED_MIN_WORK = 2e8


def _row_threads(n_source: int, n_target: int, dim: int) -> int:
    """Threads for a brute-force search: the usable cores (at most 2) for big ones, else 1.

    The blocks' products run in numpy with the GIL released, so threads give the parallelism;
    OpenBLAS itself may be held to one thread meanwhile (``single_threaded_blas``, as
    ``match_shapes`` does), which avoids its spinning threads on a loaded machine.
    """
    if float(n_source) * n_target * dim < THREADED_MIN_WORK or n_source < 128:
        return 1
    try:
        import os

        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = 1
    return max(1, min(2, cores))


def match_raw(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(n_source,) int64: row of ``target`` nearest to each row of ``source`` in feature space."""
    return nearest_features(source, target, k=1)[0][:, 0]


# ------------------------------------------------------------------------ spectral


@dataclass(frozen=True)
class SpectralParams:
    """Parameters of :func:`match_spectral`.

    Attributes
    ----------
    n_candidates : int
        Target candidates per source point (its nearest features).
    n_neighbors : int
        Each source point is paired with its ``n_neighbors`` geodesically nearest
        source points ...
    n_random : int
        ... and with this many random others (for global consistency).
    sigma : float
        Tolerance on the difference of geodesic distances, as a fraction of the
        source diameter (largest entry of the source distance matrix).
    orientation_weight : float
        Weight of the turning-sense term (0 disables it).
    orientation_radius : float
        Pairs closer than this fraction of the diameter carry the orientation term.
    reassign_rounds : int
        Rounds of anchor reassignment after the greedy discretisation (0: plain LH05), see
        :func:`reassign_by_anchors`.
    reassign_candidates : int
        Nearest target features each source point may be reassigned to.
    reassign_sigma : float
        Tolerance on distance differences to the anchors, fraction of the diameter.
    exclude_radius : float
        Only for matching a point set to itself (a self-symmetry): candidates closer than
        this fraction of the diameter to the point itself are dropped (0: none).
    """

    n_candidates: int = 6
    n_neighbors: int = 24
    n_random: int = 16
    sigma: float = 0.03
    orientation_weight: float = 1.0
    orientation_radius: float = 0.12
    reassign_rounds: int = 2
    reassign_candidates: int = 20
    reassign_sigma: float = 0.03
    exclude_radius: float = 0.0


@dataclass(frozen=True)
class SpectralResult:
    """Outcome of :func:`match_spectral`.

    Attributes
    ----------
    target : (n_source,) int64
        Matched target row of each source point.
    confidence : (n_source,) float64
        Entry of the leading eigenvector for the chosen assignment, scaled to max 1
        (0 for points filled in by their nearest feature after the greedy pass, and for
        points the anchor reassignment moved). The greedy choices are one-to-one; the
        reassignment may map two source points to one target point.
    """

    target: np.ndarray
    confidence: np.ndarray


def _source_pairs(source_dist: np.ndarray, n_neighbors: int, n_random: int, seed: int) -> np.ndarray:
    """(n_pairs, 2) int64 unordered source point pairs (i < i') to score."""
    n = source_dist.shape[0]
    m = min(n_neighbors, n - 1)
    rows = [np.zeros((0, 2), dtype=np.int64)]
    if m > 0:
        near = np.argpartition(source_dist, m, axis=1)[:, : m + 1]
        rows.append(np.column_stack([np.repeat(np.arange(n), m + 1), near.reshape(-1)]))
    if n_random > 0 and n > 1:
        rng = np.random.default_rng(seed)
        rows.append(np.column_stack([np.repeat(np.arange(n), n_random), rng.integers(0, n, n * n_random)]))
    pairs = np.concatenate(rows)
    pairs = np.sort(pairs, axis=1)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    return np.unique(pairs, axis=0)


def match_spectral(
    source_features: np.ndarray,
    target_features: np.ndarray,
    source_dist: np.ndarray,
    target_dist: np.ndarray,
    params: SpectralParams = SpectralParams(),
    source_turn: Optional[np.ndarray] = None,
    target_turn: Optional[np.ndarray] = None,
    seed: int = 0,
    progress: Optional[ProgressCallback] = None,
) -> SpectralResult:
    """Spectral matching (Leordeanu & Hebert 2005) with sparse candidates.

    The leading eigenvector of the pairwise affinity is discretised greedily (one-to-one);
    then ``params.reassign_rounds`` rounds of :func:`reassign_by_anchors` let every point
    re-choose among its ``params.reassign_candidates`` nearest features by geodesic
    agreement with the orientation-consistent matches (:func:`consistent_matches`).

    Parameters
    ----------
    source_features : (n_source, D) float
    target_features : (n_target, D) float
    source_dist : (n_source, n_source) float
        Geodesic distances among the source points, mesh units.
    target_dist : (n_target, n_target) float
        Geodesic distances among the target points, mesh units (same scale as the
        source up to the ratio of diameters; both are normalised by their maximum).
    params : SpectralParams
    source_turn, target_turn : (n, n) float in [-1, 1], optional
        Turning sense of point b seen from point a (see :func:`turning_sense`); with
        both given, assignments whose local turning senses disagree lose affinity,
        which keeps the left/right orientation.
    seed : int
        For the random long-range pairs.

    Returns
    -------
    SpectralResult
    """
    source_features, target_features = _check_features(source_features, target_features)
    n_s, n_t = source_features.shape[0], target_features.shape[0]
    source_dist = np.asarray(source_dist, dtype=np.float64)
    target_dist = np.asarray(target_dist, dtype=np.float64)
    if source_dist.shape != (n_s, n_s) or target_dist.shape != (n_t, n_t):
        raise CorrespondenceError(
            f"distance matrices must be ({n_s}, {n_s}) and ({n_t}, {n_t}); "
            f"got {source_dist.shape} and {target_dist.shape}"
        )
    report(progress, "matching", 0.0)
    k = int(min(params.n_candidates, n_t))
    ds = source_dist / max(source_dist.max(), 1e-300)
    dt = target_dist / max(target_dist.max(), 1e-300)
    self_match = params.exclude_radius > 0
    if self_match and n_s != n_t:
        raise CorrespondenceError("exclude_radius needs the same points as source and target")
    cand, feat_dist = _candidates(
        source_features, target_features, k, dt if self_match else None, params.exclude_radius
    )
    pairs = _source_pairs(ds, params.n_neighbors, params.n_random, seed)
    report(progress, "matching", 0.2)
    use_turn = source_turn is not None and target_turn is not None and params.orientation_weight > 0
    blocks = list(
        _pair_affinity_blocks(
            pairs, cand, ds, dt, params, source_turn if use_turn else None, target_turn if use_turn else None
        )
    )
    scale = np.median(feat_dist[:, 0]) + 1e-12
    unary = np.exp(-0.5 * (feat_dist / (2.0 * scale)) ** 2).reshape(-1)
    affinity = symmetric_affinity(blocks, unary)
    del blocks
    report(progress, "matching", 0.5)
    x = _leading_eigenvector(affinity, seed)
    report(progress, "matching", 0.8)
    target, confidence = _greedy_discretise(x.reshape(n_s, k), cand)
    if params.reassign_rounds > 0:
        wide = cand
        if params.reassign_candidates > k:
            wide = _candidates(
                source_features,
                target_features,
                int(min(params.reassign_candidates, n_t)),
                dt if self_match else None,
                params.exclude_radius,
            )[0]
        greedy = target
        target = _reassign_rounds(
            target,
            confidence,
            wide,
            ds,
            dt,
            params,
            source_turn if use_turn else None,
            target_turn if use_turn else None,
        )
        confidence = np.where(target == greedy, confidence, 0.0)
    report(progress, "matching", 1.0)
    return SpectralResult(target, confidence)


#: source point pairs whose (k x k) candidate combinations are scored at once in
#: :func:`_pair_affinity_blocks` (memory: ~10 arrays of block x k x k float64, 4 MB each at k = 10)
PAIR_BLOCK = 4096


def _pair_affinity_blocks(
    pairs: np.ndarray,
    cand: np.ndarray,
    ds: np.ndarray,
    dt: np.ndarray,
    params: SpectralParams,
    source_turn: Optional[np.ndarray],
    target_turn: Optional[np.ndarray],
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Pairwise entries ``(rows, cols, vals)`` of the spectral affinity (assignment ``i * k + c``), block by block.

    Every candidate combination of every source pair scores the agreement of the normalised
    geodesic distances (Gaussian, ``params.sigma``), times the turning-sense agreement for
    near pairs when both turning matrices are given; entries of at most 1e-4 are dropped.
    Computed and yielded :data:`PAIR_BLOCK` pairs at a time, so the memory stays bounded (the
    whole (n_pairs, k, k) set at once took ~300 MB for 1000 points); the entries and their order
    do not depend on the block size. Order: pairs as given (``_source_pairs``: sorted, ``i < i'``),
    then candidate ``c`` of ``i``, then ``c'`` of ``i'``, so ``rows < cols`` everywhere, and within
    one row (or column) the columns (rows) increase, which :func:`symmetric_affinity` uses.
    """
    k = cand.shape[1]
    for start in range(0, pairs.shape[0], PAIR_BLOCK):
        i, ip = pairs[start : start + PAIR_BLOCK, 0], pairs[start : start + PAIR_BLOCK, 1]
        index_type = np.int32 if cand.shape[0] * k < 2**31 else np.int64  # halves the entries' memory
        j = cand[i][:, :, None]
        jp = cand[ip][:, None, :]
        diff = ds[i, ip][:, None, None] - dt[j, jp]
        weight = np.exp(-0.5 * (diff / params.sigma) ** 2)
        weight[j == jp] = 0.0
        if source_turn is not None and target_turn is not None:
            near = ds[i, ip] < params.orientation_radius
            agree = np.asarray(source_turn)[i, ip][:, None, None] * np.asarray(target_turn)[j, jp]
            agree += np.asarray(source_turn)[ip, i][:, None, None] * np.asarray(target_turn)[jp, j]
            factor = np.exp(params.orientation_weight * np.clip(agree, -2.0, 2.0) - 2.0 * params.orientation_weight)
            weight = np.where(near[:, None, None], weight * factor, weight)
        a = (i[:, None, None] * k + np.arange(k)[None, :, None]) * np.ones((1, 1, k), dtype=np.int64)
        b = (ip[:, None, None] * k + np.arange(k)[None, None, :]) * np.ones((1, k, 1), dtype=np.int64)
        keep = weight.reshape(-1) > 1e-4
        yield a.reshape(-1)[keep].astype(index_type), b.reshape(-1)[keep].astype(index_type), weight.reshape(-1)[keep]


#: entries checked at once when :func:`symmetric_affinity` verifies its column order
CHECK_BLOCK = 1 << 20


def symmetric_affinity(blocks: list[tuple[np.ndarray, np.ndarray, np.ndarray]], diagonal: np.ndarray) -> sp.csr_matrix:
    """The spectral affinity: ``vals`` at ``(rows, cols)`` and ``(cols, rows)`` of every block, ``diagonal`` on the diagonal.

    Element for element the csr matrix (``indptr``, ``indices``, ``data``) that
    ``coo_matrix((r_[vals, vals, diagonal], (r_[rows, cols, d], r_[cols, rows, d]))).tocsr()`` gives
    for the concatenated blocks (``tests/test_correspondence.py``), built in place from the blocks of
    :func:`_pair_affinity_blocks`: no concatenated copies, no coo arrays, no per-row sort. Each row
    holds its lower entries, its diagonal entry, then its upper entries; blocks come in column order
    within a row, so each block is placed after the previous one with a stable sort of its own. At
    1000 points and 10 candidates (~3M entries) the peak is ~125 MB instead of ~250 MB (two run at
    once in a refined match: the two self-symmetries). Should the order ever not hold, the coo path
    is taken.

    Parameters
    ----------
    blocks : list of (rows (m,) int, cols (m,) int, vals (m,) float64)
        Upper-triangle entries, ``rows < cols``, none twice.
    diagonal : (size,) float64
    """
    size = diagonal.size
    if any(r.size and not bool(np.all(r < c)) for r, c, _ in blocks):
        return _coo_affinity(blocks, diagonal)
    upper = np.zeros(size, dtype=np.int64)
    lower = np.zeros(size, dtype=np.int64)
    for rows, cols, _ in blocks:
        upper += np.bincount(rows, minlength=size)
        lower += np.bincount(cols, minlength=size)
    indptr = np.zeros(size + 1, dtype=np.int64)
    np.cumsum(lower + 1 + upper, out=indptr[1:])
    nnz = int(indptr[-1])
    index_type = np.int32 if max(size, nnz) < 2**31 else np.int64
    indices = np.empty(nnz, dtype=index_type)
    data = np.empty(nnz)
    at_diagonal = indptr[:-1] + lower
    indices[at_diagonal] = np.arange(size)
    data[at_diagonal] = diagonal
    next_lower, next_upper = indptr[:-1].copy(), at_diagonal + 1  # next free slot of each row's part
    for rows, cols, vals in blocks:
        for key, other, free in ((cols, rows, next_lower), (rows, cols, next_upper)):
            order = np.argsort(key, kind="stable")
            count = np.bincount(key, minlength=size)
            first = np.cumsum(count) - count
            row = key[order]
            place = free[row] + (np.arange(order.size) - first[row])
            indices[place] = other[order]
            data[place] = vals[order]
            free += count
    if not _columns_increase(indices, indptr):
        return _coo_affinity(blocks, diagonal)
    return sp.csr_matrix((data, indices, indptr.astype(index_type)), shape=(size, size))


def _columns_increase(indices: np.ndarray, indptr: np.ndarray) -> bool:
    """True when the column indices increase strictly within every row (checked in blocks)."""
    row_start = np.zeros(indices.size + 1, dtype=bool)
    row_start[indptr] = True
    for start in range(0, max(indices.size - 1, 0), CHECK_BLOCK):
        stop = min(start + CHECK_BLOCK, indices.size - 1)
        step = np.diff(indices[start : stop + 1])
        if not bool(np.all((step > 0) | row_start[start + 1 : stop + 1])):
            return False
    return True


def _coo_affinity(blocks: list[tuple[np.ndarray, np.ndarray, np.ndarray]], diagonal: np.ndarray) -> sp.csr_matrix:
    """:func:`symmetric_affinity` by concatenation and the coo conversion (the reference)."""
    size = diagonal.size
    if blocks:
        rows, cols, vals = (np.concatenate(part) for part in zip(*blocks))
    else:
        rows, cols, vals = np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(0)
    d = np.arange(size, dtype=rows.dtype)
    return sp.coo_matrix(
        (np.r_[vals, vals, diagonal], (np.r_[rows, cols, d], np.r_[cols, rows, d])), shape=(size, size)
    ).tocsr()


def _candidates(
    source: np.ndarray, target: np.ndarray, k: int, self_dist: Optional[np.ndarray], radius: float
) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` nearest target features of each source point, without those within ``radius``
    of the point itself when ``self_dist`` (the distances of a self-match) is given."""
    if self_dist is None:
        return nearest_features(source, target, k=k)
    index, dist = nearest_features(source, target, k=min(target.shape[0], 4 * k + 16))
    far = self_dist[np.arange(index.shape[0])[:, None], index] >= radius
    order = np.argsort(~far, axis=1, kind="stable")[:, :k]  # far ones first, in feature order
    rows = np.arange(index.shape[0])[:, None]
    return index[rows, order], dist[rows, order]


def _reassign_rounds(
    target: np.ndarray,
    confidence: np.ndarray,
    cand: np.ndarray,
    ds: np.ndarray,
    dt: np.ndarray,
    params: SpectralParams,
    source_turn: Optional[np.ndarray],
    target_turn: Optional[np.ndarray],
) -> np.ndarray:
    """Rounds of :func:`reassign_by_anchors`; anchors are the orientation-consistent matches."""
    for _ in range(int(params.reassign_rounds)):
        anchors = consistent_matches(target, ds, confidence, source_turn, target_turn)
        if anchors.size < 3:
            break
        target = reassign_by_anchors(cand, ds, dt, anchors, target[anchors], params.reassign_sigma)
    return target


def consistent_matches(
    target: np.ndarray,
    source_dist: np.ndarray,
    confidence: Optional[np.ndarray] = None,
    source_turn: Optional[np.ndarray] = None,
    target_turn: Optional[np.ndarray] = None,
    min_count: int = 30,
    threshold: float = 0.1,
) -> np.ndarray:
    """Indices of trustworthy matches: those that keep the turning sense of their neighbours.

    A match is kept when its :func:`orientation_consistency` exceeds ``threshold``.

    Without turning senses (or when fewer than ``min_count`` pass), the ``max(min_count, n/2)``
    matches of highest ``confidence``.

    Parameters
    ----------
    target : (n,) int64
        Matched target row of each source point.
    source_dist : (n, n) float
        Geodesic distances among the source points (any unit).
    confidence : (n,) float, optional
    source_turn, target_turn : see :func:`turning_sense`

    Returns
    -------
    (m,) int64 source rows
    """
    n = target.size
    score = np.zeros(n) if confidence is None else np.asarray(confidence, dtype=np.float64)
    if source_turn is not None and target_turn is not None:
        consistency = orientation_consistency(source_turn, target_turn, target, source_dist)
        chosen = np.flatnonzero(consistency > threshold)
        if chosen.size >= min_count:
            return chosen
        score = consistency
    keep = min(n, max(min_count, n // 2))
    return np.argsort(-score, kind="stable")[:keep]


def orientation_consistency(
    source_turn: np.ndarray, target_turn: np.ndarray, matched: np.ndarray, source_dist: np.ndarray, radius: float = 0.1
) -> np.ndarray:
    """(n,) float64: how well each match keeps the turning sense of its matched neighbours.

    Positive for matches in an orientation-preserving neighbourhood, negative where the
    neighbourhood is matched to its mirror image. Neighbours: source points closer than
    ``radius`` times the largest source distance.
    """
    near = (source_dist < radius * source_dist.max()) & (source_dist > 0)
    agree = near * source_turn * target_turn[np.ix_(matched, matched)]
    return agree.sum(axis=1) / np.maximum(near.sum(axis=1), 1)


def reassign_by_anchors(
    cand: np.ndarray,
    source_dist: np.ndarray,
    target_dist: np.ndarray,
    anchors: np.ndarray,
    anchor_targets: np.ndarray,
    sigma: float = 0.03,
    chunk: int = 256,
) -> np.ndarray:
    """Re-choose every source point's match among its candidates by agreement with anchors.

    Candidate ``j`` of source point ``i`` scores ``sum_a exp(-(ds[i, a] - dt[j, t_a])^2 / 2 sigma^2)``
    over the anchor matches ``a -> t_a``: the target point whose geodesic distances to the
    anchors' targets best reproduce the source point's distances to the anchors. With anchors
    spread over both sides of a symmetric shape this also settles left against right.

    Parameters
    ----------
    cand : (n_source, k) int64
        Candidate target rows of each source point.
    source_dist : (n_source, n_source) float, target_dist : (n_target, n_target) float
        Geodesic distances among the points, each divided by its shape's diameter.
    anchors : (m,) int64 source rows; anchor_targets : (m,) int64 their matched target rows
    sigma : float
        Tolerance, same unit as the distances.

    Returns
    -------
    (n_source,) int64 chosen target row of each source point.
    """
    cand = np.asarray(cand, dtype=np.int64)
    d_src = np.asarray(source_dist, dtype=np.float32)[:, anchors]  # (n, m)
    d_tgt = np.asarray(target_dist, dtype=np.float32)[:, anchor_targets]  # (n_t, m)
    out = np.empty(cand.shape[0], dtype=np.int64)
    scale = np.float32(-0.5 / sigma**2)
    for start in range(0, cand.shape[0], chunk):
        c = cand[start : start + chunk]
        diff = d_src[start : start + chunk, None, :] - d_tgt[c]  # (b, k, m)
        score = np.exp(scale * diff * diff).sum(axis=2)
        out[start : start + chunk] = c[np.arange(c.shape[0]), np.argmax(score, axis=1)]
    return out


def _leading_eigenvector(affinity: sp.csr_matrix, seed: int) -> np.ndarray:
    size = affinity.shape[0]
    if size <= 2:
        return np.ones(size)
    v0 = np.random.default_rng(seed).random(size) + 0.5
    _, vec = sla.eigsh(affinity, k=1, which="LA", v0=v0, tol=1e-6, maxiter=5000)
    vec = vec[:, 0]
    return np.abs(vec)  # the Perron vector of a non-negative matrix has one sign


def _greedy_discretise(scores: np.ndarray, cand: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one greedy choice by decreasing score; leftovers take their best candidate."""
    n_s, k = scores.shape
    order = np.argsort(-scores.reshape(-1), kind="stable")
    target = np.full(n_s, -1, dtype=np.int64)
    confidence = np.zeros(n_s)
    used: set[int] = set()
    top = max(float(scores.max()), 1e-300)
    for flat in order:
        s, c = divmod(int(flat), k)
        if target[s] >= 0:
            continue
        t = int(cand[s, c])
        if t in used:
            continue
        target[s] = t
        confidence[s] = scores[s, c] / top
        used.add(t)
    missing = target < 0
    if missing.any():
        target[missing] = cand[missing, np.argmax(scores[missing], axis=1)]
    return target, confidence


# --------------------------------------------------------------- orientation term


def vertex_gradients(vertices: np.ndarray, faces: np.ndarray, scalar: np.ndarray) -> np.ndarray:
    """(n_vertices, 3) float64 area-weighted sum of the per-face gradients of ``scalar`` (n_vertices,)
    around each vertex (:func:`~.handedness.face_gradients`; only its direction is used here)."""
    from sirf_viewer.engine.features.handedness import face_gradients

    F = np.asarray(faces, dtype=np.int64)
    grads, _, area = face_gradients(vertices, F, np.asarray(scalar, dtype=np.float64)[:, None])
    weighted = grads[:, 0, :] * (2.0 * area)[:, None]
    out = np.zeros((np.asarray(vertices).shape[0], 3))
    for corner in range(3):
        np.add.at(out, F[:, corner], weighted)
    return out


def turning_sense(vertices: np.ndarray, faces: np.ndarray, scalar: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Which side of the local 'uphill' direction each point lies on, seen from each point.

    ``turn[a, b] = n_a . (g_a x (x_b - x_a)) / (|g_a| |x_b - x_a|)`` where ``n_a`` is the
    outward normal and ``g_a`` the tangential gradient of an intrinsic scalar (e.g. the AGD)
    at point ``a``. For nearby points an orientation-preserving isometry keeps it, a
    mirror flips its sign.

    Parameters
    ----------
    vertices : (n_vertices, 3) float64
    faces : (n_faces, 3) int64
    scalar : (n_vertices,) float64
        An isometry-invariant function (the same one on both shapes).
    points : (n_points,) int64

    Returns
    -------
    (n_points, n_points) float64 in [-1, 1]
    """
    points = np.asarray(points, dtype=np.int64)
    V = np.asarray(vertices, dtype=np.float64)
    normals = vertex_normals(V, faces)[points]
    grad = vertex_gradients(V, faces, scalar)[points]
    grad -= np.einsum("ij,ij->i", grad, normals)[:, None] * normals
    grad /= np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-300)
    side = np.cross(normals, grad)  # n x g: 90 degrees to the left of uphill
    X = V[points]
    delta = X[None, :, :] - X[:, None, :]
    length = np.maximum(np.linalg.norm(delta, axis=2), 1e-300)
    return np.einsum("ajk,ak->aj", delta, side) / length


# ----------------------------------------------------------------------- refined


@dataclass(frozen=True)
class RefineParams:
    """Parameters of :func:`refine_dense` (ZoomOut from a sparse-seeded functional map).

    Attributes
    ----------
    k_init : int
        Basis size of the functional map fitted to the seeds.
    k_final : int
        Basis size at the end of ZoomOut.
    step : int
        Basis growth per ZoomOut iteration.
    ridge : float
        Tikhonov weight of the seed fit (relative).
    max_samples : int
        ZoomOut iterations map at most this many (random) source vertices; only the final
        map is computed for every vertex, so the cost grows linearly in the target size.
    max_target_samples : int
        ... onto at most this many (random) target vertices (subsampled ZoomOut, as in its
        paper); the final map searches every target vertex. Meshes up to this size are not
        subsampled, so results on them do not depend on it.
    seed : int
        For that random subset.
    adjoint : bool
        Recover the pointwise map by the adjoint (transposed) query, see ``_map_from_functional``.
    """

    k_init: int = 20
    k_final: int = 80
    step: int = 4
    ridge: float = 1e-3
    max_samples: int = 3000
    max_target_samples: int = 6000
    seed: int = 0
    adjoint: bool = True


def refine_dense(
    source_basis: np.ndarray,
    target_basis: np.ndarray,
    seed_source: np.ndarray,
    seed_target: np.ndarray,
    params: RefineParams = RefineParams(),
    source_mass: Optional[np.ndarray] = None,
    progress: Optional[ProgressCallback] = None,
) -> np.ndarray:
    """Dense map from sparse matches by functional-map fitting and ZoomOut.

    Parameters
    ----------
    source_basis : (n_source_vertices, K) float64
        Laplace-Beltrami eigenvectors of the source (ascending eigenvalues).
    target_basis : (n_target_vertices, K) float64
        Same for the target (``K >= params.k_final``).
    seed_source, seed_target : (n_seeds,) int64
        Matched vertex pairs (cleaned ids) that fix the initial functional map.
    params : RefineParams
    source_mass : (n_source_vertices,) float64, optional
        Lumped vertex areas; with it the map update is the M-weighted projection,
        otherwise an unweighted least-squares fit.

    Returns
    -------
    (n_source_vertices,) int64
        Target vertex of every source vertex.
    """
    seed_source = np.asarray(seed_source, dtype=np.int64)
    seed_target = np.asarray(seed_target, dtype=np.int64)
    k_max = min(params.k_final, source_basis.shape[1], target_basis.shape[1])
    k0 = min(params.k_init, k_max)
    if seed_source.size < 3 or seed_source.shape != seed_target.shape:
        raise CorrespondenceError("refinement needs at least 3 seed matches of matching length")
    report(progress, "refining", 0.0)
    A = source_basis[seed_source, :k0]
    B = target_basis[seed_target, :k0]
    gram = A.T @ A
    gram += params.ridge * np.trace(gram) / k0 * np.eye(k0)
    C = np.linalg.solve(gram, A.T @ B)  # (k0, k0): source coefficients -> target embedding
    sizes = list(range(k0, k_max + 1, max(1, params.step)))
    if sizes[-1] != k_max:
        sizes.append(k_max)
    n_source = source_basis.shape[0]
    sample = np.arange(n_source)
    if n_source > params.max_samples:
        sample = np.sort(np.random.default_rng(params.seed).choice(n_source, params.max_samples, replace=False))
    sub_basis = source_basis[sample]
    sub_mass = None if source_mass is None else np.asarray(source_mass)[sample]
    n_target = target_basis.shape[0]
    targets = np.arange(n_target)
    if n_target > params.max_target_samples:
        targets = np.sort(
            np.random.default_rng(params.seed + 1).choice(n_target, params.max_target_samples, replace=False)
        )
    sub_target = target_basis[targets]
    for it, _size in enumerate(sizes):
        mapping = targets[_map_from_functional(C, sub_basis, sub_target, params.adjoint)]
        report(progress, "refining", (it + 1) / (len(sizes) + 2))
        k_next = sizes[min(it + 1, len(sizes) - 1)]
        C = _fit_map(sub_basis[:, :k_next], target_basis[mapping, :k_next], sub_mass)
    mapping = _map_from_functional(C, source_basis, target_basis, params.adjoint)
    report(progress, "refining", 1.0)
    return mapping


def _map_from_functional(
    C: np.ndarray, source_basis: np.ndarray, target_basis: np.ndarray, adjoint: bool
) -> np.ndarray:
    """Pointwise map source -> target from C (``source_basis @ C ~ target_basis[map]``).

    ``adjoint``: compare ``source_basis`` with ``target_basis @ C.T`` (exact for orthogonal C,
    and less prone to shrinkage of the least-squares C, as in pyFM's ``FM_to_p2p``).
    """
    ks, kt = C.shape
    if adjoint:
        return _nearest_embedding(source_basis[:, :ks], target_basis[:, :kt] @ C.T)
    return _nearest_embedding(source_basis[:, :ks] @ C, target_basis[:, :kt])


def _fit_map(source: np.ndarray, mapped_target: np.ndarray, mass: Optional[np.ndarray]) -> np.ndarray:
    """(k, k) C minimising || source C - mapped_target || (M-weighted when ``mass`` is given)."""
    if mass is not None:
        weighted = source * mass[:, None]
        return np.linalg.solve(source.T @ weighted, weighted.T @ mapped_target)
    return np.linalg.lstsq(source, mapped_target, rcond=None)[0]


def _nearest_embedding(query: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(n_query,) int64 nearest row of ``reference`` for each row of ``query``.

    float32 BLAS brute force (faster than a KD-tree in more than ~16 dimensions); for more than
    :data:`TWO_LEVEL_MIN_REFERENCE` reference rows, :func:`_nearest_two_level`.
    """
    query, reference = query.astype(np.float32), reference.astype(np.float32)
    if reference.shape[0] > TWO_LEVEL_MIN_REFERENCE and query.shape[0] > TWO_LEVEL_MIN_REFERENCE // 4:
        return _nearest_two_level(query, reference)
    chunk = max(64, int(2e7 // max(1, reference.shape[0])))
    return nearest_features(query, reference, k=1, chunk=chunk)[0][:, 0]


#: reference rows from which :func:`_nearest_embedding` searches in two levels (the dense maps of
#: meshes above ~30k vertices: at 80k the brute force is 80k x 80k x 60 multiply-adds per map)
TWO_LEVEL_MIN_REFERENCE = 30000
TWO_LEVEL_CENTRES = 4000  # reference rows that stand for the others (a seeded random subset)
TWO_LEVEL_PROBES = 12  # nearest centres per query whose members are searched exactly


def _nearest_two_level(query: np.ndarray, reference: np.ndarray, seed: int = 0) -> np.ndarray:
    """(n_query,) int64 nearest ``reference`` row, searched among the members of the query's
    :data:`TWO_LEVEL_PROBES` nearest centres.

    Every reference row joins its nearest of :data:`TWO_LEVEL_CENTRES` random centres; a query
    compares itself exactly with the members of its nearest centres (about ``PROBES x n /
    CENTRES`` rows instead of ``n``). The nearest row is missed only when it belongs to none
    of those centres, which the embeddings' smoothness (spectral coordinates of neighbouring
    vertices are close) makes rare; cost ~(2 x CENTRES + PROBES x n / CENTRES) products per
    query instead of n.
    """
    n_ref = reference.shape[0]
    rng = np.random.default_rng(seed)
    centres = np.sort(rng.choice(n_ref, min(TWO_LEVEL_CENTRES, n_ref), replace=False))
    owner = nearest_features(reference, reference[centres], k=1)[0][:, 0]  # (n_ref,)
    order = np.argsort(owner, kind="stable")
    starts = np.searchsorted(owner[order], np.arange(centres.size + 1))
    probes = nearest_features(query, reference[centres], k=min(TWO_LEVEL_PROBES, centres.size))[0]
    ref_sq = np.einsum("ij,ij->i", reference, reference)
    out = np.empty(query.shape[0], dtype=np.int64)
    for q in range(0, query.shape[0], 256):
        block = probes[q : q + 256]
        for row, chosen in enumerate(block):
            members = np.concatenate([order[starts[c] : starts[c + 1]] for c in chosen])
            d2 = ref_sq[members] - 2.0 * (reference[members] @ query[q + row])
            out[q + row] = members[int(np.argmin(d2))]
    return out


def laplacian_eigenpairs(
    vertices: np.ndarray, faces: np.ndarray, k: int = 100
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Laplace-Beltrami eigenpairs of raw arrays, with the lumped mass (for tests and scripts).

    A thin wrapper of :func:`sirf_viewer.engine.features.hks.eigenpairs` and :func:`~.hks.laplacian`.

    Returns
    -------
    evals : (k,) float64, evecs : (n_vertices, k) float64 (M-orthonormal), mass : (n_vertices,) float64
    """
    from sirf_viewer.engine.features.hks import eigenpairs, laplacian
    from sirf_viewer.engine.geometry.mesh import mesh_from_arrays

    mesh = mesh_from_arrays(vertices, faces)
    evals, evecs = eigenpairs(mesh, k=int(min(k, mesh.n_vertices - 2)))
    _, M = laplacian(mesh)
    return evals, evecs, np.asarray(M.diagonal()).reshape(-1)


def map_orientation(
    source_vertices: np.ndarray,
    source_faces: np.ndarray,
    target_vertices: np.ndarray,
    target_faces: np.ndarray,
    mapping: np.ndarray,
    smoothing: int = 3,
) -> np.ndarray:
    """Local orientation of a dense map: +1 where it keeps the turning sense, -1 where it mirrors.

    Each source face is mapped through ``mapping``; the sign of its image's normal against the
    target's outward vertex normals is averaged (area-weighted) on the source vertices and
    smoothed ``smoothing`` times over the 1-ring.

    Parameters
    ----------
    source_vertices : (n_s, 3) float64, source_faces : (m_s, 3) int64
    target_vertices : (n_t, 3) float64, target_faces : (m_t, 3) int64
    mapping : (n_s,) int64
        Target vertex of every source vertex.

    Returns
    -------
    (n_s,) float64 in [-1, 1]
    """
    Vs, Fs = np.asarray(source_vertices, dtype=np.float64), np.asarray(source_faces, dtype=np.int64)
    Vt = np.asarray(target_vertices, dtype=np.float64)
    source_sign = outward_sign(Vs, Fs)
    normals_t = vertex_normals(Vt, target_faces)
    mapped = np.asarray(mapping, dtype=np.int64)[Fs]  # (m_s, 3)
    Y = Vt[mapped]
    image_normal = np.cross(Y[:, 1] - Y[:, 0], Y[:, 2] - Y[:, 0]) * source_sign
    reference = normals_t[mapped].sum(axis=1)
    face_sign = np.sign(np.einsum("ij,ij->i", image_normal, reference))
    area = face_areas(Vs, Fs)
    n = Vs.shape[0]
    total = np.zeros(n)
    weight = np.zeros(n)
    for corner in range(3):
        np.add.at(total, Fs[:, corner], face_sign * area)
        np.add.at(weight, Fs[:, corner], area)
    value = total / np.maximum(weight, 1e-300)
    if smoothing > 0:
        rows = np.concatenate([Fs[:, 0], Fs[:, 1], Fs[:, 2], np.arange(n)])
        cols = np.concatenate([Fs[:, 1], Fs[:, 2], Fs[:, 0], np.arange(n)])
        adjacency = sp.coo_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n)).tocsr()
        adjacency = ((adjacency + adjacency.T) > 0).astype(np.float64)
        degree = np.asarray(adjacency.sum(axis=1)).reshape(-1)
        average = sp.diags(1.0 / degree) @ adjacency
        for _ in range(smoothing):
            value = average @ value
    return value


def map_coverage(mapping: np.ndarray, n_target: int) -> float:
    """Fraction of the ``n_target`` target vertices that ``mapping`` (n_source,) int64 reaches."""
    mapping = np.asarray(mapping, dtype=np.int64).reshape(-1)
    if n_target <= 0:
        raise CorrespondenceError(f"n_target must be positive, got {n_target}")
    return float(np.unique(mapping).size) / float(n_target)


# ------------------------------------------------------------ checked refinement


def nearest_points(graph: sp.spmatrix, points: np.ndarray, return_distance: bool = False):
    """(n_vertices,) int64: for every vertex, the row of ``points`` nearest to it along the edges.

    One multi-source Dijkstra (scipy) over ``graph``, the mesh's edge lengths
    ``(n_vertices, n_vertices)``; ``points`` are (m,) int64 vertex ids. With
    ``return_distance`` also the (n_vertices,) float64 distance to that point (mesh units).
    """
    from scipy.sparse.csgraph import dijkstra

    points = np.asarray(points, dtype=np.int64).reshape(-1)
    if points.size == 0:
        raise CorrespondenceError("no points")
    dist, _, nearest = dijkstra(graph, directed=False, indices=points, min_only=True, return_predecessors=True)
    row = np.full(int(points.max()) + 1, -1, dtype=np.int64)
    row[points] = np.arange(points.size)
    out = np.where(nearest >= 0, row[np.maximum(nearest, 0)], 0).astype(np.int64)
    return (out, np.asarray(dist, dtype=np.float64)) if return_distance else out


def map_distortion(
    source_dist: np.ndarray,
    target_dist: np.ndarray,
    matched: np.ndarray,
    local: float = 0.0,
    slack: Optional[np.ndarray] = None,
    scales: Optional[tuple[float, float]] = None,
) -> float:
    """Mean metric distortion of a map between two point sets (ground-truth free; lower is better).

    ``mean |ds(i, j) - dt(m_i, m_j)| / mean ds(i, j)`` over the source point pairs, each
    distance matrix divided by its largest entry (so shapes of different size and proportion
    compare). An isometry scores 0; a map that sends a part to its mirror image, folds two
    parts onto one or tears a part away scores higher, also between shapes of different
    classes (whose correct maps distort too, but less than wrong ones).

    Parameters
    ----------
    source_dist : (n, n) float
        Geodesic distances among the source points.
    target_dist : (m, m) float
        Geodesic distances among the target points.
    matched : (n,) int64
        Row of the target points matched to each source point.
    local : float
        If > 0, only pairs closer than this fraction of the source diameter count.
    slack : (n,) float, optional
        For a map whose images were snapped to the target points: each image's distance to
        its point (target mesh units). A pair's disagreement is reduced by the two slacks (down
        to 0), so that snapping alone costs nothing and a dense map is not judged worse than
        a map onto the points themselves for landing between them.
    scales : (float, float), optional
        The source and target lengths the distances are divided by (default: the largest
        entry of each matrix); give the whole shapes' when the matrices hold a subset.

    Returns
    -------
    float
    """
    ds, error, s_tgt = _scaled_pair_errors(source_dist, target_dist, matched, scales)
    if slack is not None:
        r = np.asarray(slack, dtype=np.float64).reshape(-1) / s_tgt
        error = np.maximum(error - (r[:, None] + r[None, :]), 0.0)
    weight = np.triu(np.ones_like(ds, dtype=bool), 1)
    if local > 0:
        weight &= ds < local
    if not weight.any():
        raise CorrespondenceError("no point pairs to measure the distortion on")
    return float(error[weight].mean() / ds[weight].mean())


def gross_distortion(
    source_dist: np.ndarray,
    target_dist: np.ndarray,
    matched: np.ndarray,
    threshold: float,
    scales: Optional[tuple[float, float]] = None,
) -> float:
    """Share of point pairs whose distance a map changes grossly (ground-truth free; lower is better).

    The fraction of the source point pairs ``(i, j)`` with ``|ds(i, j) - dt(m_i, m_j)| >
    threshold``, each distance matrix divided by its scale (as :func:`map_distortion`). Unlike
    the mean distortion it ignores the small, spatially correlated errors every map has (the
    intrinsic non-isometry of two poses, a smooth map's drift along a limb), which can rank a
    map that is worse everywhere below one that is better everywhere, and counts what a wrong
    map does: a limb sent to the other limb, two parts folded onto one, a part torn away.

    Parameters
    ----------
    source_dist : (n, n) float
        Geodesic distances among the source points.
    target_dist : (m, m) float
        Geodesic distances among the target points.
    matched : (n,) int64
        Row of the target points matched to each source point.
    threshold : float
        Disagreement that counts as gross, a fraction of the scales (> 0).
    scales : (float, float), optional
        The source and target lengths the distances are divided by (default: the largest
        entry of each matrix).

    Returns
    -------
    float
        In [0, 1].
    """
    if not threshold > 0:
        raise CorrespondenceError(f"threshold must be positive, got {threshold}")
    _, error, _ = _scaled_pair_errors(source_dist, target_dist, matched, scales)
    if error.shape[0] < 2:
        raise CorrespondenceError(f"{error.shape[0]} match: need 2 or more to measure pairs")
    return float(np.mean(error[np.triu_indices(error.shape[0], 1)] > threshold))


def _scaled_pair_errors(
    source_dist: np.ndarray, target_dist: np.ndarray, matched: np.ndarray, scales: Optional[tuple[float, float]]
) -> tuple[np.ndarray, np.ndarray, float]:
    """``(ds, |ds - dt[m, m]|, target scale)``: the (n, n) source distances and the map's pair
    errors, each matrix divided by its scale (default: its largest entry), for
    :func:`map_distortion` and :func:`gross_distortion`."""
    ds = np.asarray(source_dist, dtype=np.float64)
    dt = np.asarray(target_dist, dtype=np.float64)
    matched = np.asarray(matched, dtype=np.int64).reshape(-1)
    if ds.shape != (matched.size, matched.size):
        raise CorrespondenceError(f"source distances {ds.shape} do not fit {matched.size} matches")
    s_src, s_tgt = scales if scales is not None else (float(ds.max()), float(dt.max()))
    s_src, s_tgt = max(float(s_src), 1e-300), max(float(s_tgt), 1e-300)
    ds = ds / s_src
    return ds, np.abs(ds - dt[np.ix_(matched, matched)] / s_tgt), s_tgt


def refine_bijective(
    source_basis: np.ndarray,
    target_basis: np.ndarray,
    seed_source: np.ndarray,
    seed_target: np.ndarray,
    params: RefineParams = RefineParams(),
    source_mass: Optional[np.ndarray] = None,
    target_mass: Optional[np.ndarray] = None,
    bijectivity: float = 1.0,
    source_extra: Optional[np.ndarray] = None,
    target_extra: Optional[np.ndarray] = None,
    progress: Optional[ProgressCallback] = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Bidirectional ZoomOut: a forward and a backward map grown together, each kept close to
    the inverse of the other (the bijectivity term of Ren et al. 2021, "Discrete optimization
    for shape matching", as in Magnet's bijective ZoomOut).

    With ``C`` (source basis -> target embedding, ``Phi_s C ~ Phi_t[forward]``) and ``D``
    (``Phi_t D ~ Phi_s[backward]``), the forward map takes for each source vertex the target
    vertex nearest in the stacked embedding ``[Phi_t C^T, w Phi_t D]`` to ``[Phi_s, w Phi_s]``
    (coupling + bijectivity, ``w = bijectivity``), the backward map symmetrically; then ``C``
    and ``D`` are refitted in a basis ``params.step`` larger. ``source_extra`` /
    ``target_extra`` (per-vertex functions that correspond, e.g. side functions that tell
    left from right) are appended to both queries as a pointwise term.

    Parameters
    ----------
    source_basis : (n_s, K) float64, target_basis : (n_t, K) float64
        Laplace-Beltrami eigenvectors (ascending), ``K >= params.k_final``.
    seed_source, seed_target : (n_seeds,) int64
        Matched vertex pairs that fix the initial maps.
    params : RefineParams
    source_mass, target_mass : (n_s,), (n_t,) float64, optional
        Lumped vertex areas (M-weighted fits).
    bijectivity : float
        Weight of the bijectivity term (0: two independent ZoomOuts).
    source_extra, target_extra : (n_s, p), (n_t, p) float64, optional

    Returns
    -------
    forward : (n_s,) int64 target vertex of every source vertex
    backward : (n_t,) int64 source vertex of every target vertex
    """
    seed_source = np.asarray(seed_source, dtype=np.int64)
    seed_target = np.asarray(seed_target, dtype=np.int64)
    if seed_source.size < 3 or seed_source.shape != seed_target.shape:
        raise CorrespondenceError("refinement needs at least 3 seed matches of matching length")
    k_max = min(params.k_final, source_basis.shape[1], target_basis.shape[1])
    k0 = min(params.k_init, k_max)
    report(progress, "refining", 0.0)
    C = _seed_fit(source_basis[seed_source, :k0], target_basis[seed_target, :k0], params.ridge)
    D = _seed_fit(target_basis[seed_target, :k0], source_basis[seed_source, :k0], params.ridge)
    sizes = list(range(k0, k_max + 1, max(1, params.step)))
    if sizes[-1] != k_max:
        sizes.append(k_max)
    rng = np.random.default_rng(params.seed)
    s_query = _subset(source_basis.shape[0], params.max_samples, rng)
    t_query = _subset(target_basis.shape[0], params.max_samples, rng)
    s_ref = _subset(source_basis.shape[0], params.max_target_samples, rng)
    t_ref = _subset(target_basis.shape[0], params.max_target_samples, rng)
    w = float(bijectivity)
    for it, _size in enumerate(sizes):
        forward = t_ref[
            _stacked_query(
                source_basis[s_query],
                target_basis[t_ref],
                C,
                D,
                w,
                _rows(source_extra, s_query),
                _rows(target_extra, t_ref),
            )
        ]
        backward = s_ref[
            _stacked_query(
                target_basis[t_query],
                source_basis[s_ref],
                D,
                C,
                w,
                _rows(target_extra, t_query),
                _rows(source_extra, s_ref),
            )
        ]
        report(progress, "refining", (it + 1) / (len(sizes) + 1))
        k_next = sizes[min(it + 1, len(sizes) - 1)]
        C = _fit_map(
            source_basis[s_query, :k_next],
            target_basis[forward, :k_next],
            None if source_mass is None else np.asarray(source_mass)[s_query],
        )
        D = _fit_map(
            target_basis[t_query, :k_next],
            source_basis[backward, :k_next],
            None if target_mass is None else np.asarray(target_mass)[t_query],
        )
    forward = _stacked_query(source_basis, target_basis, C, D, w, source_extra, target_extra)
    backward = _stacked_query(target_basis, source_basis, D, C, w, target_extra, source_extra)
    report(progress, "refining", 1.0)
    return forward, backward


def _seed_fit(A: np.ndarray, B: np.ndarray, ridge: float) -> np.ndarray:
    """(k, k) ridge least squares ``A C ~ B`` (the seed fit of :func:`refine_dense`)."""
    k = A.shape[1]
    gram = A.T @ A
    gram += ridge * np.trace(gram) / k * np.eye(k)
    return np.linalg.solve(gram, A.T @ B)


def _subset(n: int, size: int, rng: np.random.Generator) -> np.ndarray:
    if n <= size:
        return np.arange(n)
    return np.sort(rng.choice(n, size, replace=False))


def _rows(values: Optional[np.ndarray], rows: np.ndarray) -> Optional[np.ndarray]:
    return None if values is None else np.asarray(values)[rows]


def _stacked_query(
    query_basis: np.ndarray,
    reference_basis: np.ndarray,
    C: np.ndarray,
    D: np.ndarray,
    weight: float,
    query_extra: Optional[np.ndarray],
    reference_extra: Optional[np.ndarray],
) -> np.ndarray:
    """(n_query,) int64 rows of the reference: nearest in ``[Phi_r C^T, w Phi_r D]`` to
    ``[Phi_q, w Phi_q]`` (plus the extra pointwise columns)."""
    kq, kr = C.shape
    query = [query_basis[:, :kq]]
    reference = [reference_basis[:, :kr] @ C.T]
    if weight > 0:
        query.append(weight * query_basis[:, :kq])
        reference.append(weight * (reference_basis[:, : D.shape[0]] @ D))
    if query_extra is not None and reference_extra is not None:
        query.append(np.asarray(query_extra))
        reference.append(np.asarray(reference_extra))
    return _nearest_embedding(np.concatenate(query, axis=1), np.concatenate(reference, axis=1))
