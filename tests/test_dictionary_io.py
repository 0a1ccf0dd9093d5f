"""Dictionary files: round trip, and refusal of corrupt, truncated or incompatible files."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

import sirf_viewer
from sirf_viewer.engine.coding import sisc
from sirf_viewer.engine.coding.dictionary_file import (
    FORMAT_VERSION,
    DictionaryError,
    check_compatible,
    load_dictionary,
    load_metadata,
    save_dictionary,
)


@pytest.fixture(scope="module")
def dictionary() -> sisc.Dictionary:
    rng = np.random.default_rng(0)
    x = rng.standard_normal((40, 2, 16, 3)) * np.array([1.0, 10.0, 0.1])
    return sisc.learn_dictionary(x, n_bases=5, q=4, lam=0.1, n_iter=2, seed=1)


@pytest.fixture()
def saved(tmp_path, dictionary):
    path = tmp_path / "dict.npz"
    save_dictionary(path, dictionary, {"meshes": [{"name": "a.off", "sha256": "ab" * 32}]})
    return path


def rewrite(path, change):
    """Rewrite the npz at ``path`` with ``change(arrays_dict)`` applied."""
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    change(arrays)
    with open(path, "wb") as handle:
        np.savez(handle, **arrays)


def edit_metadata(path, **updates):
    def change(arrays):
        meta = json.loads(str(arrays["metadata"][()]))
        meta.update(updates)
        arrays["metadata"] = np.array(json.dumps(meta))

    rewrite(path, change)


def test_round_trip_keeps_arrays_and_metadata(saved, dictionary):
    back = load_dictionary(saved)
    for name in ("atoms", "mean", "scale", "history"):
        np.testing.assert_array_equal(getattr(back, name), getattr(dictionary, name))
    assert (back.lam, back.rho, back.n_samples, back.q, back.n_rings) == (
        dictionary.lam,
        dictionary.rho,
        dictionary.n_samples,
        dictionary.q,
        dictionary.n_rings,
    )
    meta = load_metadata(saved)
    assert meta["format_version"] == FORMAT_VERSION
    assert meta["sirf_viewer_version"] == sirf_viewer.__version__
    assert meta["user"]["meshes"][0]["sha256"] == "ab" * 32
    assert meta["learning"]["seed"] == 1 and meta["learning"]["n_bases"] == 5
    assert not [p for p in saved.parent.iterdir() if p.name.startswith(".tmp")]  # temp file renamed


def test_truncated_file_is_refused(saved):
    data = saved.read_bytes()
    saved.write_bytes(data[: len(data) // 2])
    with pytest.raises(DictionaryError, match="dict.npz"):
        load_dictionary(saved)


def test_flipped_bytes_are_refused(saved):
    data = bytearray(saved.read_bytes())
    with zipfile.ZipFile(saved) as zf:
        info = zf.getinfo("atoms.npy")
    start = info.header_offset + 30 + len(info.filename) + 200  # inside the atoms payload
    for i in range(start, start + 16):
        data[i] ^= 0xFF
    saved.write_bytes(bytes(data))
    with pytest.raises(DictionaryError, match="dict.npz"):
        load_dictionary(saved)


@pytest.mark.parametrize(
    "updates, message",
    [
        ({"format_version": FORMAT_VERSION + 1}, "format version"),
        ({"format": "something-else"}, "not a SI-RF dictionary"),
        ({"n_bases": 6}, "shape"),
        ({"q": 3}, "shape"),
        ({"lam": "many"}, "non-numeric"),
    ],
)
def test_edited_metadata_is_refused(saved, updates, message):
    edit_metadata(saved, **updates)
    with pytest.raises(DictionaryError, match=message):
        load_dictionary(saved)


def test_missing_metadata_key_and_bad_json_are_refused(saved):
    def drop(arrays):
        meta = json.loads(str(arrays["metadata"][()]))
        del meta["n_samples"]
        arrays["metadata"] = np.array(json.dumps(meta))

    rewrite(saved, drop)
    with pytest.raises(DictionaryError, match="n_samples"):
        load_dictionary(saved)
    rewrite(saved, lambda a: a.__setitem__("metadata", np.array("{not json")))
    with pytest.raises(DictionaryError, match="JSON"):
        load_dictionary(saved)


def test_missing_array_and_nan_atoms_are_refused(saved):
    rewrite(saved, lambda a: a.pop("scale"))
    with pytest.raises(DictionaryError, match="missing array.*scale"):
        load_dictionary(saved)


def test_nan_or_oversized_atoms_are_refused(saved):
    def nan(arrays):
        arrays["atoms"] = arrays["atoms"].copy()
        arrays["atoms"][0, 0, 0, 0] = np.nan

    rewrite(saved, nan)
    with pytest.raises(DictionaryError, match="NaN"):
        load_dictionary(saved)

    def big(arrays):
        arrays["atoms"] = np.nan_to_num(arrays["atoms"]) * 3.0

    rewrite(saved, big)
    with pytest.raises(DictionaryError, match="norm > 1"):
        load_dictionary(saved)


def test_missing_file_and_not_a_zip(tmp_path):
    with pytest.raises(DictionaryError, match="no such file"):
        load_dictionary(tmp_path / "absent.npz")
    junk = tmp_path / "junk.npz"
    junk.write_text("hello")
    with pytest.raises(DictionaryError, match="junk.npz"):
        load_dictionary(junk)


def test_check_compatible(dictionary):
    check_compatible(dictionary, dictionary.n_rings, dictionary.n_samples)
    with pytest.raises(DictionaryError, match="n_rings=5"):
        check_compatible(dictionary, 5, dictionary.n_samples)
    with pytest.raises(DictionaryError, match="n_samples=80"):
        check_compatible(dictionary, dictionary.n_rings, 80)
    with pytest.raises(DictionaryError, match="n_dims"):
        check_compatible(dictionary, dictionary.n_rings, dictionary.n_samples, n_dims=8)
    assert issubclass(DictionaryError, ValueError)
