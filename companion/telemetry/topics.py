"""The telemetry topics, their QoS and retain flags, and the schema each payload follows.

One table, read by the publisher, the ground monitor and the docs, so the wire contract lives
in one place (docs/telemetry.md explains the choices).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class TopicSpec:
    """One topic below ``<prefix>/<vehicle>/``."""

    name: str
    qos: int
    retain: bool
    schema: str  # the ``schema`` field of its JSON payloads (status carries a plain string)


# state/fix: QoS 0, a lost sample is replaced by the next one 0.2 s later; events: QoS 1, each
# one matters once; health/status: QoS 1 and retained, so a monitor started later sees them.
STATE = TopicSpec("state", qos=0, retain=False, schema="companion/state/1")
FIX = TopicSpec("fix", qos=0, retain=False, schema="companion/fix/1")
HEALTH = TopicSpec("health", qos=1, retain=True, schema="companion/health/1")
EVENTS = TopicSpec("events", qos=1, retain=False, schema="companion/event/1")
STATUS = TopicSpec("status", qos=1, retain=True, schema="companion/status/1")
TOPICS: dict[str, TopicSpec] = {t.name: t for t in (STATE, FIX, HEALTH, EVENTS, STATUS)}

# Written by a Mosquitto bridge, not by companion: with ``notification_topic
# <prefix>/<vehicle>/bridge`` the ground broker holds "1" while the vehicle's bridge is up and
# "0" (the bridge's Last Will, retained) once the radio link drops (docs/fleet.md).
BRIDGE = "bridge"

# The largest payload either side handles: the publisher refuses to send more, the monitor to
# parse more. A state is about 450 bytes; the bound only keeps a hostile message cheap to drop.
MAX_PAYLOAD_BYTES = 64 * 1024

STATUS_ONLINE = b"online"
STATUS_OFFLINE = b"offline"

# The vocabulary of the events topic (mirrored in schemas/event.json; a test keeps them equal).
EVENT_KINDS = (
    "started",
    "stopping",
    "gnss_lost",
    "gnss_restored",
    "spoofing_suspected",
    "spoofing_cleared",
    "source_switched",
    "link_lost",
    "link_restored",
    "vision_lost",
    "vision_restored",
    "filter_reset",
    "filter_diverged",
    "recording_started",
    "recording_stopped",
)
SEVERITIES = ("info", "warning", "critical")


def topic(prefix: str, vehicle: str, spec: TopicSpec) -> str:
    """The full topic name ``<prefix>/<vehicle>/<name>``."""
    return f"{prefix}/{vehicle}/{spec.name}"


def split_topic(prefix: str, name: str) -> tuple[str, str] | None:
    """``(vehicle, topic name)`` for a topic under ``<prefix>/+/``, else None."""
    head = prefix + "/"
    if not name.startswith(head):
        return None
    rest = name[len(head):].split("/")
    if len(rest) != 2 or not rest[0] or (rest[1] not in TOPICS and rest[1] != BRIDGE):
        return None
    return rest[0], rest[1]
