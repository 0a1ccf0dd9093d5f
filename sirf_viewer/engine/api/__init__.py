"""The engine's front: one facade per shape, and what the viewer and `sirf render` call."""
