"""The viewer's long compute jobs (Learn, Match), run in a worker *process*; no Qt in this module.

Why a process: a Match holds the GIL for much of its time in three threads (the two shapes'
analyses and the matching); in the app's own process every load, click and redraw then waits
for the GIL between the Match's steps (a 0.3 s load took 1.7-2.2 s during a Match). In a child
process the Match shares only the CPU cores, and it runs at a lower priority
(:data:`WORKER_NICE`), so the window's work goes first.

The child imports this module and the engine only (never Qt: the GUI side of the protocol is
:mod:`sirf_viewer.gui.process_runner`). Protocol, over one private one-way pipe from the child:
``("progress", stage, fraction)`` messages (throttled), then one of ``("done", value)``,
``("failed", message)``, ``("cancelled",)``. Cancelling sets a shared event that the child's
progress callback turns into :class:`~sirf_viewer.engine.progress.Cancelled` at the engine's
next report. The child dies with the app (:func:`~sirf_viewer.engine.parallel.lifeline.watch_parent`).
Only the app's own child writes to the pipe; nothing is read from a file here.

Shapes go to the child as :class:`ShapePayload` (the cleaned mesh and what the app's
``ShapeAnalysis`` already computed, so the child does not recompute the descriptors used for
shading); what the child computed comes back in the job's result and is put into the app's
analyses (:func:`restore_into`), so the next Match, the rings and the feature points reuse it.
"""

from __future__ import annotations

import os
import time
import traceback
from dataclasses import dataclass, field
from typing import Callable, Hashable, Optional

import numpy as np

from sirf_viewer.engine.api import viewer
from sirf_viewer.engine.api.shape import ShapeAnalysis
from sirf_viewer.engine.coding.sisc import Dictionary
from sirf_viewer.engine.geometry.mesh import Mesh
from sirf_viewer.engine.matching.pipeline import MatchResult
from sirf_viewer.engine.progress import Cancelled

#: niceness added to the worker process (the window's loads, clicks and renders go first)
WORKER_NICE = 5
#: seconds between two progress messages of one stage
PROGRESS_INTERVAL = 0.1
#: per-shape cache keys of ``ShapeAnalysis`` that travel between the app and the child
SHAPE_KEYS = ("diameter", "eig", "descriptors", "handedness")


@dataclass
class ShapePayload:
    """One shape as sent to (and rebuilt in) the worker process.

    Attributes
    ----------
    path : str
        The file it was loaded from.
    mesh : Mesh
        The cleaned mesh.
    seed : int
        The analysis' seed.
    cached : dict
        ``ShapeAnalysis`` cache key -> value (:data:`SHAPE_KEYS` and ``("fps", n, seed)``).
    """

    path: str
    mesh: Mesh
    seed: int
    cached: dict = field(default_factory=dict)


def _keys(fps: tuple[tuple[int, int], ...]) -> list[Hashable]:
    return list(SHAPE_KEYS) + [("fps", int(n), int(s)) for n, s in fps]


def payload_of(shape: viewer.LoadedShape, fps: tuple[tuple[int, int], ...] = ()) -> ShapePayload:
    """What the app's analysis of ``shape`` holds under :data:`SHAPE_KEYS` and the ``fps`` (n, seed) keys."""
    analysis = shape.analysis
    cached = {key: analysis.cached_value(key) for key in _keys(fps)}
    return ShapePayload(shape.path, shape.mesh, analysis.seed, {k: v for k, v in cached.items() if v is not None})


def shape_from(payload: ShapePayload) -> viewer.LoadedShape:
    """A ``LoadedShape`` (new analysis, with the payload's cached values) in the worker process."""
    analysis = ShapeAnalysis(payload.mesh, seed=payload.seed)
    for key, value in payload.cached.items():
        analysis.restore(key, value)
    return viewer.LoadedShape(path=payload.path, analysis=analysis)


def restore_into(shape: viewer.LoadedShape, cached: dict) -> None:
    """Put values computed in the worker into the app's analysis of ``shape`` (kept ones stay)."""
    for key, value in cached.items():
        shape.analysis.restore(key, value)


@dataclass
class MatchOutcome:
    """What a match job sends back.

    Attributes
    ----------
    result : MatchResult
    errors : (n_matches,) float64 or None
        Geodesic errors, fractions of B's diameter (None without ground truth).
    field : viewer.FeatureField or None
        B's feature distances of this match (None when not asked for).
    cached_a, cached_b : dict
        The shapes' analysis values computed (or held) in the worker (:func:`restore_into`).
    """

    result: MatchResult
    errors: Optional[np.ndarray]
    field: Optional[viewer.FeatureField]
    cached_a: dict
    cached_b: dict


def _fps_keys(settings: viewer.MatchSettings) -> tuple[tuple[int, int], ...]:
    return ((int(settings.n_samples), int(settings.seed)),)


def match_payloads(
    a: viewer.LoadedShape, b: viewer.LoadedShape, settings: viewer.MatchSettings
) -> tuple[ShapePayload, ShapePayload]:
    """The two shapes of a match as sent to the worker."""
    n = (min(settings.n_samples, a.mesh.n_vertices), min(settings.n_samples, b.mesh.n_vertices))
    return (
        payload_of(a, ((n[0], settings.seed),)),
        payload_of(b, ((n[1], settings.seed),)),
    )


def match_job(
    payload_a: ShapePayload,
    payload_b: ShapePayload,
    settings: viewer.MatchSettings,
    dictionary: Optional[Dictionary],
    ground_truth: Optional[viewer.GroundTruth],
    shape_cache: Optional[str],
    result: Optional[MatchResult],
    with_field: bool,
    progress: Callable[[str, float], None],
) -> MatchOutcome:
    """Match A to B (unless ``result`` is given), its errors against ``ground_truth`` and, when
    ``with_field``, its :class:`~sirf_viewer.engine.api.viewer.FeatureField` (computed here, where
    the match's features are still held, so it costs no coding)."""
    a, b = shape_from(payload_a), shape_from(payload_b)
    dictionary = viewer.resolve_dictionary(settings, dictionary, progress)
    if result is None:
        result = viewer.run_match(a, b, settings, dictionary, progress, shape_cache=shape_cache)
    errors = None
    if ground_truth is not None:
        errors = viewer.match_errors(b, ground_truth, result.source_vertices, result.target_vertices, a.mesh, progress)
    feature_field = viewer.match_feature_field(a, b, settings, dictionary, progress) if with_field else None
    out_a, out_b = match_payloads(a, b, settings)
    return MatchOutcome(result, errors, feature_field, _new(out_a, payload_a), _new(out_b, payload_b))


def _new(now: ShapePayload, sent: ShapePayload) -> dict:
    """The values the worker holds for a shape that it was not sent (what goes back)."""
    return {key: value for key, value in now.cached.items() if key not in sent.cached}


@dataclass
class LearnOutcome:
    """What a learning job sends back: the dictionary and the shapes' computed values."""

    dictionary: Dictionary
    cached_a: dict
    cached_b: dict


def learn_job(
    payload_a: ShapePayload,
    payload_b: ShapePayload,
    seed: int,
    n_points: int,
    options: dict,
    progress: Callable[[str, float], None],
) -> LearnOutcome:
    """``viewer.run_learn`` on the two shapes (in the worker process)."""
    a, b = shape_from(payload_a), shape_from(payload_b)
    dictionary = viewer.run_learn(a, b, seed=seed, n_points=n_points, progress=progress, **options)
    keys = ((min(n_points, a.mesh.n_vertices), seed),), ((min(n_points, b.mesh.n_vertices), seed),)
    out_a, out_b = payload_of(a, keys[0]), payload_of(b, keys[1])
    return LearnOutcome(dictionary, _new(out_a, payload_a), _new(out_b, payload_b))


# ------------------------------------------------------------------ the child's main


def child_main(conn, cancel_event, parent_pid: int, job: Callable, processes: bool) -> None:
    """Entry point of the worker process: run ``job(progress)`` and send what happened on ``conn``.

    Parameters
    ----------
    conn : multiprocessing Connection
        Write end of the pipe to the app.
    cancel_event : multiprocessing Event
        Set by the app to cancel (seen at the engine's next progress report).
    parent_pid : int
        The app's process id: the child ends as soon as it is gone.
    job : callable
        A picklable ``job(progress) -> value`` (a ``functools.partial`` of a function above).
    processes : bool
        Whether the engine may use worker processes here (as in the app: ``pool.use_processes_by_default``).
    """
    from sirf_viewer.engine.parallel import pool
    from sirf_viewer.engine.parallel.lifeline import watch_parent
    from sirf_viewer.engine.parallel.threads import limit_malloc_arenas

    limit_malloc_arenas()  # as the CLI: before any thread (the lifeline's is the first), see docs/speed.md
    watch_parent(parent_pid)
    try:
        os.nice(WORKER_NICE)
    except OSError:  # not allowed here: same priority as the app
        pass
    pool.use_processes_by_default(processes)
    last = [0.0, ""]

    def progress(stage: str, fraction: float) -> None:
        if cancel_event.is_set():
            raise Cancelled(stage)
        now = time.monotonic()
        if stage != last[1] or fraction >= 1.0 or now - last[0] > PROGRESS_INTERVAL:
            last[0], last[1] = now, stage
            conn.send(("progress", str(stage), float(fraction)))

    try:
        try:
            value = job(progress)
        except Cancelled:
            conn.send(("cancelled",))
        except Exception as exc:  # shown to the user by the app
            message = str(exc) or type(exc).__name__
            if not isinstance(exc, ValueError):
                message = f"{type(exc).__name__}: {message}\n\n{traceback.format_exc(limit=6)}"
            conn.send(("failed", message))
        else:
            conn.send(("done", value))
    except (BrokenPipeError, OSError):  # the app went away
        pass
    finally:
        pool.shutdown_pool()
        conn.close()
