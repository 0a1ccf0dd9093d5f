"""Rings in worker processes: bit-identical to serial, progress, cancellation, errors, when serial."""

from __future__ import annotations

import threading
from types import SimpleNamespace

import numpy as np
import pytest

from conftest import icosphere
from sirf_viewer.engine.features import jobs as agd_jobs
from sirf_viewer.engine.geometry import jobs as mesh_jobs
from sirf_viewer.engine.parallel import pool
from sirf_viewer.engine.geometry.geodesic import GeodesicSolver, geodesic_diameter
from sirf_viewer.engine.geometry.mesh import load_mesh, mesh_from_arrays
from sirf_viewer.engine.geometry.patch import patch_index
from sirf_viewer.engine.progress import Cancelled
from sirf_viewer.engine.rings import RingParams, RingStatus, compute_rings, compute_rings_parallel
from sirf_viewer.engine.rings.iso_rings import rings_in_workers
from sirf_viewer.engine.geometry.sampling import farthest_point_sampling

FIELDS = ("centers", "radii", "positions", "faces", "barycentric", "status")
CENTERS = np.arange(0, 2562, 40)  # 65 centres of the icosphere


def assert_bitwise_equal(a, b) -> None:
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert x.tobytes() == y.tobytes(), f"{name} differs"


@pytest.fixture(scope="module")
def sphere():
    return mesh_from_arrays(*icosphere(4))  # 2562 vertices


@pytest.fixture(scope="module")
def serial_rings(sphere):
    return compute_rings(sphere, CENTERS, 0.6, processes=1)


@pytest.fixture(scope="module", autouse=True)
def stop_pool_afterwards():
    yield
    pool.shutdown_pool()


@pytest.fixture
def small_chunks(monkeypatch):
    monkeypatch.setattr(pool, "MIN_CHUNK", 4)  # chunking happens in this process


def test_parallel_equals_serial_bitwise(sphere, serial_rings, small_chunks):
    parallel = compute_rings_parallel(sphere, CENTERS, 0.6, processes=2)
    assert_bitwise_equal(serial_rings, parallel)
    assert pool.pool_size() >= 2
    again = compute_rings_parallel(sphere, CENTERS, 0.6, processes=2)  # workers' cached mesh
    assert_bitwise_equal(serial_rings, again)


def test_start_angle_and_params_reach_the_workers(sphere):
    params = RingParams(n_rings=3, n_samples=17)
    serial = compute_rings(sphere, CENTERS[:20], 0.5, params, start_angle=1.1, processes=1)
    parallel = compute_rings_parallel(sphere, CENTERS[:20], 0.5, params, start_angle=1.1, processes=2)
    assert parallel.positions.shape == (20, 3, 17, 3)
    assert_bitwise_equal(serial, parallel)


def test_two_threads_two_meshes_share_the_pool(sphere, serial_rings):
    """As the pair pipeline runs: two shapes' rings at once from two threads."""
    big = mesh_from_arrays(*icosphere(4, radius=2.0))
    expected_big = compute_rings(big, CENTERS, 1.2, processes=1)
    results = {}

    def run(name, mesh, radius):
        results[name] = compute_rings_parallel(mesh, CENTERS, radius, processes=2)

    threads = [
        threading.Thread(target=run, args=("unit", sphere, 0.6)),
        threading.Thread(target=run, args=("big", big, 1.2)),
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert_bitwise_equal(serial_rings, results["unit"])
    assert_bitwise_equal(expected_big, results["big"])


def test_progress_reaches_one_in_steps(sphere, small_chunks):
    calls = []
    compute_rings_parallel(sphere, CENTERS, 0.6, processes=2, progress=lambda stage, f: calls.append((stage, f)))
    fractions = [f for _, f in calls]
    assert {stage for stage, _ in calls} == {"rings"}
    assert fractions[0] == 0.0 and fractions[-1] == 1.0
    assert np.all(np.diff(fractions) >= 0)
    assert len(set(fractions)) >= 4  # chunks report as they finish


def test_cancel_propagates_and_pool_still_works(sphere, serial_rings, small_chunks):
    def cancel(stage, fraction):
        if fraction > 0:
            raise Cancelled()

    with pytest.raises(Cancelled):
        compute_rings_parallel(sphere, CENTERS, 0.6, processes=2, progress=cancel)
    assert_bitwise_equal(serial_rings, compute_rings_parallel(sphere, CENTERS, 0.6, processes=2))


def test_worker_error_reraises_with_a_message(sphere, serial_rings):
    index = patch_index(sphere)
    with pytest.raises(pool.PoolError, match=r"centres 0\.\.80 .*worker process: IndexError"):
        rings_in_workers(sphere, index, CENTERS[:3], np.zeros(0), 8, 0.0, None, 2)  # no radii
    assert_bitwise_equal(serial_rings, compute_rings_parallel(sphere, CENTERS, 0.6, processes=2))


def test_compute_rings_uses_processes_only_above_the_threshold(sphere, serial_rings, monkeypatch):
    pool.shutdown_pool()
    monkeypatch.delenv(pool.ENV_VAR, raising=False)
    monkeypatch.setattr(pool, "MIN_PARALLEL_CENTERS", 2)
    monkeypatch.setattr(pool, "MIN_CENTERS_TO_START", CENTERS.size + 1)
    assert_bitwise_equal(serial_rings, compute_rings(sphere, CENTERS, 0.6, processes=2))
    assert pool.pool_size() == 0  # too few centres to start a pool: serial
    monkeypatch.setattr(pool, "MIN_CENTERS_TO_START", CENTERS.size)
    assert_bitwise_equal(serial_rings, compute_rings(sphere, CENTERS, 0.6, processes=1))
    assert pool.pool_size() == 0  # processes=1: serial
    monkeypatch.setenv(pool.ENV_VAR, "1")
    assert_bitwise_equal(serial_rings, compute_rings(sphere, CENTERS, 0.6))
    assert pool.pool_size() == 0  # SIRF_RING_PROCESSES=1: serial
    monkeypatch.setenv(pool.ENV_VAR, "2")
    assert_bitwise_equal(serial_rings, compute_rings(sphere, CENTERS, 0.6))
    assert pool.pool_size() == 2  # enough centres: the pool starts
    assert pool.processes_for(CENTERS.size - 1) == 2  # it runs: fewer centres use it too
    monkeypatch.setattr(pool, "MIN_PARALLEL_CENTERS", 10)
    assert pool.processes_for(9) == 1
    assert pool.processes_for(1) == 1


def test_serial_in_daemonic_processes(monkeypatch):
    monkeypatch.setenv(pool.ENV_VAR, "2")
    monkeypatch.setattr(pool, "MIN_PARALLEL_CENTERS", 64)
    assert pool.processes_for(10**6) == 2
    assert pool.processes_for(1) == 1  # a click stays serial
    monkeypatch.setattr(pool.multiprocessing, "current_process", lambda: SimpleNamespace(daemon=True))
    assert not pool.may_start_processes()
    assert pool.processes_for(10**6) == 1


@pytest.mark.parametrize("value", ["two", "-1", "1.5"])
def test_bad_settings_name_the_setting(sphere, monkeypatch, value):
    monkeypatch.setenv(pool.ENV_VAR, value)
    with pytest.raises(ValueError, match=pool.ENV_VAR):
        pool.default_processes()
    with pytest.raises(ValueError, match="processes"):
        compute_rings(sphere, [0], 0.6, processes=0)


def test_tosca_parallel_equals_serial(tosca_dir):
    """A real shape, whose rings include several pieces and failures (NaN outputs)."""
    mesh = load_mesh(tosca_dir / "vtx_5k" / "david0.off")
    solver = GeodesicSolver(mesh)
    radius = 0.08 * geodesic_diameter(solver)
    points = farthest_point_sampling(mesh, 120, graph=solver.edge_graph)
    serial = compute_rings(mesh, points, radius, graph=solver.edge_graph, processes=1)
    parallel = compute_rings_parallel(mesh, points, radius, graph=solver.edge_graph, processes=2)
    assert (serial.status != RingStatus.OK).any()
    assert_bitwise_equal(serial, parallel)


def test_shape_analysis_passes_processes(sphere, monkeypatch):
    from sirf_viewer.engine.api.shape import ShapeAnalysis

    monkeypatch.setattr(pool, "MIN_CENTERS_TO_START", 2)
    serial = ShapeAnalysis(sphere).rings(CENTERS, processes=1)
    parallel = ShapeAnalysis(sphere).rings(CENTERS, processes=2)
    assert pool.pool_size() >= 2
    assert_bitwise_equal(serial, parallel)


def test_workers_that_cannot_start_fall_back_to_serial(sphere, serial_rings, monkeypatch):
    """E.g. a script without a main guard: its workers die on start; warn once, then serial."""
    import multiprocessing
    import os
    from concurrent.futures import ProcessPoolExecutor

    broken = ProcessPoolExecutor(
        1, mp_context=multiprocessing.get_context("spawn"), initializer=os._exit, initargs=(3,)
    )
    monkeypatch.setattr(pool, "_EVER_WORKED", False)
    monkeypatch.setattr(pool, "_DISABLED", None)
    monkeypatch.setattr(pool, "_get_pool", lambda processes: broken)
    with pytest.warns(pool.PoolWarning, match="serially"):
        rings = compute_rings_parallel(sphere, CENTERS, 0.6, processes=2)
    assert_bitwise_equal(serial_rings, rings)
    assert not pool.may_start_processes()
    assert pool.processes_for(10**6, processes=2) == 1
    broken.shutdown(wait=False)


def test_library_default_is_serial_until_an_entry_point_enables_processes(monkeypatch):
    """Workers import the caller's __main__, so plain library use never starts them on its own."""
    monkeypatch.delenv(pool.ENV_VAR, raising=False)
    monkeypatch.setattr(pool, "_DEFAULT_ON", False)
    monkeypatch.setattr(pool, "_usable_cores", lambda: 2)
    assert pool.default_processes() == 1
    assert pool.processes_for(10_000) == 1
    pool.use_processes_by_default()
    assert pool.default_processes() == 2
    monkeypatch.setenv(pool.ENV_VAR, "1")
    assert pool.default_processes() == 1  # the environment still wins
    pool.use_processes_by_default(False)
    monkeypatch.setenv(pool.ENV_VAR, "auto")
    assert pool.default_processes() == 2


def test_the_sirf_command_enables_processes(monkeypatch, tmp_path):
    from sirf_viewer.cli import main

    monkeypatch.setattr(pool, "_DEFAULT_ON", False)
    assert main(["describe", str(tmp_path / "missing.off"), "-o", str(tmp_path / "out.npz")]) != 0
    assert pool._DEFAULT_ON


def test_graph_distances_in_workers_equal_dijkstra(sphere):
    from scipy.sparse.csgraph import dijkstra

    from sirf_viewer.engine.geometry.geodesic import GeodesicSolver

    graph = GeodesicSolver(sphere).edge_graph
    points = np.arange(0, sphere.n_vertices, 7)
    pooled = mesh_jobs.graph_distances_in_workers(sphere, graph, points, processes=2)
    assert pooled is not None
    assert np.array_equal(pooled, dijkstra(graph, indices=points)[:, points])
    assert mesh_jobs.graph_distances_in_workers(sphere, graph, points, processes=1) is None


def test_whole_graph_rows_in_workers_equal_dijkstra(sphere, small_chunks):
    from scipy.sparse.csgraph import dijkstra

    from sirf_viewer.engine.geometry.geodesic import GeodesicSolver

    graph = GeodesicSolver(sphere).edge_graph
    points = np.arange(3, sphere.n_vertices, 9)
    pooled = mesh_jobs.graph_distances_in_workers(sphere, graph, points, processes=2, whole_rows=True)
    assert pooled is not None and pooled.shape == (points.size, sphere.n_vertices)
    assert np.array_equal(pooled, dijkstra(graph, indices=points))
    assert mesh_jobs.graph_distances_in_workers(sphere, graph, points, processes=1, whole_rows=True) is None


def test_agd_in_a_worker_equals_in_process(sphere):
    from sirf_viewer.engine.features.agd import average_geodesic_distance

    solver = GeodesicSolver(sphere)
    future = agd_jobs.start_agd_in_worker(sphere, solver.edge_graph, 16, 3, "fmm", "vertex", processes=2)
    assert future is not None
    pooled = agd_jobs.agd_result(future, sphere)
    expected = average_geodesic_distance(sphere, GeodesicSolver(sphere), 16, 3)
    assert pooled.tobytes() == expected.tobytes()
    assert agd_jobs.start_agd_in_worker(sphere, solver.edge_graph, 16, 3, "fmm", "vertex", processes=1) is None


def test_vertex_descriptors_equal_with_and_without_workers(sphere, monkeypatch):
    from sirf_viewer.engine.features.descriptors import vertex_descriptors

    monkeypatch.setenv(pool.ENV_VAR, "1")
    serial = vertex_descriptors(sphere, seed=1)
    started = []
    start = agd_jobs.start_agd_in_worker

    def spy(*args, **kwargs):
        future = start(*args, **kwargs)
        started.append(future)
        return future

    monkeypatch.setenv(pool.ENV_VAR, "2")
    monkeypatch.setattr(agd_jobs, "MIN_AGD_VERTICES", 100)
    monkeypatch.setattr(agd_jobs, "start_agd_in_worker", spy)
    pooled = vertex_descriptors(sphere, seed=1)
    assert len(started) == 1 and started[0] is not None  # the AGD went to a worker
    assert pooled.tobytes() == serial.tobytes()


def test_eigenpairs_in_a_worker_equal_in_process(sphere, monkeypatch):
    from sirf_viewer.engine.features import hks

    assert sphere.n_vertices >= hks.WORKER_MIN_VERTICES
    monkeypatch.setenv(pool.ENV_VAR, "1")
    serial = hks.eigenpairs(sphere, 12)
    calls = []
    original = pool.start_call

    def spy(*args, **kwargs):
        future = original(*args, **kwargs)
        calls.append(future)
        return future

    monkeypatch.setattr(pool, "start_call", spy)
    monkeypatch.setenv(pool.ENV_VAR, "2")
    pooled = hks.eigenpairs(sphere, 12)
    assert len(calls) == 1 and calls[0] is not None  # solved in a worker
    assert pooled[0].tobytes() == serial[0].tobytes() and pooled[1].tobytes() == serial[1].tobytes()


def test_call_in_worker_names_the_job_that_failed():
    with pytest.raises(pool.PoolError, match="my job: failed in a worker process: ValueError"):
        pool.call_in_worker(int, "not a number", what="my job", processes=2)
    assert pool.call_in_worker(int, "12", what="my job", processes=1) == 12
