"""Where the files shipped beside the package are: the sample map and the camera calibrations.

From a source tree (or an editable install) they are the repository's ``maps/`` and ``config/``;
a wheel installs the same files under ``<prefix>/share/companion/`` (``[tool.setuptools.
data-files]`` in pyproject.toml), so ``companion sim`` works from either.
"""

from __future__ import annotations

import os
import sysconfig
from pathlib import Path

SOURCE_ROOT = Path(__file__).resolve().parents[1]


def shipped(*parts: str) -> Path:
    """``shipped("maps", "naip2020")``: the source tree's copy if there is one, else the installed
    one (environment, then user scheme); the source path when neither exists, for the error."""
    source = SOURCE_ROOT.joinpath(*parts)
    if source.exists():
        return source
    for scheme in (None, f"{os.name}_user"):
        prefix = sysconfig.get_path("data", scheme) if scheme else sysconfig.get_path("data")
        installed = Path(prefix).joinpath("share", "companion", *parts)
        if installed.exists():
            return installed
    return source
