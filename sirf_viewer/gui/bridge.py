"""The viewer's engine calls: see :mod:`sirf_viewer.scene.engine_calls` (shared with ``sirf render``)."""

from sirf_viewer.scene.engine_calls import *  # noqa: F401,F403
from sirf_viewer.scene.engine_calls import (GroundTruth, LoadedShape, MatchSettings, RingResult,  # noqa: F401
                                            MATCH_DESCRIPTORS, MATCH_METHODS)
