"""The one place pymavlink is imported, so MAVLink 2 is selected before its first import.

pymavlink picks its wire protocol from the ``MAVLINK20`` environment variable at import time;
without it the MAVLink 2 extension fields (``covariance``, ``reset_counter``) cannot be sent.
"""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil

mavlink = mavutil.mavlink

# MAV_RESULT values of common.xml newer than this pymavlink (which calls 9 its ENUM_END)
MAV_RESULT_CANCELLED = 6
MAV_RESULT_COMMAND_UNSUPPORTED_MAV_FRAME = 9  # PX4's answer to a COMMAND_INT frame it refuses
NEWER_RESULT_NAMES = {
    MAV_RESULT_CANCELLED: "MAV_RESULT_CANCELLED",
    MAV_RESULT_COMMAND_UNSUPPORTED_MAV_FRAME: "MAV_RESULT_COMMAND_UNSUPPORTED_MAV_FRAME",
}


def result_name(result: int) -> str:
    """A MAV_RESULT's name, also for the values this pymavlink does not know."""
    if result in NEWER_RESULT_NAMES:
        return NEWER_RESULT_NAMES[result]
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name if entry else str(result)


__all__ = ["MAV_RESULT_COMMAND_UNSUPPORTED_MAV_FRAME", "mavlink", "mavutil", "result_name"]
