"""The per-shape disk cache of matching (``sirf match --cache DIR``, engine.api.shape_cache)."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import icosphere

pytestmark = pytest.mark.filterwarnings("ignore::sirf_viewer.engine.geometry.mesh.MeshWarning")


def _bumpy(V: np.ndarray, centre, scale: float) -> np.ndarray:
    V = V * np.array([1.4, 1.0, 0.7])
    return V * (1.0 + scale * np.exp(-6 * np.sum((V - np.asarray(centre)) ** 2, axis=1)))[:, None]


@pytest.fixture(scope="module")
def shapes():
    from sirf_viewer.cli.match import resolve_dictionary
    from sirf_viewer.engine.geometry.mesh import mesh_from_arrays

    V, F = icosphere(3)
    source = mesh_from_arrays(_bumpy(V, [1.0, 0.5, 0.2], 0.3), F, source="bumpy_a")
    target = mesh_from_arrays(_bumpy(V, [1.0, 0.5, 0.2], 0.35), F, source="bumpy_b")
    return source, target, resolve_dictionary(None, "sirf")


def _match(shapes, cache, method="refined"):
    from sirf_viewer.engine.api.shape import ShapeAnalysis
    from sirf_viewer.engine.api.shape_cache import match_shapes_cached
    from sirf_viewer.engine.matching.pipeline import MatchOptions

    source, target, dictionary = shapes
    return match_shapes_cached(
        ShapeAnalysis(source),
        ShapeAnalysis(target),
        cache,
        MatchOptions(method=method, n_samples=40),
        dictionary=dictionary,
    )


def test_second_match_hits_the_cache_and_gives_the_same_map(shapes, tmp_path, monkeypatch):
    from sirf_viewer.engine.api import shape as shape_module
    from sirf_viewer.engine.api.shape_cache import DiskShapeCache

    first_cache = DiskShapeCache(tmp_path / "cache")
    first = _match(shapes, first_cache)
    assert sorted(first_cache.last_status.values()) == ["miss", "miss"]
    entries = sorted(p.name for p in (tmp_path / "cache").glob("*.npz"))
    assert len(entries) == 2 and all("-match-" in name for name in entries)
    with np.load(tmp_path / "cache" / entries[0], allow_pickle=False) as data:
        assert {"evecs", "descriptors", "handedness", "points", "features", "distances"} <= set(data.files)

    def no_rings(*args, **kwargs):
        raise AssertionError("a cached shape must not compute rings again")

    monkeypatch.setattr(shape_module.ShapeAnalysis, "rings", no_rings)
    second_cache = DiskShapeCache(tmp_path / "cache")
    second = _match(shapes, second_cache)
    assert sorted(second_cache.last_status.values()) == ["hit", "hit"]
    np.testing.assert_array_equal(second.source_vertices, first.source_vertices)
    np.testing.assert_array_equal(second.target_vertices, first.target_vertices)
    np.testing.assert_array_equal(second.sparse_target, first.sparse_target)


def test_a_corrupted_entry_is_recomputed(shapes, tmp_path):
    from sirf_viewer.engine.api.shape_cache import DiskShapeCache

    reference = _match(shapes, None, method="spectral")
    cache = DiskShapeCache(tmp_path / "cache")
    _match(shapes, cache, method="spectral")
    entries = sorted((tmp_path / "cache").glob("*.npz"))
    data = entries[0].read_bytes()
    entries[0].write_bytes(data[: len(data) // 2])  # truncated
    entries[1].write_bytes(b"not a zip file at all")  # garbage
    cache = DiskShapeCache(tmp_path / "cache")
    again = _match(shapes, cache, method="spectral")
    assert sorted(cache.last_status.values()) == ["corrupt", "corrupt"]
    np.testing.assert_array_equal(again.target_vertices, reference.target_vertices)
    cache = DiskShapeCache(tmp_path / "cache")  # rewritten whole
    _match(shapes, cache, method="spectral")
    assert sorted(cache.last_status.values()) == ["hit", "hit"]
    assert not list((tmp_path / "cache").glob(".tmp-*"))


def test_other_settings_do_not_share_an_entry(shapes, tmp_path):
    from sirf_viewer.engine.api.shape import ShapeAnalysis
    from sirf_viewer.engine.api.shape_cache import DiskShapeCache, settings_for
    from sirf_viewer.engine.matching.pipeline import MatchOptions

    source = ShapeAnalysis(shapes[0])
    cache = DiskShapeCache(tmp_path)
    base = cache.path(source, settings_for(source, 40, shapes[2]))
    assert cache.path(source, settings_for(source, 41, shapes[2])) != base
    assert cache.path(source, settings_for(source, 40, shapes[2], MatchOptions(seed=1))) != base
    assert cache.path(source, settings_for(source, 40, None)) != base
    assert cache.path(source, settings_for(source, 40, shapes[2], MatchOptions(handedness_weight=0.0))) != base
    assert cache.path(ShapeAnalysis(shapes[1]), settings_for(source, 40, shapes[2])) != base


def test_a_stored_copy_that_does_not_fit_is_made_again(tmp_path):
    from pathlib import Path

    from sirf_viewer.engine.api.shape import ShapeAnalysis
    from sirf_viewer.engine.api.shape_cache import DiskShapeCache

    demo = ShapeAnalysis.from_file(Path(__file__).resolve().parents[1] / "sirf_viewer" / "assets" / "demo_a.off")
    cache = DiskShapeCache(tmp_path / "cache")
    assert not cache.load_proxy(demo, 2500) and cache.save_proxy(demo, 2500) is None  # nothing made yet
    demo.proxy(2500)
    path = cache.save_proxy(demo, 2500)
    with np.load(path, allow_pickle=False) as data:
        arrays = {name: data[name] for name in data.files}
    arrays["full_ids"] = arrays["full_ids"][::-1].copy()  # another vertex under each copy vertex
    np.savez(path, **arrays)
    fresh = ShapeAnalysis(demo.mesh)
    assert not cache.load_proxy(fresh, 2500) and cache.last_status[path.name] == "corrupt"
    path.write_bytes(b"not an npz")
    assert not cache.load_proxy(fresh, 2500) and cache.last_status[path.name] == "corrupt"
    assert cache.save_proxy(demo, 2500) == path and cache.load_proxy(fresh, 2500)
    np.testing.assert_array_equal(fresh.proxy(2500)[1].full_ids, demo.proxy(2500)[1].full_ids)


def test_cli_cache_must_be_a_folder(tmp_path, capsys):
    from sirf_viewer.cli import main

    V, F = icosphere(1)
    path = tmp_path / "a.off"
    with open(path, "w") as handle:
        handle.write(f"OFF\n{len(V)} {len(F)} 0\n")
        np.savetxt(handle, V)
        np.savetxt(handle, np.column_stack([np.full(len(F), 3), F]), fmt="%d")
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert (
        main(["match", str(path), str(path), "-o", str(tmp_path / "m.txt"), "--samples", "5", "--cache", str(blocker)])
        == 2
    )
    assert "--cache must be a folder" in capsys.readouterr().err
    assert not (tmp_path / "m.txt").exists()


@pytest.mark.slow
def test_big_shapes_cache_the_work_of_their_decimated_copy(tmp_path, monkeypatch):
    from pathlib import Path

    from sirf_viewer.cli.match import resolve_dictionary
    from sirf_viewer.engine.api import shape as shape_module
    from sirf_viewer.engine.api.shape import ShapeAnalysis
    from sirf_viewer.engine.api.shape_cache import DiskShapeCache, match_shapes_cached
    from sirf_viewer.engine.matching.pipeline import MatchOptions

    assets = Path(__file__).resolve().parents[1] / "sirf_viewer" / "assets"
    options = MatchOptions(method="refined", n_samples=200, max_vertices=3000, proxy_vertices=2500)
    dictionary = resolve_dictionary(None, "sirf")

    def run() -> tuple:
        cache = DiskShapeCache(tmp_path / "cache")
        pair = [ShapeAnalysis.from_file(assets / name) for name in ("demo_a.off", "demo_b.off")]
        result = match_shapes_cached(*pair, cache, options, dictionary=dictionary)
        return cache, pair, result

    first_cache, pair, first = run()
    assert sorted(first_cache.last_status.values()) == ["miss"] * 4 and first.matched_on is not None
    coarse_hashes = {analysis.proxy(2500)[0].mesh.content_hash for analysis in pair}
    assert {p.name.split("-match-")[0] for p in (tmp_path / "cache").glob("*-match-*.npz")} == coarse_hashes
    stored_copies = sorted(p.name for p in (tmp_path / "cache").glob("*-proxy-2500-*.npz"))
    assert [name.split("-proxy-")[0] for name in stored_copies] == sorted(a.mesh.content_hash for a in pair)

    def no_rings(*args, **kwargs):
        raise AssertionError("a cached copy must not compute rings again")

    def no_decimation(*args, **kwargs):
        raise AssertionError("a cached copy must not be decimated again")

    monkeypatch.setattr(shape_module.ShapeAnalysis, "rings", no_rings)
    monkeypatch.setattr(shape_module, "decimated_proxy", no_decimation)
    second_cache, pair, second = run()
    assert sorted(second_cache.last_status.values()) == ["hit"] * 4
    assert {analysis.proxy(2500)[0].mesh.content_hash for analysis in pair} == coarse_hashes
    np.testing.assert_array_equal(second.target_vertices, first.target_vertices)
    np.testing.assert_array_equal(second.sparse_target, first.sparse_target)
