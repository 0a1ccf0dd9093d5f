"""Files shipped inside the package (``sirf_viewer/assets/``): the default dictionary and the demo pair.

Found with :mod:`importlib.resources`, so they are there in a source checkout, an editable
install and an installed wheel alike.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path
from typing import Optional

#: the shipped SISC dictionary (learned by tools/train_default_dictionary.py)
DEFAULT_DICTIONARY = "default_dictionary.npz"


def assets_dir() -> Path:
    """The folder of the shipped files (``sirf_viewer/assets``)."""
    return Path(str(files("sirf_viewer") / "assets"))


def asset_path(name: str) -> Path:
    """Path of the shipped file ``name`` (it may be missing in a stripped install)."""
    return assets_dir() / name


def default_dictionary_path() -> Optional[Path]:
    """The shipped default dictionary, or None when it is not installed."""
    path = asset_path(DEFAULT_DICTIONARY)
    return path if path.is_file() else None
