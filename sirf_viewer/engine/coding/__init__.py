"""Shift-invariant sparse coding and the SI-RF built from its codes (paper sections 3.2-3.3); dictionary files."""
