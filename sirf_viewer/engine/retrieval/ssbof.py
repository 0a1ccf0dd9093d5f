"""Global shape descriptors for retrieval: the spatially-sensitive bag of features.

After Shape Google (Bronstein, Bronstein, Guibas, Ovsjanikov 2011). Each sampled
point ``x`` carries a *word distribution* ``theta(x)`` (non-negative, summing to 1);
the spatially-sensitive bag of features (SS-BoF) of a shape is the matrix

    F = sum_{i, j} theta(x_i) theta(x_j)^T exp(-d_ij^2 / sigma^2)

over all ordered pairs of sampled points, with ``d_ij`` the geodesic distance
between them divided by the shape's geodesic diameter (so ``sigma`` is a fraction
of the diameter and the descriptor is scale invariant). Shapes are compared by the
L2 distance between their normalised SS-BoF vectors.

Two ways to get ``theta`` (paper section 4.2):

* **SI-RF**: the sparse codes of the sampled points act as soft vocabulary
  assignments, one word per (descriptor dimension, basis), summed over the circular
  shifts (shift invariant). Read literally (:func:`pooled_codes`, the paper's
  reading), ``|code|`` normalised per point to sum 1. The default of ``sirf retrieve``
  (:func:`sirf_block_descriptors`) keeps the sign of the codes (positive and negative
  parts are separate words, :func:`signed_code_sums`) and their mass (no per-point
  normalisation); points whose rings failed take the inverse-distance weighted mean of
  the words of their 5 nearest valid points (:func:`fill_failed_points`) instead of
  leaving a hole; every word is weighted by the squared coefficient of variation of its
  share over the collection (:func:`word_variation_weights`, learned without labels, like
  a vocabulary); and each (dimension, sign) block of 80 words gets its own SS-BoF,
  square-rooted and L2-normalised, the 16 blocks concatenated (:func:`block_ss_bof`).
  Measured on TOSCA (76 shapes, 1500 FPS points, sigma 0.1), first tier: 76.7 (paper
  reading) -> 89.3 (signed words, square root, one SS-BoF with per-dimension weights:
  :func:`sirf_mass_descriptors`) -> 90.5 (+ failed rings from the nearest valid point)
  -> 91.7 (+ one block per dimension and sign) -> 94.9 (+ 5-point inverse-distance fill
  and word weights; ST 100, DCG 99.6); SI-HKS baseline 92.8 (ST 99.2, DCG 99.2). These
  choices were made on those TOSCA results (README, "Retrieval").
* **SI-HKS baseline**: the original SS-BoF, with a vocabulary learned by seeded
  k-means (:func:`learn_vocabulary`) and a Gaussian soft assignment
  (:func:`soft_assignment`).

Normalisation (:func:`ss_bof`): ``F`` is divided by its total (so it is a joint
distribution of word pairs of nearby points, independent of the number of points),
the upper triangle is taken with off-diagonal entries times ``sqrt(2)`` (so the
vector's L2 norm is ``F``'s Frobenius norm), and with ``normalise="l2"`` (the
default) the vector is scaled to unit L2 norm.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

import numpy as np
from scipy.cluster.vq import kmeans2

from sirf_viewer.engine.progress import ProgressCallback, report

Normalisation = Literal["l2", "sum"]
DEFAULT_SIGMA = 0.1  # spatial kernel width, fraction of the geodesic diameter
DEFAULT_FILL_NEIGHBOURS = 5  # failed-ring points: inverse-distance mean of this many nearest valid points
DEFAULT_WORD_WEIGHT_POWER = 2.0  # SI-RF word weights: coefficient of variation over the collection, squared
PCA_MAX_SAMPLES = 4000  # training rows (seeded subset) used to find a vocabulary's principal axes


class RetrievalInputError(ValueError):
    """Per-point features, distances or vocabularies of inconsistent shape."""


@dataclass(frozen=True, eq=False)
class Vocabulary:
    """A bag-of-features vocabulary learned by k-means on standardised (optionally projected) features.

    Attributes
    ----------
    words : (n_words, n_components) float64
        Cluster centres, in the units of :meth:`transform`.
    mean, scale : (n_features,) float64
        Standardisation ``(features - mean) / scale`` applied before assignment
        (``scale`` all ones when the vocabulary was learned with ``standardise=False``).
    sigma : float
        Width of the Gaussian soft assignment, in the units of :meth:`transform`.
    projection : (n_features, n_components) float64 or None
        Principal axes of the standardised training features (None: no projection,
        ``n_components = n_features``).
    """

    words: np.ndarray
    mean: np.ndarray
    scale: np.ndarray
    sigma: float
    projection: Optional[np.ndarray] = None

    @property
    def n_words(self) -> int:
        return int(self.words.shape[0])

    @property
    def n_features(self) -> int:
        return int(self.mean.shape[0])

    def transform(self, features: np.ndarray) -> np.ndarray:
        """(n, n_components) float64 standardised (and projected) features (n, n_features)."""
        Z = (np.asarray(features, dtype=np.float64) - self.mean) / self.scale
        return Z if self.projection is None else Z @ self.projection


def learn_vocabulary(
    features: np.ndarray,
    n_words: int = 48,
    seed: int = 0,
    sigma: Optional[float] = None,
    n_iter: int = 50,
    standardise: bool = True,
    n_components: Optional[int] = None,
) -> Vocabulary:
    """Seeded k-means (k-means++ start) on per-point features.

    Parameters
    ----------
    features : (n_samples, n_features) float
        Training features (for example SI-HKS of points from many shapes); NaN rows are dropped.
    n_words : int
        Vocabulary size.
    seed : int
        Seed of the k-means++ initialisation.
    sigma : float, optional
        Soft-assignment width in the units of :meth:`Vocabulary.transform`; by default the
        median distance from a training sample to its nearest word.
    n_iter : int
        k-means iterations.
    standardise : bool
        Scale every feature to unit variance before clustering (True: Shape Google's
        SI-HKS; False keeps the features' own relative scales and only centres them,
        better for long feature vectors whose many small entries are mostly noise).
    n_components : int, optional
        Project the (centred, standardised) features on their first ``n_components``
        principal axes before clustering (None: no projection). The axes are found on at
        most :data:`PCA_MAX_SAMPLES` training rows (a seeded subset: the SVD of all rows of
        5120-dimensional SI-RF would take minutes).
    """
    X = np.asarray(features, dtype=np.float64)
    if X.ndim != 2:
        raise RetrievalInputError(f"features must be (n_samples, n_features), got shape {X.shape}")
    X = X[np.isfinite(X).all(axis=1)]
    if X.shape[0] < n_words:
        raise RetrievalInputError(f"{X.shape[0]} finite training samples for {n_words} words")
    mean = X.mean(axis=0)
    scale = X.std(axis=0) if standardise else np.ones(X.shape[1])
    scale[scale <= 0] = 1.0
    Z = (X - mean) / scale
    projection = None
    if n_components is not None:
        if not 1 <= int(n_components) <= min(Z.shape):
            raise RetrievalInputError(f"n_components must be in [1, {min(Z.shape)}], got {n_components}")
        rows = np.random.default_rng(seed).permutation(Z.shape[0])[:PCA_MAX_SAMPLES]
        projection = principal_axes(Z[np.sort(rows)], int(n_components))
        Z = Z @ projection
    words, _ = kmeans2(Z, int(n_words), iter=int(n_iter), minit="++", seed=np.random.default_rng(seed))
    if sigma is None:
        sigma = float(np.median(np.sqrt(_squared_distances(Z, words).min(axis=1))))
        sigma = sigma if sigma > 0 else 1.0
    return Vocabulary(words, mean, scale, float(sigma), projection)


def principal_axes(Z: np.ndarray, n_components: int) -> np.ndarray:
    """(n_features, n_components) float64 leading principal axes of centred data ``Z`` (n, n_features).

    Signs are fixed (largest entry of each axis positive) so the result is deterministic.
    """
    _, _, Vt = np.linalg.svd(np.asarray(Z, dtype=np.float64), full_matrices=False)
    axes = Vt[:n_components].T
    signs = np.sign(axes[np.abs(axes).argmax(axis=0), np.arange(axes.shape[1])])
    return axes * np.where(signs == 0, 1.0, signs)


def soft_assignment(features: np.ndarray, vocabulary: Vocabulary) -> np.ndarray:
    """(n_points, n_words) float64 Gaussian soft assignment, each row summing to 1.

    ``theta_k(x) = c(x) exp(-||p(x) - w_k||^2 / (2 sigma^2))`` on standardised (projected)
    features; a row of NaN features gives a row of zeros (the point votes for nothing).
    """
    X = np.asarray(features, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != vocabulary.n_features:
        raise RetrievalInputError(
            f"features of shape {X.shape} for a vocabulary of {vocabulary.n_features}-dimensional features"
        )
    good = np.isfinite(X).all(axis=1)
    theta = np.zeros((X.shape[0], vocabulary.n_words))
    if good.any():
        sq = _squared_distances(vocabulary.transform(X[good]), vocabulary.words)
        logits = -sq / (2.0 * vocabulary.sigma**2)
        logits -= logits.max(axis=1, keepdims=True)  # stable: the nearest word has weight 1
        weights = np.exp(logits)
        theta[good] = weights / weights.sum(axis=1, keepdims=True)
    return theta


def code_sums(codes: np.ndarray) -> np.ndarray:
    """(n_points, n_dims * n_bases) float64 ``|code|`` summed over the circular shifts, not normalised.

    Parameters
    ----------
    codes : (n_points, n_dims, n_bases, n_shifts) float
        Shift-invariant sparse codes (``engine.sisc.encode``). Word index = ``dim * n_bases + basis``.

    Notes
    -----
    Unlike :func:`pooled_codes` the total code mass of a point is kept: it grows with how
    far the point's ring descriptors are from the dictionary's mean (for example the high
    AGD of an extremity), information a per-point normalisation throws away.
    """
    C = np.asarray(codes)
    if C.ndim != 4:
        raise RetrievalInputError(f"codes must be (n_points, n_dims, n_bases, n_shifts), got shape {C.shape}")
    # summed in the codes' own precision (float32 from encode): a float64 copy of all codes
    # was 1.6 s and 600 MB at 1500 points
    return np.abs(C).sum(axis=3, dtype=np.float64).reshape(C.shape[0], -1)


def signed_code_sums(codes: np.ndarray) -> np.ndarray:
    """(n_points, 2 * n_dims * n_bases) float64 positive and negative code parts summed over the shifts.

    Columns ``[0, W)`` hold ``sum_k max(s[k], 0)`` and ``[W, 2W)`` hold ``sum_k max(-s[k], 0)``
    for every (dimension, basis) word, ``W = n_dims * n_bases`` (word index
    ``sign * W + dim * n_bases + basis``); their sum is :func:`code_sums`. Shift invariant
    like ``|code|``, but keeps whether an atom was added or subtracted: the ring
    descriptors are standardised by the dictionary's mean before coding, so the sign tells
    a ring above the mean (say, the high AGD of an extremity) from one below it, which
    ``|code|`` cannot. Use with ``n_dims = 2 * n_dims`` in :func:`dimension_weights`.
    """
    C = np.asarray(codes)
    if C.ndim != 4:
        raise RetrievalInputError(f"codes must be (n_points, n_dims, n_bases, n_shifts), got shape {C.shape}")
    positive = np.maximum(C, 0).sum(axis=3, dtype=np.float64).reshape(C.shape[0], -1)
    negative = np.maximum(-C, 0).sum(axis=3, dtype=np.float64).reshape(C.shape[0], -1)
    return np.concatenate([positive, negative], axis=1)


def pooled_codes(codes: np.ndarray, valid: Optional[np.ndarray] = None) -> np.ndarray:
    """Sparse codes as soft word assignments: (n_points, n_dims * n_bases) float64, rows sum to 1.

    Parameters
    ----------
    codes : (n_points, n_dims, n_bases, n_shifts) float
        Shift-invariant sparse codes (``engine.sisc.encode``).
    valid : (n_points,) bool, optional
        Points to keep; the others (and points whose codes are all zero or not finite)
        get a zero row and take no part in the SS-BoF.

    Notes
    -----
    ``|code|`` is summed over the shifts, which makes the word weights invariant to
    the starting point of the rings. Word index = ``dim * n_bases + basis``.
    """
    weights = code_sums(codes)
    keep = np.isfinite(weights).all(axis=1)
    if valid is not None:
        keep &= np.asarray(valid, dtype=bool).reshape(-1)
    weights[~keep] = 0.0
    total = weights.sum(axis=1, keepdims=True)
    return np.divide(weights, total, out=np.zeros_like(weights), where=total > 0)


def balance_dimensions(theta: np.ndarray, n_dims: int) -> np.ndarray:
    """Give every descriptor dimension the same weight in pooled codes.

    Each of the ``n_dims`` dictionaries (one per low-level descriptor) has its own code
    magnitudes, so a plain per-point normalisation lets the dimensions with the largest
    codes dominate. Here each dimension's block of words (columns ``l * n_bases ...``)
    is renormalised to sum ``1 / n_dims`` (a block that is all zero stays zero).

    Parameters
    ----------
    theta : (n_points, n_dims * n_bases) float
        Pooled codes (:func:`pooled_codes`).
    n_dims : int
        Number of descriptor dimensions (8 for SDF, SI-HKS 1-6, AGD).
    """
    T = np.asarray(theta, dtype=np.float64)
    if T.ndim != 2 or n_dims < 1 or T.shape[1] % n_dims:
        raise RetrievalInputError(f"cannot split {T.shape} pooled codes into {n_dims} descriptor dimensions")
    W = T.reshape(T.shape[0], n_dims, -1)
    total = W.sum(axis=2, keepdims=True)
    W = np.divide(W, total * n_dims, out=np.zeros_like(W), where=total > 0)
    return W.reshape(T.shape)


def spatial_kernel(distances: np.ndarray, sigma: float = DEFAULT_SIGMA) -> np.ndarray:
    """(n_points, n_points) float64 ``exp(-d^2 / sigma^2)``; same units for ``d`` and ``sigma``."""
    if not sigma > 0:
        raise RetrievalInputError(f"sigma must be positive, got {sigma}")
    D = np.asarray(distances, dtype=np.float64)
    return np.exp(-((D / sigma) ** 2))


def ss_bof(
    theta: np.ndarray,
    distances: np.ndarray,
    sigma: float = DEFAULT_SIGMA,
    normalise: Normalisation = "l2",
    power: float = 1.0,
) -> np.ndarray:
    """Spatially-sensitive bag of features of one shape.

    Parameters
    ----------
    theta : (n_points, n_words) float
        Word distribution of each sampled point (rows sum to 1, or 0 for ignored points).
    distances : (n_points, n_points) float
        Distances between the points, in units of the geodesic diameter.
    sigma : float
        Spatial kernel width, fraction of the geodesic diameter.
    normalise : "l2" or "sum"
        ``"sum"``: ``F`` divided by its total; ``"l2"``: then scaled to unit L2 norm.
    power : float
        Entries of ``F / total`` are raised to this power before the L2 scaling
        (1: Shape Google; 0.5: the Hellinger / power normalisation common for bags of
        words, which damps the few dominant word pairs).

    Returns
    -------
    (n_words * (n_words + 1) / 2,) float64
        Upper triangle of ``F`` (row-major, diagonal included), off-diagonal entries times sqrt(2).
    """
    T = np.asarray(theta, dtype=np.float64)
    D = np.asarray(distances, dtype=np.float64)
    if T.ndim != 2 or D.shape != (T.shape[0], T.shape[0]):
        raise RetrievalInputError(
            f"theta {T.shape} and distances {D.shape} do not match "
            "(expected (n_points, n_words) and (n_points, n_points))"
        )
    F = T.T @ spatial_kernel(0.5 * (D + D.T), sigma) @ T
    return _vectorise(F, normalise, power)


def bag_of_features(theta: np.ndarray) -> np.ndarray:
    """(n_words,) float64 plain bag of features: the mean word distribution (sums to 1)."""
    T = np.asarray(theta, dtype=np.float64)
    total = T.sum()
    return T.sum(axis=0) / total if total > 0 else T.sum(axis=0)


def l2_distance_matrix(vectors: np.ndarray) -> np.ndarray:
    """(n_shapes, n_shapes) float64 Euclidean distances between rows of ``vectors`` (n_shapes, D)."""
    X = np.asarray(vectors, dtype=np.float64)
    sq = np.einsum("ij,ij->i", X, X)
    D2 = sq[:, None] + sq[None, :] - 2.0 * (X @ X.T)
    D = np.sqrt(np.maximum(D2, 0.0))
    np.fill_diagonal(D, 0.0)
    return D


def _vectorise(F: np.ndarray, normalise: Normalisation, power: float = 1.0) -> np.ndarray:
    if normalise not in ("l2", "sum"):
        raise RetrievalInputError(f"unknown normalisation {normalise!r} (use 'l2' or 'sum')")
    if not power > 0:
        raise RetrievalInputError(f"power must be positive, got {power}")
    total = F.sum()
    if total > 0:
        F = F / total
    if power != 1.0:
        F = np.sign(F) * np.abs(F) ** power
    rows, cols = np.triu_indices(F.shape[0])
    vec = F[rows, cols] * np.where(rows == cols, 1.0, np.sqrt(2.0))
    if normalise == "l2":
        norm = np.linalg.norm(vec)
        if norm > 0:
            vec = vec / norm
    return vec


def _squared_distances(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    sq = np.einsum("ij,ij->i", A, A)[:, None] + np.einsum("ij,ij->i", B, B)[None, :] - 2.0 * A @ B.T
    return np.maximum(sq, 0.0)


# ------------------------------------------------------------------ a whole collection


def class_labels_from_names(files: list[str]) -> list[str]:
    """Default class of each shape, from its path relative to the dataset folder.

    When the meshes lie in more than one folder, the class is the name of the folder
    holding the file (``dogs/a.off`` -> ``dogs``); otherwise it is the file name without
    its suffix, trailing digits and trailing ``_-. `` (``cat0.off`` -> ``cat``,
    ``horse_12.ply`` -> ``horse``). A name made only of digits keeps them.
    """
    parents = {str(Path(f).parent) for f in files}
    labels = []
    for f in files:
        path = Path(f)
        if len(parents) > 1:
            labels.append(path.parent.name or ".")
        else:
            stem = path.stem.rstrip("0123456789").rstrip("_-. ")
            labels.append(stem or path.stem)
    return labels


def sirf_descriptors(
    code_words: list[np.ndarray],
    point_distances: list[np.ndarray],
    sigma: float = DEFAULT_SIGMA,
    normalise: Normalisation = "l2",
    n_dims: Optional[int] = 8,
    power: float = 1.0,
    progress: Optional[ProgressCallback] = None,
) -> np.ndarray:
    """(n_shapes, n_words (n_words + 1) / 2) float64 SS-BoF of each shape from its pooled sparse codes.

    Parameters
    ----------
    code_words : list of (n_points_s, n_words) float
        :func:`pooled_codes` of each shape (the words must be the same dictionary).
    point_distances : list of (n_points_s, n_points_s) float
        Distances between each shape's points / its geodesic diameter.
    n_dims : int or None
        Descriptor dimensions to balance (:func:`balance_dimensions`); None: no balancing.
    power : float
        See :func:`ss_bof`.
    """
    out = []
    for k, (theta, dist) in enumerate(zip(code_words, point_distances)):
        report(progress, "SI-RF SS-BoF", k / max(1, len(code_words)))
        if n_dims:
            theta = balance_dimensions(theta, n_dims)
        out.append(ss_bof(theta, dist, sigma, normalise, power))
    report(progress, "SI-RF SS-BoF", 1.0)
    return np.array(out)


def dimension_weights(
    code_sums_list: list[np.ndarray], n_dims: int, valid: Optional[list[np.ndarray]] = None
) -> np.ndarray:
    """(n_words,) float64 weights giving every descriptor dimension the same mean code mass.

    The weight of each word of dimension ``l`` is ``1 / (n_dims * m_l)``, with ``m_l`` the
    mean over all valid points of the collection of the point's total code mass in that
    dimension. Unlike :func:`balance_dimensions` this is one weight per dimension for the
    whole collection: how the mass of a point is spread over the dimensions, and how large
    it is, stays in the descriptor. Learned without labels, like a vocabulary.

    Parameters
    ----------
    code_sums_list : list of (n_points_s, n_dims * n_bases) float
        :func:`code_sums` of each shape.
    n_dims : int
        Number of descriptor dimensions.
    valid : list of (n_points_s,) bool, optional
        Points to use (others ignored, for example failed rings).
    """
    totals, count = None, 0
    for k, S in enumerate(code_sums_list):
        S = np.asarray(S, dtype=np.float64)
        if S.ndim != 2 or n_dims < 1 or S.shape[1] % n_dims:
            raise RetrievalInputError(f"cannot split code sums of shape {S.shape} into {n_dims} descriptor dimensions")
        if valid is not None:
            S = S[np.asarray(valid[k], dtype=bool)]
        S = S[np.isfinite(S).all(axis=1)]
        block = S.reshape(S.shape[0], n_dims, -1).sum(axis=(0, 2))
        totals = block if totals is None else totals + block
        count += S.shape[0]
    if totals is None or count == 0:
        raise RetrievalInputError("no valid points to weight the descriptor dimensions")
    mean = totals / count
    per_dim = np.divide(1.0, n_dims * mean, out=np.zeros_like(mean), where=mean > 0)
    n_bases = np.asarray(code_sums_list[0]).shape[1] // n_dims
    return np.repeat(per_dim, n_bases)


def sirf_mass_descriptors(
    code_sums_list: list[np.ndarray],
    point_distances: list[np.ndarray],
    valid: Optional[list[np.ndarray]] = None,
    sigma: float = DEFAULT_SIGMA,
    n_dims: int = 8,
    power: float = 1.0,
    normalise: Normalisation = "l2",
    weights: Optional[np.ndarray] = None,
    progress: Optional[ProgressCallback] = None,
) -> tuple[np.ndarray, np.ndarray]:
    """SS-BoF of each shape with its sparse codes as word weights, code mass kept.

    ``theta(x) = w * code_sums(x)`` (word weights :func:`dimension_weights`, not normalised
    per point), then :func:`ss_bof` (which normalises each shape's ``F`` by its total).
    Invalid points get a zero row.

    Returns
    -------
    vectors : (n_shapes, n_words (n_words + 1) / 2) float64
    weights : (n_words,) float64 the word weights used
    """
    if weights is None:
        weights = dimension_weights(code_sums_list, n_dims, valid)
    out = []
    for k, (S, dist) in enumerate(zip(code_sums_list, point_distances)):
        report(progress, "SI-RF SS-BoF", k / max(1, len(code_sums_list)))
        theta = np.asarray(S, dtype=np.float64) * weights
        keep = np.isfinite(theta).all(axis=1)
        if valid is not None:
            keep &= np.asarray(valid[k], dtype=bool)
        theta[~keep] = 0.0
        out.append(ss_bof(theta, dist, sigma, normalise, power))
    report(progress, "SI-RF SS-BoF", 1.0)
    return np.array(out), weights


def fill_failed_points(
    values: np.ndarray, point_distances: np.ndarray, valid: np.ndarray, n_neighbours: int = 1
) -> np.ndarray:
    """Per-point values with every invalid point given the values of its nearest valid point(s).

    SI-RF is undefined where a point's rings failed (a level set in several pieces
    around a limb junction, ...): about 20% of the FPS points of TOSCA's human shapes,
    at places that move with the pose. Leaving those points out punches pose-dependent
    holes in the spatial histogram (:func:`ss_bof`); filling them from the geodesically
    nearest valid points (nearest-neighbour or inverse-distance interpolation of the
    per-point field) keeps the point set, and so the spatial kernel, what it was.

    Parameters
    ----------
    values : (n_points, n_values) float
        Per-point values (for example :func:`signed_code_sums`).
    point_distances : (n_points, n_points) float
        Distances between the points (any units).
    valid : (n_points,) bool
        Points whose values are trustworthy (``ring_ok``); rows with non-finite values
        count as invalid too.
    n_neighbours : int
        1: the values of the nearest valid point (ties go to the valid point listed
        first). ``k > 1``: the inverse-distance weighted mean (weights ``1 / d``) of the
        ``k`` nearest valid points (all of them when there are fewer), a smoother
        interpolation that depends less on which single point happens to be nearest; a
        valid point at distance 0 takes all the weight.

    Returns
    -------
    (n_points, n_values) float64
        A copy; valid rows unchanged.
    """
    V = np.asarray(values, dtype=np.float64)
    D = np.asarray(point_distances, dtype=np.float64)
    ok = np.asarray(valid, dtype=bool).reshape(-1)
    if V.ndim != 2 or ok.shape != (V.shape[0],) or D.shape != (V.shape[0], V.shape[0]):
        raise RetrievalInputError(
            f"values {V.shape}, distances {D.shape} and valid {ok.shape} do not match "
            "(expected (n_points, n_values), (n_points, n_points), (n_points,))"
        )
    if int(n_neighbours) < 1:
        raise RetrievalInputError(f"n_neighbours must be at least 1, got {n_neighbours}")
    ok = ok & np.isfinite(V).all(axis=1)
    if not ok.any():
        raise RetrievalInputError("no valid point to take the values from")
    good, bad = np.flatnonzero(ok), np.flatnonzero(~ok)
    out = V.copy()
    if bad.size == 0:
        return out
    Dg = D[np.ix_(bad, good)]
    k = min(int(n_neighbours), good.size)
    if k == 1:
        out[bad] = V[good[np.argmin(Dg, axis=1)]]
        return out
    near = np.argpartition(Dg, k - 1, axis=1)[:, :k]  # (n_bad, k) columns of the k nearest valid points
    d = np.take_along_axis(Dg, near, axis=1)
    with np.errstate(divide="ignore"):
        w = np.where(d.min(axis=1, keepdims=True) > 0, 1.0 / d, (d <= 0).astype(np.float64))
    w /= w.sum(axis=1, keepdims=True)
    out[bad] = np.einsum("bk,bkv->bv", w, V[good[near]])
    return out


def word_variation_weights(
    word_masses: np.ndarray, n_blocks: int, power: float = DEFAULT_WORD_WEIGHT_POWER
) -> np.ndarray:
    """(n_words,) float64 word weights: how much each word's share of its block varies over a collection.

    For every shape ``s`` and word ``w`` of block ``b``, ``p_s(w)`` is the word's share of
    the block's mass in that shape (``word_masses[s, w] / sum of word_masses[s, b]``). The
    weight of ``w`` is ``(std_s p_s(w) / mean_s p_s(w)) ** power``: the coefficient of
    variation of the share over the shapes, an unsupervised, IDF-like discriminative
    weight (a word every shape uses in the same proportion tells the shapes nothing).
    With ``power=2`` on the word weights of :func:`block_ss_bof` and its square-root
    normalisation, each entry of a shape's vector is scaled by the coefficient of
    variation of both its words. Learned from the collection without labels, like a
    k-means vocabulary (Shape Google) or :func:`dimension_weights`, so a shape's
    descriptor depends on the collection it is in: keep the weights to add queries later.

    Parameters
    ----------
    word_masses : (n_shapes, n_words) float
        Total word weight of each shape (``theta.sum(axis=0)`` of each shape's points).
    n_blocks : int
        Number of equal contiguous blocks of words, as in :func:`block_ss_bof`.
    power : float
        Exponent of the coefficient of variation (0: all weights 1).

    Returns
    -------
    (n_words,) float64, non-negative; 0 for a word no shape uses or all shapes use alike.
    """
    M = np.asarray(word_masses, dtype=np.float64)
    if M.ndim != 2 or M.shape[0] < 2:
        raise RetrievalInputError(f"word masses must be (n_shapes >= 2, n_words), got shape {M.shape}")
    if n_blocks < 1 or M.shape[1] % n_blocks:
        raise RetrievalInputError(f"cannot cut {M.shape[1]} words into {n_blocks} equal blocks")
    if not np.isfinite(M).all() or (M < 0).any():
        raise RetrievalInputError("word masses must be finite and non-negative")
    if not power >= 0:
        raise RetrievalInputError(f"power must be non-negative, got {power}")
    B = M.reshape(M.shape[0], n_blocks, -1)
    total = B.sum(axis=2, keepdims=True)
    share = np.divide(B, total, out=np.zeros_like(B), where=total > 0).reshape(M.shape)
    mean = share.mean(axis=0)
    cv = np.divide(share.std(axis=0), mean, out=np.zeros_like(mean), where=mean > 0)
    return cv**power


def sign_blocks_by_dimension(signed_sums: np.ndarray, n_dims: int) -> np.ndarray:
    """Reorder :func:`signed_code_sums` columns from sign-major to dimension-major.

    Input columns ``sign * n_dims * n_bases + dim * n_bases + basis``; output columns
    ``dim * 2 * n_bases + sign * n_bases + basis``, so that each descriptor dimension's
    positive and negative words are one contiguous block of ``2 * n_bases`` columns.

    Parameters
    ----------
    signed_sums : (n_points, 2 * n_dims * n_bases) float
    n_dims : int

    Returns
    -------
    (n_points, 2 * n_dims * n_bases) float64
    """
    S = np.asarray(signed_sums, dtype=np.float64)
    if S.ndim != 2 or n_dims < 1 or S.shape[1] % (2 * n_dims):
        raise RetrievalInputError(
            f"cannot split signed code sums of shape {S.shape} into 2 signs x {n_dims} dimensions"
        )
    return S.reshape(S.shape[0], 2, n_dims, -1).transpose(0, 2, 1, 3).reshape(S.shape)


def block_ss_bof(
    theta: np.ndarray, distances: np.ndarray, n_blocks: int, sigma: float = DEFAULT_SIGMA, power: float = 1.0
) -> np.ndarray:
    """SS-BoF of each block of words on its own, concatenated (a block-diagonal ``F``).

    The words (columns of ``theta``) are cut into ``n_blocks`` equal contiguous blocks
    (for SI-RF: one per descriptor dimension). Each block gets its own
    ``F_b = theta_b^T K theta_b`` (:func:`ss_bof`: divided by its total, raised to
    ``power``, upper triangle, unit L2 norm); the blocks are concatenated and divided by
    ``sqrt(n_blocks)``, so the vector has unit norm and every block the same weight. The
    words of different blocks do not co-occur in the descriptor: their relative scales
    (one dictionary per descriptor dimension) no longer matter, and a block with a few
    large codes cannot drown the others (intra-normalisation).

    Parameters
    ----------
    theta : (n_points, n_words) float
        Word weights of each point, ``n_words`` a multiple of ``n_blocks``.
    distances : (n_points, n_points) float
        Distances between the points / the geodesic diameter.
    n_blocks : int
    sigma, power
        See :func:`ss_bof`.

    Returns
    -------
    (n_blocks * b (b + 1) / 2,) float64 with ``b = n_words / n_blocks``; unit L2 norm unless all zero.
    """
    T = np.asarray(theta, dtype=np.float64)
    D = np.asarray(distances, dtype=np.float64)
    if T.ndim != 2 or D.shape != (T.shape[0], T.shape[0]):
        raise RetrievalInputError(
            f"theta {T.shape} and distances {D.shape} do not match "
            "(expected (n_points, n_words) and (n_points, n_points))"
        )
    if n_blocks < 1 or T.shape[1] % n_blocks:
        raise RetrievalInputError(f"cannot cut {T.shape[1]} words into {n_blocks} equal blocks")
    KT = spatial_kernel(0.5 * (D + D.T), sigma) @ T  # the n^2 part once for all blocks
    width = T.shape[1] // n_blocks
    parts = [
        _vectorise(T[:, b * width : (b + 1) * width].T @ KT[:, b * width : (b + 1) * width], "l2", power)
        for b in range(n_blocks)
    ]
    return np.concatenate(parts) / np.sqrt(n_blocks)


SirfBlocks = Literal["dimension-sign", "dimension"]
WordWeights = Literal["variation", "none"]


def sirf_block_descriptors(
    signed_sums_list: list[np.ndarray],
    point_distances: list[np.ndarray],
    valid: Optional[list[np.ndarray]] = None,
    sigma: float = DEFAULT_SIGMA,
    n_dims: int = 8,
    power: float = 0.5,
    blocks: SirfBlocks = "dimension-sign",
    fill_failed: bool = True,
    n_neighbours: int = DEFAULT_FILL_NEIGHBOURS,
    word_weights: WordWeights = "variation",
    weight_power: float = DEFAULT_WORD_WEIGHT_POWER,
    weights: Optional[np.ndarray] = None,
    progress: Optional[ProgressCallback] = None,
) -> np.ndarray:
    """SI-RF SS-BoF: signed code sums as words, one SS-BoF block per group of words.

    For each shape: points whose rings failed take the inverse-distance weighted mean of
    the code sums of their ``n_neighbours`` nearest valid points (:func:`fill_failed_points`;
    ``n_neighbours=1``: the nearest one's; ``fill_failed=False`` gives them a zero row
    instead); every word is multiplied by its collection weight
    (``word_weights="variation"``: :func:`word_variation_weights`, the coefficient of
    variation of the word's share of its (dimension, sign) group over the shapes, to the power
    ``weight_power``, whatever ``blocks``; learned
    from these shapes without labels); then :func:`block_ss_bof` with one block per
    (descriptor dimension, sign) (``blocks="dimension-sign"``, ``2 * n_dims`` blocks of
    ``n_bases`` words: the columns of :func:`signed_code_sums` as they are) or per
    descriptor dimension (``"dimension"``, ``n_dims`` blocks of ``2 * n_bases`` words,
    after :func:`sign_blocks_by_dimension`).

    Parameters
    ----------
    signed_sums_list : list of (n_points_s, 2 * n_dims * n_bases) float
        :func:`signed_code_sums` of each shape (same dictionary).
    point_distances : list of (n_points_s, n_points_s) float
        Distances between each shape's points / its geodesic diameter.
    valid : list of (n_points_s,) bool, optional
        ``ring_ok`` of each shape (None: every finite row is valid).
    sigma, power
        See :func:`ss_bof`.
    n_dims : int
        Descriptor dimensions (8: SDF, SI-HKS 1-6, AGD).
    n_neighbours : int
        See :func:`fill_failed_points`.
    word_weights : "variation" or "none"
        Collection word weights (needs at least 2 shapes unless ``weights`` is given), or none.
    weight_power : float
        Exponent of the coefficient of variation (:func:`word_variation_weights`).
    weights : (2 * n_dims * n_bases,) float, optional
        Word weights to use instead of learning them (for example those of a reference
        collection, to describe new queries the same way), in the column order of
        ``signed_sums_list``; overrides ``word_weights``.

    Returns
    -------
    (n_shapes, n_blocks * b (b + 1) / 2) float64, unit rows
        ``b`` the words per block (``n_bases`` or ``2 * n_bases``). A block whose words all
        have weight 0 is a zero block (the row's norm is then below 1).
    """
    if blocks not in ("dimension-sign", "dimension"):
        raise RetrievalInputError(f"unknown SI-RF blocks {blocks!r} (use 'dimension-sign' or 'dimension')")
    if word_weights not in ("variation", "none"):
        raise RetrievalInputError(f"unknown SI-RF word weights {word_weights!r} (use 'variation' or 'none')")

    def words_of(k: int) -> np.ndarray:  # filled signed sums of shape k, (n_points, n_words)
        S = np.asarray(signed_sums_list[k], dtype=np.float64)
        if S.ndim != 2 or n_dims < 1 or S.shape[1] % (2 * n_dims):
            raise RetrievalInputError(f"shape {k}: signed code sums of shape {S.shape} for {n_dims} dimensions")
        ok = np.ones(S.shape[0], bool) if valid is None else np.asarray(valid[k], dtype=bool).reshape(-1)
        if ok.shape != (S.shape[0],):
            raise RetrievalInputError(f"shape {k}: {S.shape[0]} points but {ok.size} validity flags")
        ok = ok & np.isfinite(S).all(axis=1)
        dist = point_distances[k]
        return fill_failed_points(S, dist, ok, n_neighbours) if fill_failed else np.where(ok[:, None], S, 0.0)

    n_shapes = len(signed_sums_list)
    if weights is not None:
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
    elif word_weights == "variation":  # a first pass for the collection statistics (one shape in memory at a time)
        masses = []
        for k in range(n_shapes):
            report(progress, "SI-RF word weights", k / max(1, n_shapes))
            masses.append(words_of(k).sum(axis=0))
        w = word_variation_weights(np.array(masses), 2 * n_dims, weight_power)
    else:
        w = None
    out = []
    for k in range(n_shapes):
        report(progress, "SI-RF SS-BoF", k / max(1, n_shapes))
        S, dist = words_of(k), point_distances[k]
        if w is not None:
            if w.shape != (S.shape[1],):
                raise RetrievalInputError(f"{w.size} word weights for {S.shape[1]} words")
            S = S * w
        if blocks == "dimension":
            out.append(block_ss_bof(sign_blocks_by_dimension(S, n_dims), dist, n_dims, sigma, power))
        else:
            out.append(block_ss_bof(S, dist, 2 * n_dims, sigma, power))
    report(progress, "SI-RF SS-BoF", 1.0)
    return np.array(out)


def vocabulary_descriptors(
    features: list[np.ndarray],
    point_distances: list[np.ndarray],
    n_words: int = 48,
    sigma: float = DEFAULT_SIGMA,
    seed: int = 0,
    samples_per_shape: int = 300,
    normalise: Normalisation = "l2",
    power: float = 1.0,
    standardise: bool = True,
    n_components: Optional[int] = None,
    stage: str = "SS-BoF",
    progress: Optional[ProgressCallback] = None,
) -> tuple[np.ndarray, Vocabulary]:
    """SS-BoF with a learned vocabulary (Shape Google): k-means words, soft assignment, spatial pairs.

    The vocabulary is learned without labels from ``samples_per_shape`` finite points
    drawn (seeded) from every shape of the collection.

    Parameters
    ----------
    features : list of (n_points_s, n_features) float
        Per-point features of each shape; rows with a NaN vote for no word.
    point_distances : list of (n_points_s, n_points_s) float
        Distances between each shape's points / its geodesic diameter.
    n_words, seed, standardise, n_components
        See :func:`learn_vocabulary`.
    sigma, normalise, power
        See :func:`ss_bof`.

    Returns
    -------
    vectors : (n_shapes, n_words (n_words + 1) / 2) float64
    vocabulary : Vocabulary
    """
    rng = np.random.default_rng(seed)
    training = []
    for X in features:
        X = np.asarray(X)
        rows = np.flatnonzero(np.isfinite(X).all(axis=1))
        take = rng.choice(rows, size=min(samples_per_shape, rows.size), replace=False)
        training.append(X[np.sort(take)].astype(np.float64))
    vocabulary = learn_vocabulary(
        np.concatenate(training), n_words=n_words, seed=seed, standardise=standardise, n_components=n_components
    )
    out = []
    for k, (X, dist) in enumerate(zip(features, point_distances)):
        report(progress, stage, k / max(1, len(features)))
        out.append(ss_bof(soft_assignment(X, vocabulary), dist, sigma, normalise, power))
    report(progress, stage, 1.0)
    return np.array(out), vocabulary


def sihks_descriptors(
    features: list[np.ndarray],
    point_distances: list[np.ndarray],
    n_words: int = 48,
    sigma: float = DEFAULT_SIGMA,
    seed: int = 0,
    samples_per_shape: int = 300,
    normalise: Normalisation = "l2",
    power: float = 1.0,
    progress: Optional[ProgressCallback] = None,
) -> tuple[np.ndarray, Vocabulary]:
    """The original SS-BoF baseline: k-means vocabulary on standardised SI-HKS (:func:`vocabulary_descriptors`).

    Parameters
    ----------
    features : list of (n_points_s, n_features) float
        SI-HKS (or any per-point feature) of each shape's points.
    point_distances : list of (n_points_s, n_points_s) float
        As in :func:`sirf_descriptors`.
    """
    return vocabulary_descriptors(
        features,
        point_distances,
        n_words=n_words,
        sigma=sigma,
        seed=seed,
        samples_per_shape=samples_per_shape,
        normalise=normalise,
        power=power,
        stage="SI-HKS SS-BoF",
        progress=progress,
    )
