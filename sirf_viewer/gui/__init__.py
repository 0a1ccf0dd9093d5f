"""The Qt layer (PySide6 + pyvistaqt): main window, worker threads, dialogs. Entry point: ``app.main``."""
