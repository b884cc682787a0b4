"""The service's observer hooks turned into telemetry: states, fixes, health and its events.

``companion.service.Service`` calls ``output(state, sent)`` for every output state,
``health(t_s, health)`` when a verdict changes and ``vision(fix, accepted)`` for every match
result; :class:`TelemetryObserver` has those three methods, so it can be handed to the
service as its observer. Health verdicts (words such as gnss ``good``/``lost``/
``spoof_suspected``, vision ``ok``/``stale``, filter ``diverged``) become events on the way.
Every call only enqueues (see ``TelemetryPublisher``): none of them can block the loop.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from companion.telemetry.publisher import TelemetryPublisher
from companion.types import NavState, VisionFix

_GNSS_BAD = {
    "lost": ("gnss_lost", "warning"),
    "spoof_suspected": ("spoofing_suspected", "critical"),
}
_GNSS_GOOD = ("good", "degraded")


def health_events(
    old: Mapping[str, str] | None, new: Mapping[str, str], gnss_seen: bool = True
) -> list[tuple[str, str, str]]:
    """The (kind, severity, message) events implied by a change of health verdicts.

    ``gnss_seen``: GNSS had a verdict other than "lost" before this one. Until then "lost" only
    means no fix yet (every start), so neither ``gnss_lost`` nor the first fix's
    ``gnss_restored`` is an event.
    """
    old = old or {}
    events: list[tuple[str, str, str]] = []
    was, now = old.get("gnss"), new.get("gnss")
    waiting = not gnss_seen
    if now != was and now in _GNSS_BAD and not (waiting and now == "lost"):
        kind, severity = _GNSS_BAD[now]
        events.append((kind, severity, f"gnss {was or 'unknown'} -> {now}"))
    elif (now != was and was in _GNSS_BAD and now in _GNSS_GOOD
          and not (waiting and was == "lost")):
        if was == "spoof_suspected":
            events.append(("spoofing_cleared", "info", f"gnss {was} -> {now}"))
        events.append(("gnss_restored", "info", f"gnss {was} -> {now}"))
    was, now = old.get("vision"), new.get("vision")
    if was == "ok" and now != "ok":
        events.append(("vision_lost", "warning", f"vision ok -> {now}"))
    elif was is not None and was != "ok" and now == "ok":
        events.append(("vision_restored", "info", f"vision {was} -> ok"))
    was, now = old.get("filter"), new.get("filter")
    if now == "diverged" and was != "diverged":
        events.append(("filter_diverged", "critical", f"filter {was or 'unknown'} -> diverged"))
    return events


class TelemetryObserver:
    """Service observer that publishes through ``publisher`` (which the caller starts/stops)."""

    def __init__(self, publisher: TelemetryPublisher) -> None:
        self.publisher = publisher
        self._components: dict[str, str] | None = None
        self._gnss_seen = False

    def output(self, state: NavState, sent: bool) -> None:
        """Every output state: the publisher keeps 5 Hz of them and health once a second."""
        self.publisher.publish_state(state)
        if self._components is not None:
            self.publisher.publish_health(self._components, state.t_s)

    def health(self, t_s: float, health: Any) -> None:
        """A changed verdict: events for the transitions, then the new retained health."""
        components = _as_words(health)
        for kind, severity, message in health_events(self._components, components,
                                                     self._gnss_seen):
            self.publisher.publish_event(kind, message, severity=severity, t_s=t_s)
        self._gnss_seen |= components.get("gnss", "lost") != "lost"
        self._components = components
        self.publisher.publish_health(components, t_s)

    def vision(self, fix: VisionFix, accepted: bool) -> None:
        self.publisher.publish_fix(fix, accepted)


def _as_words(health: Any) -> dict[str, str]:
    """A health dataclass (service.health.Health) or a mapping, as component -> word."""
    items = dataclasses.asdict(health) if dataclasses.is_dataclass(health) else dict(health)
    return {str(k): str(v) for k, v in items.items()}
