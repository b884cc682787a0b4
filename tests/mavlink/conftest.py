"""Fixtures for MAVLink tests: free UDP ports on 127.0.0.1 and a raw MAVLink 2 encoder."""

from __future__ import annotations

import pytest

from companion.loopback.autopilot import free_udp_port
from companion.mavlink._pymavlink import mavlink


@pytest.fixture
def udp_port() -> int:
    return free_udp_port()


class _Null:
    def write(self, data: bytes) -> None:
        pass


@pytest.fixture
def encoder():
    """A MAVLink 2 packer as system 1 / component 1 (an autopilot); ``pack(msg) -> bytes``."""
    mav = mavlink.MAVLink(_Null(), srcSystem=1, srcComponent=1)
    mav.WIRE_PROTOCOL_VERSION = "2.0"
    return lambda msg: msg.pack(mav)
