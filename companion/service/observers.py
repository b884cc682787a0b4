"""More than one observer on the service's single observer slot.

The loopback sim scores what the service did through the slot while telemetry publishes the
same hooks: ``FanOut`` calls each observer in order. An observer that raises is logged and
counted, never allowed to stop the others or the navigation loop.
"""

from __future__ import annotations

import logging
from collections import Counter
from typing import Any

from companion.types import NavState, VisionFix

log = logging.getLogger("companion.service")


class FanOut:
    """Service observer hooks (``output``, ``health``, ``vision``) forwarded to several."""

    def __init__(self, *observers: Any) -> None:
        self.observers = observers
        self.errors: Counter[str] = Counter()

    def _each(self, hook: str, *args: Any) -> None:
        for observer in self.observers:
            try:
                getattr(observer, hook)(*args)
            except Exception:
                name = f"{type(observer).__name__}.{hook}"
                self.errors[name] += 1
                if self.errors[name] == 1:  # once: a hook failing at 20 Hz must not flood the log
                    log.exception("observer %s failed (further failures only counted)", name)

    def output(self, state: NavState, sent: bool) -> None:
        self._each("output", state, sent)

    def health(self, t_s: float, health: Any) -> None:
        self._each("health", t_s, health)

    def vision(self, fix: VisionFix, accepted: bool) -> None:
        self._each("vision", fix, accepted)
