"""The mesh and what is measured on it: loading and cleaning, geodesics, local patches, sampling (paper section 2.1)."""
