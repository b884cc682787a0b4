"""The product's SITL launching (``companion.loopback.sitl``) for the tests: a missing binary,
ROMFS or free instance skips the test instead of failing it."""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

import pytest

from companion.loopback.sitl import SitlUnavailable

T = TypeVar("T")


def or_skip(fn: Callable[..., T], *args: object) -> T:
    """``fn(*args)``, the test skipped if it finds the SITL unavailable."""
    try:
        return fn(*args)
    except SitlUnavailable as exc:
        pytest.skip(str(exc))
