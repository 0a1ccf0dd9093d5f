"""Shape retrieval from SI-RF: visual words, SS-BoF, batches of shapes, retrieval metrics (paper section 4.3)."""
