"""Static assets (HTML, JavaScript, CSS, JSON) served to the browser front end."""

from __future__ import annotations

import pathlib
from importlib import resources

__all__ = ["asset_dir"]


def asset_dir() -> pathlib.Path:
    """Return the folder holding the browser's static assets (this package's directory)."""
    root = resources.files(__name__)
    if isinstance(root, pathlib.Path):
        return root
    return pathlib.Path(str(root))
