"""Iso-geodesic rings around feature points (paper section 2.1, Fig. 1)."""

from sirf_viewer.engine.rings.iso_rings import (
    RingParams,
    RingSet,
    RingStatus,
    compute_rings,
    compute_rings_parallel,
    explain_rings,
    fill_failed_rings,
    ring_radius,
)

__all__ = [
    "RingParams",
    "RingSet",
    "RingStatus",
    "compute_rings",
    "compute_rings_parallel",
    "explain_rings",
    "fill_failed_rings",
    "ring_radius",
]
