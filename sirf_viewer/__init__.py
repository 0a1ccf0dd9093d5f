"""sirf-viewer: Shift-Invariant Ring Feature (SI-RF) for 3D shapes."""

__version__ = "0.1.0"
