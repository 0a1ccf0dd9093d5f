"""The viewer's result cache stores npz/JSON only: round trips, and planted pickles never load."""

from __future__ import annotations

import os
import pickle

import numpy as np
import pytest

from sirf_viewer.engine.matching.pipeline import MatchResult
from sirf_viewer.engine.coding.sisc import Dictionary
from sirf_viewer.gui.cache import ResultCache, cache_key


class _Payload:
    """Unpickling this writes a marker file (what an attacker's payload would do)."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_values_round_trip_through_disk(tmp_path):
    values = np.arange(12, dtype=np.float32).reshape(4, 3)
    result = MatchResult(
        np.arange(5), np.arange(5)[::-1].copy(), "sirf", "refined", {"total": 1.5}, confidence=np.linspace(0, 1, 5)
    )
    dictionary = Dictionary(
        np.ones((8, 3, 4, 5)), 0.1, 80, np.zeros(8), np.ones(8), 1.0, params={"n_bases": 5, "seed": 0, "lam": 0.1}
    )
    first = ResultCache(str(tmp_path))
    for name, value in (("values", values), ("match", result), ("dictionary", dictionary), ("errors", None)):
        first.put(cache_key(name), value)
    assert sorted(p.suffix for p in tmp_path.iterdir()) == [".npz"] * 4
    fresh = ResultCache(str(tmp_path))
    np.testing.assert_array_equal(fresh.get(cache_key("values")), values)
    got = fresh.get(cache_key("match"))
    assert isinstance(got, MatchResult) and got.method == "refined" and got.timings == {"total": 1.5}
    np.testing.assert_array_equal(got.target_vertices, result.target_vertices)
    np.testing.assert_array_equal(got.confidence, result.confidence)
    assert got.sparse_source is None
    learned = fresh.get(cache_key("dictionary"))
    assert isinstance(learned, Dictionary) and learned.params == dictionary.params
    np.testing.assert_array_equal(learned.atoms, dictionary.atoms)


def test_a_planted_pickle_is_never_loaded(tmp_path):
    marker = tmp_path / "payload-ran"
    key = cache_key("values", "some mesh")
    payload = pickle.dumps(_Payload(str(marker)))
    (tmp_path / f"{key}.pkl").write_bytes(payload)  # the old entry format
    (tmp_path / f"{key}.npz").write_bytes(payload)  # a pickle under the new name
    cache = ResultCache(str(tmp_path))
    assert cache.get(key) is None and key not in cache
    other = cache_key("match", "some pair")  # an npz holding a pickled object array
    np.savez(
        tmp_path / f"{other}.npz",
        __json__=np.array('{"array": "a0"}'),
        a0=np.array([_Payload(str(marker))], dtype=object),
    )
    assert cache.get(other) is None
    assert not marker.exists()


def test_foreign_classes_and_unstorable_values_stay_off_disk(tmp_path):
    cache = ResultCache(str(tmp_path))
    key = cache_key("x")
    cache.put(key, _Payload(str(tmp_path / "m")))  # not an engine dataclass
    assert cache.get(key) is not None  # kept in memory ...
    assert not any(p.suffix == ".npz" for p in tmp_path.iterdir())  # ... but never written
    forged = cache_key("forged")
    np.savez(
        tmp_path / f"{forged}.npz", __json__=np.array('{"dataclass": "subprocess:Popen", "fields": {"args": "true"}}')
    )
    assert ResultCache(str(tmp_path)).get(forged) is None
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]


@pytest.mark.parametrize("content", [b"", b"PK\x03\x04 truncated", os.urandom(256)])
def test_broken_entries_are_misses(tmp_path, content):
    key = cache_key("broken")
    (tmp_path / f"{key}.npz").write_bytes(content)
    assert ResultCache(str(tmp_path)).get(key) is None
