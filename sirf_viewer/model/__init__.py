"""The viewer's state without Qt: ViewerModel and its events (napari-style); imports the engine, never Qt or pyvista."""
