"""A GNSS spoofer on companion's link to PX4 SIH: a UDP relay that shifts GPS_RAW_INT.

PX4 SIH (main of 2026-03) cannot spoof its simulated receiver: MAV_CMD_INJECT_FAILURE for GPS
is neither acknowledged nor acted on under SIH, its GPS simulator has no offset parameter, and
it ignores GNSS over MAVLink (HIL_GPS, GPS_INPUT) while its own receiver runs (docs/sitl.md).
The closest honest attack is on what companion hears: the relay sits between PX4's onboard
link and the service and moves the receiver's reported position by ``offset_ne_m``, as a
spoofer pulling the receiver off would, and passes every other byte through both ways. EKF2's
own GNSS stays true, so on PX4 the spoof tests companion's verdict and its switch, not EKF2's
exposure.
"""

from __future__ import annotations

import contextlib
import math
import select
import socket
import threading

from companion.mavlink._pymavlink import mavlink
from companion.nav.earth import offset_geodetic

POLL_S = 0.1


def shifted_latlon_e7(lat_e7: int, lon_e7: int, north_m: float, east_m: float) -> tuple[int, int]:
    """A position in degE7 moved ``north_m``/``east_m`` on the ellipsoid."""
    lat, lon, _ = offset_geodetic(math.radians(lat_e7 * 1e-7), math.radians(lon_e7 * 1e-7), 0.0,
                                  (north_m, east_m, 0.0))
    return round(math.degrees(lat) * 1e7), round(math.degrees(lon) * 1e7)


class GpsShifter:
    """Rewrites the GPS_RAW_INT frames of a datagram; everything else is passed as it came."""

    def __init__(self) -> None:
        self.offset_ne_m = (0.0, 0.0)
        self.rewritten = 0
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self._packer = mavlink.MAVLink(None)

    def datagram(self, data: bytes) -> bytes:
        north_m, east_m = self.offset_ne_m
        if north_m == 0.0 and east_m == 0.0:
            return data
        msgs = self._parser.parse_buffer(data) or []
        if not any(m.get_type() == "GPS_RAW_INT" for m in msgs):
            return data
        out = bytearray()
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                continue
            if msg.get_type() == "GPS_RAW_INT" and msg.fix_type >= 2:
                msg.lat, msg.lon = shifted_latlon_e7(msg.lat, msg.lon, north_m, east_m)
                self._packer.srcSystem = msg.get_srcSystem()
                self._packer.srcComponent = msg.get_srcComponent()
                self._packer.seq = msg.get_seq()
                out += msg.pack(self._packer)
                self.rewritten += 1
            else:
                out += msg.get_msgbuf()
        return bytes(out)


class SpoofingRelay:
    """Listens where PX4's onboard link sends (``autopilot_port``), forwards to the service's
    ``udpin`` port and back to PX4; closed by ``close``."""

    def __init__(self, autopilot_port: int, service_port: int) -> None:
        self.shifter = GpsShifter()
        self._ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._ap.bind(("127.0.0.1", autopilot_port))
        self._svc = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._svc.bind(("127.0.0.1", 0))
        self._service = ("127.0.0.1", service_port)
        self._px4: tuple[str, int] | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="gnss-spoofer", daemon=True)
        self._thread.start()

    def offset(self, north_m: float, east_m: float) -> None:
        self.shifter.offset_ne_m = (north_m, east_m)

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self._ap, self._svc], [], [], POLL_S)
            for sock in ready:
                with contextlib.suppress(ConnectionRefusedError):  # the service not up yet
                    data, addr = sock.recvfrom(65536)
                    if sock is self._ap:
                        self._px4 = addr
                        self._svc.sendto(self.shifter.datagram(data), self._service)
                    elif self._px4 is not None:
                        self._ap.sendto(data, self._px4)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        for sock in (self._ap, self._svc):
            with contextlib.suppress(OSError):
                sock.close()
