"""Correspondence accuracy over the pairs of a data set (paper section 4.1, Fig. 6): what ``sirf eval`` runs.

For every pair and every ``(descriptor, method)`` run: :func:`~.pipeline.match_shapes`, then
:func:`~.evaluation.score_matches` against the direct and the mirrored ground truth (fraction of
source points whose geodesic error is at most t of the target's geodesic diameter). Shapes are kept
between pairs (:class:`ShapeCache`); with ``jobs > 1`` runs of consecutive pairs go to worker
processes, each with its own cache (the records do not depend on it).
"""

from __future__ import annotations

import os
import time
from collections import OrderedDict
from dataclasses import replace
from typing import Callable, Iterable, Optional, Sequence

import numpy as np

from sirf_viewer.engine.coding.sisc import Dictionary
from sirf_viewer.engine.data.datasets import TOSCADataset
from sirf_viewer.engine.matching.evaluation import DistanceFields, score_matches
from sirf_viewer.engine.matching.pipeline import MatchOptions, MatchShape, match_shapes
from sirf_viewer.engine.parallel import pool, threads
from sirf_viewer.engine.parallel.lifeline import kill_executor, watch_parent

#: shapes kept between pairs: TOSCA's 284 test pairs touch each of the 76 shapes while at most
#: 24 others were used since (measured: 76 loads with 24 kept, 92 with 16, 276 with 6)
SHAPES_KEPT = 24
#: consecutive pairs per job task with ``jobs > 1``: a job keeps the shapes of its last pairs, and
#: TOSCA's test pairs come grouped by class (cat0-cat1, cat0-cat10, ...)
PAIRS_PER_TASK = 6

#: ``(path, seed) -> shape``: how a shape is loaded (e.g. ``ShapeAnalysis.from_file``; picklable for jobs)
ShapeLoader = Callable[[str, int], MatchShape]
#: ``(index, n_pairs, source, target, records)``, called as each pair is done, in order
PairCallback = Callable[[int, int, str, str, list], None]


class ShapeCache:
    """The last ``size`` loaded shapes of a data set, by name."""

    def __init__(self, dataset: TOSCADataset, load: ShapeLoader, seed: int, size: int = 6) -> None:
        self.dataset, self.load, self.seed, self.size = dataset, load, int(seed), int(size)
        self._items: OrderedDict[str, MatchShape] = OrderedDict()

    def get(self, name: str) -> MatchShape:
        if name in self._items:
            self._items.move_to_end(name)
            return self._items[name]
        shape = self.load(str(self.dataset.mesh_path(name)), self.seed)
        self._items[name] = shape
        while len(self._items) > self.size:
            self._items.popitem(last=False)
        return shape


def evaluate_pair(
    dataset: TOSCADataset,
    cache: ShapeCache,
    source_name: str,
    target_name: str,
    runs: Sequence[tuple[str, str]],
    options: MatchOptions,
    dictionary: Optional[Dictionary] = None,
    keep_result: bool = False,
) -> list[dict]:
    """Match one pair for each ``(descriptor, method)`` of ``runs`` and score it.

    ``options`` gives everything but the descriptor and the method (the runs set those); the
    dictionary is used for SI-RF runs only. With a sparse ground truth (the TOSCA non-isometric
    layout: 900 template points of ~5000 vertices, pairs across classes) only the ground-truth
    points are scored (:func:`~.evaluation.score_matches` with the source's edge graph).

    Returns
    -------
    list of dict
        One record per run: names, ``n`` (points scored), ``scored_at``, ``within``,
        ``mean_error``, ``within_mirror``, ``mean_error_mirror`` (fractions of the target's
        diameter), ``curve``, ``curve_mirror`` (lists over :data:`~.evaluation.DEFAULT_THRESHOLDS`),
        ``seconds``, ``timings``, ``quality`` (the checked refinement's scores, when the method
        reports them) and, with ``keep_result``, the :class:`~.pipeline.MatchResult` itself.
    """
    source, target = cache.get(source_name), cache.get(target_name)
    gt = dataset.ground_truth(source_name, target_name, source.mesh, target.mesh)
    gt_sym = dataset.ground_truth(source_name, target_name, source.mesh, target.mesh, symmetric=True)
    fields = DistanceFields(target.solver)
    records = []
    for descriptor, method in runs:
        clock = time.perf_counter()
        result = match_shapes(
            source,
            target,
            replace(options, descriptor=descriptor, method=method),
            dictionary=dictionary if descriptor == "sirf" else None,
        )
        seconds = time.perf_counter() - clock
        score = score_matches(
            fields,
            target.diameter,
            result.source_vertices,
            result.target_vertices,
            gt,
            gt_sym,
            source.mesh.vertices,
            source_graph=source.solver.edge_graph,
        )
        records.append(
            {
                "source": source_name,
                "target": target_name,
                "descriptor": descriptor,
                "method": method,
                "n": int(np.isfinite(score["errors"]).sum()),
                "scored_at": score["scored_at"],
                "within": score["within"],
                "mean_error": score["mean_error"],
                "within_mirror": score["within_mirror"],
                "mean_error_mirror": score["mean_error_mirror"],
                "curve": score["curve"].tolist(),
                "curve_mirror": score["curve_mirror"].tolist(),
                "seconds": seconds,
                "timings": result.timings,
            }
        )
        if result.quality is not None:
            records[-1]["quality"] = result.quality
        if keep_result:
            records[-1]["result"] = result
    return records


def summarise(records: Sequence[dict]) -> dict:
    """``{descriptor: {method: {...means over pairs...}}}``, fractions of the diameter."""
    grouped: dict = {}
    for rec in records:
        grouped.setdefault(rec["descriptor"], {}).setdefault(rec["method"], []).append(rec)
    summary: dict = {}
    for descriptor, methods in grouped.items():
        for method, recs in methods.items():
            summary.setdefault(descriptor, {})[method] = {
                "n_pairs": len(recs),
                "within_0.15": float(np.mean([r["within"] for r in recs])),
                "mean_error": float(np.mean([r["mean_error"] for r in recs])),
                "within_0.15_mirror_forgiven": float(np.mean([r["within_mirror"] for r in recs])),
                "mean_error_mirror_forgiven": float(np.mean([r["mean_error_mirror"] for r in recs])),
                "mean_seconds_per_pair": float(np.mean([r["seconds"] for r in recs])),
                "curve": np.mean([r["curve"] for r in recs], axis=0).tolist(),
                "curve_mirror_forgiven": np.mean([r["curve_mirror"] for r in recs], axis=0).tolist(),
            }
    return summary


def evaluate_pairs(
    dataset_dir: str | os.PathLike,
    pairs: Sequence[tuple[str, str]],
    runs: Sequence[tuple[str, str]],
    options: MatchOptions,
    load: ShapeLoader,
    *,
    dictionary: Optional[Dictionary] = None,
    jobs: int = 1,
    cache_shapes: int = SHAPES_KEPT,
    on_pair: Optional[PairCallback] = None,
) -> list[dict]:
    """Records of every pair (:func:`evaluate_pair`), in pair order.

    Parameters
    ----------
    dataset_dir : path
        A TOSCA-layout folder (:class:`~sirf_viewer.engine.data.datasets.TOSCADataset`).
    pairs : list of (source name, target name)
    runs : list of (descriptor, method)
    options, dictionary : as in :func:`evaluate_pair`
    load : ShapeLoader
        How shapes are loaded (a module-level function or class method when ``jobs > 1``).
    jobs : int
        Worker processes (>= 1), :data:`PAIRS_PER_TASK` consecutive pairs per task; each works
        serially (the jobs are the parallelism). The records do not depend on it.
    cache_shapes : int
        Shapes kept per process (>= 2).
    on_pair : PairCallback, optional
        Called as each pair's records arrive.

    Raises
    ------
    ValueError
        ``jobs`` < 1, ``cache_shapes`` < 2, or a pair that cannot be evaluated (named).
    """
    if int(jobs) < 1:
        raise ValueError(f"jobs must be at least 1, got {jobs}")
    if int(cache_shapes) < 2:
        raise ValueError(f"cache_shapes must be at least 2, got {cache_shapes}")
    context = (os.fspath(dataset_dir), load, int(cache_shapes), dictionary, list(runs), options)
    if int(jobs) == 1:
        _job_start(*context)
        blocks: Iterable[list[list[dict]]] = map(_job_pairs, _blocks(pairs, 1))  # lazily: a callback per pair
        return _collect(blocks, pairs, on_pair)
    return _run_in_jobs(int(jobs), context, pairs, on_pair)


_JOB: dict = {}


def _job_start(
    dataset_dir: str,
    load: ShapeLoader,
    cache_shapes: int,
    dictionary: Optional[Dictionary],
    runs: list,
    options: MatchOptions,
    serial: bool = False,
    parent_pid: Optional[int] = None,
) -> None:
    """Set up this process to evaluate pairs (the state of :func:`_job_pairs`).

    In a job process (``serial``), ``parent_pid`` is the process that started the jobs: the job
    ends when it does (:func:`~sirf_viewer.engine.parallel.lifeline.watch_parent`).
    """
    if serial:  # a job process: the jobs are the parallelism
        if parent_pid is not None:
            watch_parent(parent_pid)
        pool.stay_serial("a job process of evaluate_pairs")
        threads.set_default_threads(1)
    dataset = TOSCADataset.open(dataset_dir)
    _JOB.update(
        dataset=dataset,
        cache=ShapeCache(dataset, load, options.seed, cache_shapes),
        dictionary=dictionary,
        runs=runs,
        options=options,
    )


def _job_pairs(pairs: Sequence[tuple[str, str]]) -> list[list[dict]]:
    """Records of each pair, in order; a bad pair raises ValueError naming it."""
    out = []
    for a, b in pairs:
        try:
            out.append(
                evaluate_pair(_JOB["dataset"], _JOB["cache"], a, b, _JOB["runs"], _JOB["options"], _JOB["dictionary"])
            )
        except ValueError as exc:
            raise ValueError(f"pair {a}-{b}: {exc}") from exc
    return out


def _blocks(pairs: Sequence[tuple[str, str]], size: int) -> list[list[tuple[str, str]]]:
    size = max(1, int(size))
    return [list(pairs[i : i + size]) for i in range(0, len(pairs), size)]


def _collect(
    blocks: Iterable[list[list[dict]]], pairs: Sequence[tuple[str, str]], on_pair: Optional[PairCallback]
) -> list[dict]:
    """Records of all pairs from per-block results (in pair order), calling ``on_pair`` per pair."""
    records: list[dict] = []
    k = 0
    for block in blocks:
        for recs in block:
            a, b = pairs[k]
            k += 1
            records.extend(recs)
            if on_pair is not None:
                on_pair(k, len(pairs), a, b, recs)
    return records


def _run_in_jobs(
    jobs: int, context: tuple, pairs: Sequence[tuple[str, str]], on_pair: Optional[PairCallback]
) -> list[dict]:
    """Pairs in ``jobs`` worker processes, :data:`PAIRS_PER_TASK` consecutive pairs per task."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    start = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
    executor = ProcessPoolExecutor(
        max_workers=jobs,
        mp_context=multiprocessing.get_context(start),
        initializer=_job_start,
        initargs=context + (True, os.getpid()),
    )
    try:
        futures = [executor.submit(_job_pairs, block) for block in _blocks(pairs, PAIRS_PER_TASK)]
        records = _collect((future.result() for future in futures), pairs, on_pair)
    except BaseException:  # an error or an interrupt: the other jobs' results are not wanted
        kill_executor(executor)
        raise
    executor.shutdown(wait=True)
    return records
