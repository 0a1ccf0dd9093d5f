"""One SS-BoF vector per shape of a collection, from the per-point data ``sirf batch`` cached (paper section 4.3).

:func:`shape_vectors` is the dispatch over the SI-RF word variants (signed, mass or pooled
code words; blocks; the fill of points whose rings failed; word weights) and the SI-HKS
baseline (k-means vocabulary), all built by :mod:`.ssbof`. :class:`RetrievalOptions` holds the
choices; its defaults are the measured best (docs/benchmarks.md, retrieval).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from sirf_viewer.engine.features.descriptors import DESCRIPTOR_NAMES
from sirf_viewer.engine.retrieval.choices import FAILED_RINGS, SIRF_BLOCKS, SIRF_WORD_WEIGHTS, SIRF_WORDS
from sirf_viewer.engine.retrieval.ssbof import (
    DEFAULT_FILL_NEIGHBOURS,
    DEFAULT_SIGMA,
    DEFAULT_WORD_WEIGHT_POWER,
    RetrievalInputError,
    block_ss_bof,
    fill_failed_points,
    sihks_descriptors,
    sirf_block_descriptors,
    sirf_descriptors,
    sirf_mass_descriptors,
)

#: what :func:`load_entries` reads of a cache entry
ENTRY_ARRAYS = ("sihks", "point_distances", "code_words", "signed_code_sums", "ring_ok")


@dataclass(frozen=True, kw_only=True)
class RetrievalOptions:
    """How the shape vectors are built.

    Attributes
    ----------
    sigma : float
        Spatial kernel width, fraction of the geodesic diameter (> 0).
    n_words, seed, power : int, int, float
        SI-HKS: k-means vocabulary size and seed; power on the normalised SS-BoF entries.
    balance : bool
        Pooled SI-RF words: give the 8 descriptor dimensions equal weight.
    sirf_words : "signed", "mass" or "pooled"
        ``signed``/``mass``: ``signed_code_sums`` split by sign or added up; ``pooled``: the
        pooled codes normalised per point (:func:`~.ssbof.sirf_descriptors`).
    sirf_power : float
        SI-RF power on the normalised SS-BoF entries (> 0).
    sirf_blocks : "dimension-sign", "dimension" or "none"
        Signed/mass words: one SS-BoF per descriptor dimension and sign, per dimension, or one
        with per-dimension weights (:func:`~.ssbof.sirf_mass_descriptors`).
    failed_rings : "idw", "nearest" or "drop"
        Signed/mass words of points whose rings failed: the inverse-distance mean of the
        ``fill_neighbours`` nearest valid points, the nearest one's, or none.
    fill_neighbours : int
        Valid points an ``idw`` fill averages (>= 1).
    sirf_word_weights : "variation" or "none"
        Signed words in blocks: weights from :func:`~.ssbof.word_variation_weights` (exponent
        ``sirf_weight_power`` >= 0).
    """

    sigma: float = DEFAULT_SIGMA
    n_words: int = 48
    seed: int = 0
    power: float = 1.0
    balance: bool = True
    sirf_words: str = "signed"
    sirf_power: float = 0.5
    sirf_blocks: str = "dimension-sign"
    failed_rings: str = "idw"
    fill_neighbours: int = DEFAULT_FILL_NEIGHBOURS
    sirf_word_weights: str = "variation"
    sirf_weight_power: float = DEFAULT_WORD_WEIGHT_POWER

    def __post_init__(self) -> None:
        for name, allowed in (
            ("sirf_words", SIRF_WORDS),
            ("sirf_blocks", SIRF_BLOCKS),
            ("failed_rings", FAILED_RINGS),
            ("sirf_word_weights", SIRF_WORD_WEIGHTS),
        ):
            if getattr(self, name) not in allowed:
                raise RetrievalInputError(f"{name} {getattr(self, name)!r}: use one of {', '.join(allowed)}")
        for name in ("sigma", "power", "sirf_power"):
            if not getattr(self, name) > 0:
                raise RetrievalInputError(f"{name} must be positive, got {getattr(self, name)}")
        if int(self.fill_neighbours) < 1:
            raise RetrievalInputError(f"fill_neighbours must be at least 1, got {self.fill_neighbours}")
        if not self.sirf_weight_power >= 0:
            raise RetrievalInputError(f"sirf_weight_power must be non-negative, got {self.sirf_weight_power}")


def load_entries(paths: Sequence[str | os.PathLike]) -> list[dict]:
    """The arrays :func:`shape_vectors` needs from each cache entry (``.npz`` of ``sirf batch``).

    Raises
    ------
    RetrievalInputError
        An entry without SI-HKS or point distances (names the file).
    CacheEntryError
        An entry that is not a readable ``.npz`` of plain arrays (names the file).
    """
    from sirf_viewer.engine.retrieval.batch import load_cache_entry

    entries = []
    for path in paths:
        data = load_cache_entry(path, ENTRY_ARRAYS + ("sihks", "point_distances"))
        if "sihks" not in data or "point_distances" not in data:
            raise RetrievalInputError(f"{path}: not a retrieval cache entry (no sihks / point_distances)")
        entries.append({name: data[name] for name in ENTRY_ARRAYS if name in data})
    return entries


def shape_vectors(entries: Sequence[dict], options: RetrievalOptions = RetrievalOptions()) -> dict[str, np.ndarray]:
    """SS-BoF vectors for each method the entries support: ``{"sirf": (n, D1), "sihks": (n, D2)}``.

    SI-RF is left out when the entries have no sparse codes (a batch run without a dictionary).

    Raises
    ------
    RetrievalInputError
        Signed/mass words asked for but the entries only have pooled codes (an older batch
        run), or the pooled words do not split into the 8 dimensions.
    """
    distances = [e["point_distances"].astype(np.float64) for e in entries]
    n_dims = len(DESCRIPTOR_NAMES)
    out = {}
    has_codes = all("code_words" in e for e in entries)
    signed = all("signed_code_sums" in e and "ring_ok" in e for e in entries)
    if options.sirf_words in ("signed", "mass") and signed:
        sums = [e["signed_code_sums"].astype(np.float64) for e in entries]
        out["sirf"] = _signed_word_vectors(sums, distances, [e["ring_ok"] for e in entries], n_dims, options)
    elif options.sirf_words in ("signed", "mass") and has_codes:
        raise RetrievalInputError(
            "the entries have no signed_code_sums (written by an older 'sirf batch'): "
            "describe the shapes again, or use pooled SI-RF words"
        )
    elif has_codes:
        out["sirf"] = sirf_descriptors(
            [e["code_words"] for e in entries],
            distances,
            options.sigma,
            n_dims=n_dims if options.balance else None,
            power=options.sirf_power,
        )
    out["sihks"], _ = sihks_descriptors(
        [e["sihks"] for e in entries],
        distances,
        n_words=options.n_words,
        sigma=options.sigma,
        seed=options.seed,
        power=options.power,
    )
    return out


def _signed_word_vectors(
    sums: list, distances: list, valid: list, n_dims: int, options: RetrievalOptions
) -> np.ndarray:
    """SI-RF SS-BoF of signed or mass words (see :func:`shape_vectors`)."""
    sigma, power, blocks, words = options.sigma, options.sirf_power, options.sirf_blocks, options.sirf_words
    k = 1 if options.failed_rings == "nearest" else int(options.fill_neighbours)
    if blocks != "none" and words == "signed":
        return sirf_block_descriptors(
            sums,
            distances,
            valid,
            sigma,
            n_dims=n_dims,
            power=power,
            blocks=blocks,
            fill_failed=options.failed_rings != "drop",
            n_neighbours=k,
            word_weights=options.sirf_word_weights,
            weight_power=options.sirf_weight_power,
        )
    if options.failed_rings != "drop":
        sums = [fill_failed_points(S, D, ok, k) for S, D, ok in zip(sums, distances, valid)]
        valid = [np.ones(S.shape[0], bool) for S in sums]
    if words == "mass":
        sums = [S[:, : S.shape[1] // 2] + S[:, S.shape[1] // 2 :] for S in sums]
    if blocks != "none":  # mass words, one block per dimension
        thetas = [np.where(np.asarray(ok, bool)[:, None], S, 0.0) for S, ok in zip(sums, valid)]
        return np.array([block_ss_bof(T, D, n_dims, sigma, power) for T, D in zip(thetas, distances)])
    vectors, _ = sirf_mass_descriptors(
        sums, distances, valid, sigma, n_dims=2 * n_dims if words == "signed" else n_dims, power=power
    )
    return vectors
