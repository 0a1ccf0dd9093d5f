"""The SI-RF engine: numerical code only (no Qt, no pyvista), one subpackage per stage.

From the mesh to the match (each layer imports only the layers below it; see
docs/architecture.md and the import-linter contracts in pyproject.toml):

``api`` (one facade per shape, what the viewer calls) -> ``matching`` | ``retrieval`` ->
``coding`` (SISC, SI-RF) -> ``features`` (SDF, SI-HKS, AGD, handedness) | ``rings`` ->
``data`` (data sets, the demo pair) -> ``geometry`` (mesh, geodesics, patches, sampling) ->
``parallel`` (process pool, BLAS threads) -> ``progress``.
"""
