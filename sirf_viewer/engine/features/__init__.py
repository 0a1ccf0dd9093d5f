"""Per-vertex descriptors interpolated on the rings: SDF, SI-HKS, AGD, handedness (paper section 2.2)."""
