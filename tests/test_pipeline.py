"""The matching pipeline's orchestration helpers (the end-to-end path is tested through `sirf match`)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from sirf_viewer.engine.pipeline import MatchError, _both_shapes, normalise_descriptor, normalise_method
from sirf_viewer.engine.progress import Cancelled


class _Shape:
    def __init__(self, value: float) -> None:
        self.value = value


def test_both_shapes_runs_in_two_threads_and_reports_the_mean_fraction():
    seen_threads: set[str] = set()
    reports: list[tuple[str, float]] = []
    barrier = threading.Barrier(2, timeout=5)

    def compute(shape, points, progress):
        seen_threads.add(threading.current_thread().name)
        barrier.wait()                                   # both run at the same time, or this times out
        for fraction in (0.5, 1.0):
            progress("descriptors", fraction)
        return points * shape.value

    a, b = _both_shapes(compute, (_Shape(2.0), np.arange(3.0)), (_Shape(3.0), np.ones(2)),
                        lambda stage, fraction: reports.append((stage, fraction)))
    np.testing.assert_array_equal(a, [0.0, 2.0, 4.0])
    np.testing.assert_array_equal(b, [3.0, 3.0])
    assert len(seen_threads) == 2
    fractions = [f for _, f in reports]
    assert max(fractions) == 1.0 and all(0.0 <= f <= 1.0 for f in fractions)
    assert fractions[-1] == 1.0 and min(fractions) == 0.25   # the first report: one shape half done


def test_both_shapes_passes_on_a_cancel_from_either_thread():
    def compute(shape, points, progress):
        if shape.value < 0:
            raise Cancelled("stop")
        return points

    with pytest.raises(Cancelled):
        _both_shapes(compute, (_Shape(1.0), np.zeros(1)), (_Shape(-1.0), np.zeros(1)), None)


def test_names_are_normalised_and_unknown_ones_refused():
    assert normalise_descriptor("SI-RF") == "sirf" and normalise_descriptor("SI_HKS") == "sihks"
    assert normalise_method(" Refined ") == "refined"
    with pytest.raises(MatchError, match="unknown descriptor"):
        normalise_descriptor("wks")
    with pytest.raises(MatchError, match="unknown method"):
        normalise_method("icp")
