"""The choices of :class:`~sirf_viewer.engine.retrieval.collection.RetrievalOptions`, in a module that
imports nothing, so that ``sirf retrieve`` can offer them without importing the engine."""

SIRF_WORDS = ("signed", "mass", "pooled")
SIRF_BLOCKS = ("dimension-sign", "dimension", "none")
FAILED_RINGS = ("idw", "nearest", "drop")
SIRF_WORD_WEIGHTS = ("variation", "none")
