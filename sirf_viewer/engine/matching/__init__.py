"""Correspondence from SI-RF: raw, spectral and refined matching, symmetry, the pair pipeline, evaluation (paper section 4)."""
