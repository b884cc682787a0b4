"""A warning that a flood of bad messages cannot turn into a flood of log lines (or a full disk)."""

from __future__ import annotations

import logging
import math


class RateLimitedLog:
    """At most one warning per ``interval_s`` of the caller's clock (passed in, so the fleet
    model stays pure); the next one says how many were held back meanwhile (``held``)."""

    def __init__(self, logger: logging.Logger, interval_s: float = 10.0) -> None:
        self.logger = logger
        self.interval_s = interval_s
        self.held = 0
        self._next_s = -math.inf

    def warning(self, now_s: float, msg: str, *args: object, exc_info: bool = False) -> None:
        if now_s < self._next_s:
            self.held += 1
            return
        if self.held:
            msg, args = f"{msg} (and %d more since the last report)", (*args, self.held)
        self.logger.warning(msg, *args, exc_info=exc_info)
        self.held, self._next_s = 0, now_s + self.interval_s
