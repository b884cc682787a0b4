"""The one place pymavlink is imported, so MAVLink 2 is selected before its first import.

pymavlink picks its wire protocol from the ``MAVLINK20`` environment variable at import time;
without it the MAVLink 2 extension fields (``covariance``, ``reset_counter``) cannot be sent.
"""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil

mavlink = mavutil.mavlink

__all__ = ["mavlink", "mavutil"]
