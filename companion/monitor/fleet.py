"""The ground side's picture of the fleet, built from telemetry messages and nothing else.

Pure (no sockets): the MQTT subscriber feeds :meth:`FleetModel.ingest`, the terminal
dashboard and the web server read it. Every message is validated against its topic's schema;
an invalid one is counted with its reason (per vehicle once the vehicle is in the fleet) and
changes nothing. A vehicle enters the fleet with its first valid message, so junk under random
vehicle names costs a counter, not a vehicle; the fleet holds at most ``max_vehicles``. Ages
use the ground's own monotonic receive time, so vehicle and ground clocks need not agree.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from companion.monitor.ratelog import RateLimitedLog
from companion.telemetry import topics
from companion.telemetry.schema import decode_message

log = logging.getLogger(__name__)

TRACK_POINTS = 5000  # per vehicle: at 5 Hz, the last ~17 minutes
FIX_POINTS = 2000
RECENT_EVENTS = 20
FIX_RATE_WINDOW_S = 10.0  # vehicle time
MAX_VEHICLES = 100  # a full vehicle view holds up to ~1 MB of track
REASON_CHARS = 200  # of a rejection's reason (and topic) kept and logged


def _ring(size: int) -> deque:
    return deque(maxlen=size)


@dataclass
class VehicleView:
    """What is known of one vehicle; ``version`` fields let the web page fetch only news."""

    vehicle: str
    status: str = "unknown"  # online / offline (retained status, Last Will) / unknown
    bridge: str = ""  # "up"/"down" from a Mosquitto bridge's notifications; "" = no bridge
    state: dict[str, Any] | None = None
    health: dict[str, Any] | None = None
    last_fix: dict[str, Any] | None = None
    last_rx_s: float = float("-inf")  # ground monotonic time of the last valid message
    last_state_rx_s: float = float("-inf")
    # (model version at arrival, lat, lon) of states and of accepted fixes, oldest first
    track: deque[tuple[int, float, float]] = field(default_factory=lambda: _ring(TRACK_POINTS))
    fixes: deque[tuple[int, float, float]] = field(default_factory=lambda: _ring(FIX_POINTS))
    fix_times_s: deque[tuple[float, bool]] = field(default_factory=lambda: deque(maxlen=500))
    events: deque[dict[str, Any]] = field(default_factory=lambda: deque(maxlen=RECENT_EVENTS))
    received: dict[str, int] = field(default_factory=lambda: dict.fromkeys(topics.TOPICS, 0))
    invalid: int = 0
    last_invalid: str = ""
    fixes_ok: int = 0
    fixes_rejected: int = 0
    version: int = 0

    def link_status(self) -> str:
        """The status word to show: a bridge that reports its link down overrides ``online``."""
        return "no-link" if self.bridge == "down" else self.status

    def fix_rate_hz(self) -> tuple[float, float]:
        """(results per second, accepted fraction) over the last FIX_RATE_WINDOW_S, vehicle time."""
        if not self.fix_times_s:
            return 0.0, 0.0
        newest = self.fix_times_s[-1][0]
        window = [(t, ok) for t, ok in self.fix_times_s if newest - t <= FIX_RATE_WINDOW_S]
        span_s = newest - window[0][0]
        rate = (len(window) - 1) / span_s if len(window) > 1 and span_s > 0 else 0.0
        return rate, sum(ok for _, ok in window) / len(window)


class FleetModel:
    """All vehicles seen below ``<prefix>/+/``, or only ``vehicle`` when one is given."""

    def __init__(self, prefix: str = "companion", vehicle: str | None = None,
                 max_vehicles: int = MAX_VEHICLES) -> None:
        self.prefix = prefix
        self.only = vehicle
        self.max_vehicles = max_vehicles
        self.vehicles: dict[str, VehicleView] = {}
        self.version = 0
        # rejected messages no vehicle in the fleet answers for: not ours at all, or invalid
        # from a vehicle that has sent nothing valid yet
        self.invalid = 0
        self.last_invalid = ""
        self.evicted = 0  # vehicles dropped to make room in a full fleet
        self._rejections = RateLimitedLog(log)
        self._evictions = RateLimitedLog(log)

    def subscription(self) -> str:
        """The MQTT topic filter for this model."""
        return f"{self.prefix}/{self.only or '+'}/#"

    def ingest(self, topic_name: str, payload: bytes, rx_s: float) -> bool:
        """Apply one message received at ground time ``rx_s``; False if it was rejected."""
        where = topics.split_topic(self.prefix, topic_name)
        if where is None:
            return self._reject(None, topic_name, "", "not a telemetry topic", rx_s)
        vehicle, name = where
        if self.only is not None and vehicle != self.only:
            return False
        value, errors = decode_message(name, payload)
        plain = name in (topics.STATUS.name, topics.BRIDGE)  # bare words, no JSON header
        if not errors and not plain and value.get("vehicle") != vehicle:
            errors = [f"payload names vehicle {value.get('vehicle')!r}"]
        view = self.vehicles.get(vehicle)
        if errors:
            return self._reject(view, topic_name, name, "; ".join(errors[:3]), rx_s)
        if view is None:
            view = self._admit(vehicle, rx_s)
        self.version += 1
        view.version = self.version
        view.received[name] = view.received.get(name, 0) + 1
        view.last_rx_s = rx_s
        getattr(self, f"_on_{name}")(view, value, rx_s)
        return True

    def _reject(self, view: VehicleView | None, topic_name: str, name: str, why: str,
                rx_s: float) -> bool:
        """Count a rejected message against its vehicle, else the fleet; log it (rate-limited)."""
        why, topic_name = why[:REASON_CHARS], topic_name[:REASON_CHARS]
        if view is None:
            self.invalid += 1
            self.last_invalid = f"{topic_name}: {why}"
        else:
            view.invalid += 1
            view.last_invalid = f"{name}: {why}"
        self._rejections.warning(rx_s, "rejected %s: %s", topic_name, why)
        return False

    def _admit(self, vehicle: str, rx_s: float) -> VehicleView:
        """A view for a vehicle's first valid message; in a full fleet the vehicle heard least
        recently makes room (counted, logged): it is the one least likely still flying."""
        if len(self.vehicles) >= self.max_vehicles:
            gone = min(self.vehicles.values(), key=lambda v: v.last_rx_s)
            del self.vehicles[gone.vehicle]
            self.evicted += 1
            self._evictions.warning(rx_s, "fleet full (%d vehicles): %s, heard least recently, "
                                          "dropped for %s", self.max_vehicles,
                                    gone.vehicle[:REASON_CHARS], vehicle[:REASON_CHARS])
        view = self.vehicles[vehicle] = VehicleView(vehicle)
        return view

    def _on_state(self, view: VehicleView, state: dict[str, Any], rx_s: float) -> None:
        view.state = state
        view.last_state_rx_s = rx_s
        view.track.append((self.version, state["lat_deg"], state["lon_deg"]))

    def _on_fix(self, view: VehicleView, fix: dict[str, Any], rx_s: float) -> None:
        view.last_fix = fix
        if fix["ok"]:
            view.fixes_ok += 1
            if fix["lat_deg"] is not None and fix["lon_deg"] is not None:
                view.fixes.append((self.version, fix["lat_deg"], fix["lon_deg"]))
        else:
            view.fixes_rejected += 1
        if fix["t_s"] is not None:
            view.fix_times_s.append((fix["t_s"], fix["ok"]))

    def _on_health(self, view: VehicleView, health: dict[str, Any], rx_s: float) -> None:
        view.health = health

    def _on_events(self, view: VehicleView, event: dict[str, Any], rx_s: float) -> None:
        view.events.append(event)

    def _on_status(self, view: VehicleView, status: str, rx_s: float) -> None:
        view.status = status

    def _on_bridge(self, view: VehicleView, state: str, rx_s: float) -> None:
        view.bridge = "up" if state == "1" else "down"

    def recent_events(self, limit: int = 10) -> list[dict[str, Any]]:
        """The newest events of all vehicles, newest last (ordered by the vehicles' wall clock)."""
        merged = [e for v in self.vehicles.values() for e in v.events]
        return sorted(merged, key=lambda e: e["time_unix_s"])[-limit:]

    def snapshot(self, since: int, now_s: float) -> dict[str, Any]:
        """JSON for the web page: every vehicle's summary, and track/fix points newer than
        ``since`` (0 = all kept). The page passes back ``version`` to get only news."""
        out: dict[str, Any] = {"version": self.version, "invalid": self.invalid,
                               "last_invalid": self.last_invalid, "evicted": self.evicted,
                               "vehicles": {}}
        for vid, view in sorted(self.vehicles.items()):
            rate, ok_ratio = view.fix_rate_hz()
            out["vehicles"][vid] = {
                "status": view.link_status(),
                "age_s": round(now_s - view.last_rx_s, 2) if view.last_rx_s > -1e300 else None,
                "state": view.state,
                "health": view.health,
                "last_fix": view.last_fix,
                "fix_rate_hz": round(rate, 2),
                "fix_ok_ratio": round(ok_ratio, 3),
                "fixes_ok": view.fixes_ok,
                "fixes_rejected": view.fixes_rejected,
                "invalid": view.invalid,
                "events": list(view.events)[-5:],
                "track": [[lat, lon] for ver, lat, lon in view.track if ver > since],
                "fixes": [[lat, lon] for ver, lat, lon in view.fixes if ver > since],
            }
        return out
