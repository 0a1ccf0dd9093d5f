"""When a mesh is matched on a decimated copy, and how big that copy is (no heavy imports: the CLI's
parser reads these for its defaults).

See :func:`~sirf_viewer.engine.matching.pipeline.match_shapes` and ``docs/speed.md`` ("Big meshes
are matched on a decimated copy").
"""

#: shapes with more vertices are matched on a decimated copy (``MatchOptions.max_vertices``)
MAX_VERTICES = 20000
#: vertices of that copy (``MatchOptions.proxy_vertices``)
PROXY_VERTICES = 8000
#: the smallest copy: the descriptors need 100 eigenpairs, and FPS 1000 points on it
MIN_PROXY_VERTICES = 2000
