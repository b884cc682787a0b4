"""Fixtures for MAVLink tests: free UDP ports on 127.0.0.1 and a raw MAVLink 2 encoder."""

from __future__ import annotations

import socket

import pytest

from companion.mavlink._pymavlink import mavlink


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def udp_port() -> int:
    return _free_udp_port()


class _Null:
    def write(self, data: bytes) -> None:
        pass


@pytest.fixture
def encoder():
    """A MAVLink 2 packer as system 1 / component 1 (an autopilot); ``pack(msg) -> bytes``."""
    mav = mavlink.MAVLink(_Null(), srcSystem=1, srcComponent=1)
    mav.WIRE_PROTOCOL_VERSION = "2.0"
    return lambda msg: msg.pack(mav)
