"""Batch caches that cannot be fooled: corrupt entries, hostile manifests, stale temp files, locks,
workers that die, and a LocalCluster that refuses clients without its credentials."""

from __future__ import annotations

import csv
import json
import os
import pickle
import threading
import time

import numpy as np
import pytest

from sirf_viewer.engine.retrieval import batch
from sirf_viewer.engine.retrieval.batch import BatchError, BatchParams, process_mesh, run_batch
from sirf_viewer.engine.geometry.mesh import load_mesh
from test_batch import dataset, summary_compute  # noqa: F401  (the fixture)


def killing_compute(mesh, params):
    """Kills its own worker process for 'explode' meshes (as the kernel's OOM killer would)."""
    if "explode" in mesh.source:
        os.kill(os.getpid(), 9)
    return summary_compute(mesh, params)


def never_compute(mesh, params):
    raise AssertionError("compute must not run here")


def corrupt(path, how: str) -> None:
    data = path.read_bytes()
    if how == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif how == "random":
        path.write_bytes(os.urandom(len(data)))
    elif how == "empty":
        path.write_bytes(b"")
    elif how == "pickled":
        path.write_bytes(pickle.dumps({"centroid": np.zeros(3)}))
    elif how == "object-array":
        np.savez(path, source_file=np.array("x"), params_json=np.array("{}"), x=np.array([{}], dtype=object))
    elif how == "single-array":  # a plain .npy under the entry's name
        with open(path, "wb") as handle:
            np.save(handle, np.zeros(3))
    elif how == "one-byte":  # inside the members: CRC or header
        k = len(data) // 2
        path.write_bytes(data[:k] + bytes([data[k] ^ 1]) + data[k + 1 :])


@pytest.mark.parametrize("how", ["truncated", "random", "empty", "pickled", "object-array", "single-array", "one-byte"])
def test_a_corrupt_entry_is_recomputed(dataset, tmp_path, how):  # noqa: F811
    cache = tmp_path / "cache"
    cache.mkdir()
    params = BatchParams(n_points=6)
    mesh_path = dataset / "ball0.off"
    first = process_mesh(str(mesh_path), "ball0.off", str(cache), params, summary_compute)
    assert first.status == "done" and first.size == (cache / first.cache).stat().st_size
    good = (cache / first.cache).read_bytes()
    corrupt(cache / first.cache, how)
    again = process_mesh(str(mesh_path), "ball0.off", str(cache), params, summary_compute)
    assert again.status == "done", again
    assert (cache / first.cache).read_bytes() == good  # the same (deterministic) entry again
    assert process_mesh(str(mesh_path), "ball0.off", str(cache), params, never_compute).status == "cached"


def run_cli(args, capfd):
    from sirf_viewer.cli import main

    code = main([str(a) for a in args])
    captured = capfd.readouterr()
    return code, captured.err.strip().splitlines()


def test_batch_recomputes_and_retrieve_names_a_corrupt_entry(dataset, tmp_path, capfd):  # noqa: F811
    cache = tmp_path / "cache"
    params = BatchParams(n_points=5)
    files = [dataset / "ball0.off", dataset / "ball1.off", dataset / "sub" / "egg0.off"]
    summary = run_batch(dataset, cache, params, summary_compute, n_workers=1, memory_limit="1GB", files=files)
    manifest = json.loads((cache / "manifest.json").read_text())
    entry = {s["file"]: s for s in manifest["shapes"]}["ball1.off"]
    assert entry["size"] > 0 and len(entry["sha256"]) == 64
    corrupt(cache / entry["cache"], "one-byte")  # same size, other bytes
    code, lines = run_cli(["retrieve", cache, "-o", tmp_path / "report"], capfd)
    assert code == 2 and len(lines) == 1 and entry["cache"] in lines[0] and "corrupt" in lines[0], lines
    assert not (tmp_path / "report").exists()
    corrupt(cache / entry["cache"], "truncated")
    summary = run_batch(dataset, cache, params, summary_compute, n_workers=1, memory_limit="1GB", files=files)
    assert {r.file: r.status for r in summary.results} == {
        "ball0.off": "cached",
        "ball1.off": "done",
        "sub/egg0.off": "cached",
    }
    batch.verify_entry(cache / entry["cache"], entry["size"], entry["sha256"])  # the same entry again


@pytest.mark.parametrize(
    "manifest, message",
    [
        ([{"file": "a.off"}], "a JSON list"),
        ({"shapes": "ball0.off"}, "'shapes' is a str"),
        ({"shapes": [{"file": "a.off", "status": "done", "cache": "../../etc/passwd"}]}, "refused"),
        ({"shapes": [{"file": "a.off", "status": "done", "cache": "/etc/passwd"}]}, "refused"),
        ({"shapes": [{"file": "a.off", "status": "done", "cache": "sub/x.npz"}]}, "refused"),
        ({"shapes": [{"file": "a.off", "status": "done", "cache": 7}]}, "not an object with string"),
    ],
)
def test_retrieve_refuses_a_hostile_manifest_in_one_line(tmp_path, capfd, manifest, message):
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / "manifest.json").write_text(json.dumps(manifest))
    code, lines = run_cli(["retrieve", cache, "-o", tmp_path / "report"], capfd)
    assert code == 2 and len(lines) == 1 and message in lines[0], lines
    assert "manifest.json" in lines[0]


def test_stale_temp_files_of_a_killed_writer_are_cleaned(dataset, tmp_path):  # noqa: F811
    cache = tmp_path / "cache"
    cache.mkdir()
    params = BatchParams(n_points=5)
    name = batch.cache_name(load_mesh(dataset / "ball0.off").content_hash, params)
    entry_tmp = cache / f".tmp-{name[:-4]}-0badf00d.npz"
    entry_tmp.write_bytes(b"PK\x03\x04 half")
    old_manifest_tmp, new_manifest_tmp = cache / ".tmp-1234abcd.json", cache / ".tmp-5678abcd.json"
    old_manifest_tmp.write_text("{")
    new_manifest_tmp.write_text("{")
    os.utime(old_manifest_tmp, (time.time() - 2 * batch.STALE_TEMP_SECONDS,) * 2)
    with batch.entry_lock(cache, name) as mine:  # a live writer keeps its file
        assert mine
        assert batch.clean_stale_temp_files(cache) == [old_manifest_tmp.name]
    assert batch.clean_stale_temp_files(cache) == [entry_tmp.name]
    assert new_manifest_tmp.exists()  # maybe another run's, just written


def test_a_locked_entry_is_left_to_its_writer(dataset, tmp_path):  # noqa: F811
    """Two runs on one cache: the entry another run computes is not computed twice."""
    cache = tmp_path / "cache"
    cache.mkdir()
    params = BatchParams(n_points=5)
    path = dataset / "ball0.off"
    name = batch.cache_name(load_mesh(path).content_hash, params)
    with batch.entry_lock(cache, name):
        assert process_mesh(str(path), "ball0.off", str(cache), params, never_compute, wait=False).status == "busy"
    assert process_mesh(str(path), "ball0.off", str(cache), params, summary_compute, wait=False).status == "done"

    # run_batch puts a busy mesh back and waits for it after the others
    other = batch.cache_name(load_mesh(dataset / "ball1.off").content_hash, params)
    taken, release = threading.Event(), threading.Event()

    def writer():  # the other run: holds the entry's lock while it computes and writes it
        with batch.entry_lock(cache, other):
            taken.set()
            release.wait(60)
            arrays = summary_compute(load_mesh(dataset / "ball1.off"), params)
            batch.write_npz_atomic(
                cache / other, dict(arrays, source_file=np.array("ball1.off"), params_json=np.array("{}"))
            )

    thread = threading.Thread(target=writer)
    thread.start()
    taken.wait(10)
    timer = threading.Timer(3.0, release.set)
    timer.start()
    try:
        summary = run_batch(
            dataset,
            cache,
            params,
            summary_compute,
            n_workers=1,
            memory_limit="1GB",
            files=[path, dataset / "ball1.off", dataset / "sub" / "egg0.off"],
        )
    finally:
        release.set()
        thread.join()
    assert {r.file: r.status for r in summary.results} == {
        "ball0.off": "cached",
        "ball1.off": "cached",
        "sub/egg0.off": "done",
    }


def test_a_mesh_that_kills_its_worker_fails_and_the_batch_goes_on(dataset, tmp_path, capfd):  # noqa: F811
    cache = tmp_path / "cache"
    files = [dataset / "ball0.off", dataset / "sub" / "explode0.off", dataset / "sub" / "egg0.off"]
    summary = run_batch(
        dataset, cache, BatchParams(n_points=5), killing_compute, n_workers=1, memory_limit="1GB", files=files
    )
    status = {r.file: r.status for r in summary.results}
    assert status.pop("sub/explode0.off") == "failed"
    # a finished mesh whose result died with a worker is run again and found cached
    assert set(status.values()) <= {"done", "cached"}, status
    with open(cache / "failures.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert [r["file"] for r in rows] == ["sub/explode0.off"]
    assert "KilledWorker" in rows[0]["error"] and "\n" not in rows[0]["error"]
    assert "Traceback" not in capfd.readouterr().err


def test_failure_tracebacks_go_to_the_failures_file(dataset, tmp_path, capfd, monkeypatch):  # noqa: F811
    from sirf_viewer.cli import main
    from sirf_viewer.engine.api import describe

    cache = tmp_path / "cache"
    monkeypatch.setattr(describe, "describe_for_retrieval", summary_compute)
    code = main(
        [
            "batch",
            str(dataset),
            "-o",
            str(cache),
            "--workers",
            "1",
            "--memory-limit",
            "1GB",
            "--no-dictionary",
            "--no-progress",
        ]
    )
    err = capfd.readouterr().err
    assert code == 1 and "Traceback" not in err
    assert sorted(line.split(":")[1].strip() for line in err.splitlines() if line.startswith("failed:")) == [
        "broken1.off",
        "sub/explode0.off",
    ]
    with open(cache / "failures.csv", newline="") as handle:
        rows = {r["file"]: r for r in csv.DictReader(handle)}
    assert (
        "Traceback" in rows["sub/explode0.off"]["detail"] and "synthetic failure" in rows["sub/explode0.off"]["detail"]
    )


@pytest.mark.parametrize("limit", ["1MB", "abc"])
def test_a_memory_limit_no_worker_can_run_under_is_refused(dataset, tmp_path, limit):  # noqa: F811
    with pytest.raises(BatchError, match="--memory-limit"):
        run_batch(dataset, tmp_path / "cache", BatchParams(n_points=5), summary_compute, memory_limit=limit)


def test_the_local_cluster_refuses_clients_without_its_credentials():
    import socket
    import ssl

    from distributed import Client
    from distributed.security import Security

    cluster = batch.local_cluster(1, "1GB")
    try:
        address = cluster.scheduler_address
        assert address.startswith("tls://127.0.0.1:")
        with Client(cluster) as client:  # the run's own client works
            assert client.submit(sum, [1, 2, 3]).result(timeout=60) == 6
        known = set(cluster.scheduler.clients)
        attempts = [
            dict(address=address.replace("tls://", "tcp://")),  # plain TCP
            dict(address=address),  # no TLS settings
            dict(address=address, security=Security.temporary()),
        ]  # another CA's certificates
        for attempt in attempts:
            with pytest.raises(Exception):  # noqa: B017 - whatever the client raises, it must not connect
                Client(timeout="5s", **attempt)
        assert set(cluster.scheduler.clients) == known  # no intruder ever registered
        host, port = address[len("tls://") :].rsplit(":", 1)
        context = ssl.create_default_context()
        context.check_hostname, context.verify_mode = False, ssl.CERT_NONE
        with socket.create_connection((host, int(port)), timeout=10) as raw:  # TLS, no client certificate
            with pytest.raises(OSError):
                with context.wrap_socket(raw) as tls:
                    tls.sendall(b"x" * 64)
                    assert tls.recv(1) != b""  # the server hangs up
    finally:
        cluster.close()
