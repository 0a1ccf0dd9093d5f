"""Dask batch runs: caching, resume, failures, on tiny synthetic meshes."""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np
import pytest

from conftest import icosphere
from sirf_viewer.engine.api import describe
from sirf_viewer.engine.retrieval import batch
from sirf_viewer.engine.retrieval.batch import (
    BatchError,
    BatchParams,
    find_meshes,
    load_cache_entry,
    make_params,
    process_mesh,
    read_manifest,
    run_batch,
)
from sirf_viewer.engine.geometry.mesh import load_mesh


def summary_compute(mesh, params):
    """A cheap per-mesh function: fails on purpose for meshes with 'bad' in their source."""
    if "explode" in mesh.source:
        raise RuntimeError("synthetic failure")
    return {
        "centroid": mesh.vertices.mean(axis=0),
        "n_vertices": np.array(mesh.n_vertices),
        "n_points": np.array(params.n_points),
    }


def never_compute(mesh, params):
    raise AssertionError("compute must not run for a cached mesh")


def write_off(path: Path, V, F) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = ["OFF", f"{len(V)} {len(F)} 0"] + [" ".join(map(repr, v)) for v in V.tolist()]
    lines += ["3 " + " ".join(map(str, f)) for f in F.tolist()]
    path.write_text("\n".join(lines) + "\n")


@pytest.fixture()
def dataset(tmp_path):
    root = tmp_path / "data"
    V, F = icosphere(1)
    write_off(root / "ball0.off", V, F)
    write_off(root / "ball1.off", V * 2.0, F)
    write_off(root / "sub" / "egg0.off", V * [1.0, 1.0, 1.5], F)
    write_off(root / "sub" / "explode0.off", V * [1.0, 2.0, 1.0], F)
    (root / "broken1.off").write_text("OFF\n3 1 0\n0 0 0\n1 0\n")  # truncated
    (root / "notes.txt").write_text("not a mesh")
    (root / ".hidden.off").write_text("ignored")
    return root


def test_find_meshes_is_recursive_sorted_and_filtered(dataset):
    names = [p.relative_to(dataset).as_posix() for p in find_meshes(dataset)]
    assert names == ["ball0.off", "ball1.off", "broken1.off", "sub/egg0.off", "sub/explode0.off"]
    with pytest.raises(BatchError):
        find_meshes(dataset / "missing")


def test_params_key_follows_content(tmp_path):
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    a.write_bytes(b"one")
    b.write_bytes(b"one")
    assert make_params(100, dictionary=a).key() == make_params(100, dictionary=b).key()
    b.write_bytes(b"two")
    assert make_params(100, dictionary=a).key() != make_params(100, dictionary=b).key()
    assert make_params(100).key() != make_params(101).key()
    assert make_params(100).key() != make_params(100, seed=1).key()
    with pytest.raises(BatchError, match="dictionary"):
        make_params(100, dictionary=tmp_path / "none.npz")


def test_process_mesh_skips_a_cached_mesh_and_ignores_temp_files(dataset, tmp_path):
    cache = tmp_path / "cache"
    cache.mkdir()
    params = BatchParams(n_points=7)
    path = dataset / "ball0.off"
    name = batch.cache_name(load_mesh(path).content_hash, params)
    # a half-written temporary file of a killed run does not count as cached
    (cache / f".tmp-{name[:-4]}-deadbeef.npz").write_bytes(b"PK\x03\x04 half")
    first = process_mesh(str(path), "ball0.off", str(cache), params, summary_compute)
    assert first.status == "done" and first.cache == name
    assert load_cache_entry(cache / name)["n_points"] == 7
    again = process_mesh(str(path), "ball0.off", str(cache), params, never_compute)
    assert again.status == "cached" and again.error == ""
    assert not any(p.name.startswith(".tmp-") and "deadbeef" not in p.name for p in cache.iterdir())


@pytest.mark.slow
def test_run_resumes_and_records_failures(dataset, tmp_path):
    cache = tmp_path / "cache"
    params = BatchParams(n_points=5)
    seen = []
    summary = run_batch(
        dataset,
        cache,
        params,
        summary_compute,
        n_workers=2,
        memory_limit="1GB",
        on_result=lambda r, total: seen.append((r.file, total)),
    )
    status = {r.file: r.status for r in summary.results}
    assert status == {
        "ball0.off": "done",
        "ball1.off": "done",
        "broken1.off": "failed",
        "sub/egg0.off": "done",
        "sub/explode0.off": "failed",
    }
    assert sorted(f for f, _ in seen) == sorted(status) and {t for _, t in seen} == {5}
    errors = {r.file: r.error for r in summary.failed}
    assert "broken1.off" in errors["broken1.off"] and "MeshError" in errors["broken1.off"]
    assert "synthetic failure" in errors["sub/explode0.off"]
    with open(cache / "failures.csv", newline="") as handle:
        failures = list(csv.reader(handle))
    assert failures[0] == ["file", "error", "detail"] and len(failures) == 3
    manifest = read_manifest(cache)
    assert [s["file"] for s in manifest["shapes"]] == list(status)
    done = {r.file: r for r in summary.results if r.status == "done"}
    entry = load_cache_entry(cache / done["sub/egg0.off"].cache)
    assert str(entry["source_file"]) == "sub/egg0.off"
    assert np.allclose(entry["centroid"], load_mesh(dataset / "sub" / "egg0.off").vertices.mean(axis=0))
    assert all(r.peak_rss_mb > 0 and r.seconds > 0 for r in done.values())

    # resume: one cache file removed, a stale temp file present -> only that mesh is computed
    os.remove(cache / done["ball1.off"].cache)
    (cache / ".tmp-stale-0000.npz").write_bytes(b"half")
    summary = run_batch(dataset, cache, params, summary_compute, n_workers=1, memory_limit="1GB")
    status = {r.file: r.status for r in summary.results}
    assert status["ball1.off"] == "done"
    assert status["ball0.off"] == status["sub/egg0.off"] == "cached"
    assert load_cache_entry(cache / done["ball1.off"].cache)["n_vertices"] == 42


def test_run_refuses_an_empty_folder(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(BatchError, match="no mesh files"):
        run_batch(tmp_path / "empty", tmp_path / "cache", BatchParams(), summary_compute)


def test_cli_batch_exit_status_and_outputs(dataset, tmp_path, monkeypatch, capsys):
    from sirf_viewer.cli import main

    monkeypatch.setattr(describe, "describe_for_retrieval", summary_compute)
    cache = tmp_path / "cli-cache"
    code = main(
        [
            "batch",
            str(dataset),
            "-o",
            str(cache),
            "--points",
            "9",
            "--workers",
            "1",
            "--memory-limit",
            "1GB",
            "--no-dictionary",
        ]
    )
    out = capsys.readouterr()
    assert code == 1  # two meshes failed
    assert "failed: 2" in out.out and "broken1.off" in out.err
    manifest = json.loads((cache / "manifest.json").read_text())
    assert manifest["params"]["n_points"] == 9
    assert sum(s["status"] == "done" for s in manifest["shapes"]) == 3


def test_run_on_an_existing_scheduler(dataset, tmp_path):
    from distributed import LocalCluster

    with LocalCluster(
        n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None, memory_limit="1GB"
    ) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        files = [dataset / "ball0.off", dataset / "sub" / "egg0.off"]
        summary = run_batch(
            dataset,
            tmp_path / "cache",
            BatchParams(n_points=3),
            summary_compute,
            scheduler=cluster.scheduler_address,
            files=files,
        )
        assert [r.status for r in summary.results] == ["done", "done"]
        assert len(cluster.workers) == 1  # the cluster is the caller's: left running


def test_describe_for_retrieval_on_a_small_sphere(tmp_path, monkeypatch):
    from sirf_viewer.engine.coding import sisc
    from sirf_viewer.engine.api.shape import ShapeAnalysis
    from sirf_viewer.engine.coding.dictionary_file import save_dictionary
    from sirf_viewer.engine.geometry.mesh import mesh_from_arrays

    mesh = mesh_from_arrays(*icosphere(3))
    out = describe.describe_for_retrieval(mesh, BatchParams(n_points=12))
    n = 12
    assert out["points"].shape == (n,) and len(set(out["points"].tolist())) == n
    assert out["vertex_descriptors"].shape == (mesh.n_vertices, 8)
    assert np.allclose(out["sihks"], out["vertex_descriptors"][out["points"], 1:7], rtol=1e-5, atol=1e-6)
    D = out["point_distances"].astype(float)
    assert np.allclose(D, D.T) and np.allclose(np.diag(D), 0, atol=1e-2)
    # FPS points spread; distances / diameter (edge-graph paths are up to ~5% longer than geodesics)
    assert 0.05 < D[D > 0].min() and D.max() <= 1.06
    steps = json.loads(str(out["step_cpu_json"]))
    assert {"FPS + diameter", "point distances"} <= set(steps) and min(steps.values()) >= 0
    assert "code_words" not in out
    # with a (tiny) dictionary: pooled codes per point
    shape = ShapeAnalysis(mesh)
    train = shape.ring_descriptors(shape.feature_points(10, seed=1))
    dictionary = sisc.learn_dictionary(train, n_bases=3, q=8, lam=0.1, n_iter=2, seed=0)
    save_dictionary(tmp_path / "d.npz", dictionary)
    params = batch.make_params(n_points=n, dictionary=tmp_path / "d.npz", code_iterations=10)
    out = describe.describe_for_retrieval(mesh, params)
    assert out["code_words"].shape == (n, 8 * 3)
    assert np.allclose(out["code_words"][out["ring_ok"]].sum(axis=1), 1.0, atol=1e-5)
    assert out["sirf"].shape[0] == n and out["sirf"].dtype == np.float16
    signed = out["signed_code_sums"].astype(float)[out["ring_ok"]]
    assert signed.shape == (out["ring_ok"].sum(), 2 * 8 * 3) and (signed >= 0).all()
    sums = signed[:, :24] + signed[:, 24:]
    assert np.allclose(sums / sums.sum(axis=1, keepdims=True), out["code_words"][out["ring_ok"]], atol=1e-5)
    assert "sparse coding" in json.loads(str(out["step_cpu_json"]))
    # coding in chunks gives the codes of one pass over all points (codes are per point)
    monkeypatch.setattr(describe, "CODE_CHUNK", 5)
    chunked = describe.describe_for_retrieval(mesh, params)
    assert np.allclose(chunked["code_words"], out["code_words"], atol=1e-6)
    assert np.allclose(chunked["sirf"].astype(float), out["sirf"].astype(float), atol=1e-3)


def test_a_cache_without_manifest_is_scanned(dataset, tmp_path):
    cache = tmp_path / "cache"
    cache.mkdir()
    params = BatchParams(n_points=4)
    for name in ("ball1.off", "ball0.off"):
        assert process_mesh(str(dataset / name), name, str(cache), params, summary_compute).status == "done"
    (cache / ".tmp-x-123.npz").write_bytes(b"half")
    (cache / "junk.npz").write_bytes(b"not a zip")
    manifest = read_manifest(cache)
    assert [s["file"] for s in manifest["shapes"]] == ["ball0.off", "ball1.off"]
    assert manifest["params"]["n_points"] == 4 and manifest["complete"] is False
    (tmp_path / "empty").mkdir()
    with pytest.raises(BatchError, match="no manifest"):
        read_manifest(tmp_path / "empty")
