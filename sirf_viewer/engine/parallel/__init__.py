"""Worker processes and threads: one generic process pool and one place that sets BLAS threads."""
