"""Output paths checked before the work that fills them: a long replay or flight must not end
in a traceback because its result cannot be written."""

from __future__ import annotations

import os
from pathlib import Path


def output_problem(path: Path | None, folder: bool = False) -> str | None:
    """Why ``path`` (a file, or with ``folder`` a folder created if missing) cannot be written;
    None when it can (or when no path was given)."""
    if path is None:
        return None
    if not folder and path.is_dir():
        return f"{path} is a folder, not a file"
    parent = path.parent
    if folder:  # the nearest existing ancestor is where the folders will be created
        parent = next((p for p in (path, *path.parents) if p.exists()), Path("."))
        if not parent.is_dir():
            return f"{parent} exists and is not a folder"
    elif not parent.is_dir():
        return f"folder {parent} does not exist"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"folder {parent} is not writable"
    return None
