"""MAVLink I/O with the autopilot: the async link, decoders, time sync and output encoders.

The service uses ``MavlinkLink`` (inputs, events, HEARTBEAT, stream requests) and
``AutopilotOutput`` (the navigation solution and health messages); see docs/mavlink.md.
"""

from companion.mavlink.decode import AutopilotAttitude, GlobalOrigin
from companion.mavlink.link import (
    LinkClosed,
    LinkEvent,
    LinkItem,
    MavlinkLink,
)
from companion.mavlink.options import LinkOptions
from companion.mavlink.output import AutopilotOutput, VpeEncoder

__all__ = [
    "AutopilotAttitude",
    "AutopilotOutput",
    "GlobalOrigin",
    "LinkClosed",
    "LinkEvent",
    "LinkItem",
    "LinkOptions",
    "MavlinkLink",
    "VpeEncoder",
]
