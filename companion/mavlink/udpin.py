"""A listening UDP link (``udpin:``) that answers the autopilot only.

pymavlink's listening socket sends every outgoing message to every address that ever sent it
a datagram, so a stray sender on the port receives our positions, and with signing on even an
unsigned one does (issue 13: 3 305 datagrams to a stray sender). Here replies go to one peer:
the address the autopilot's own HEARTBEATs come from (``PeerLock``), and each received message
carries the address of its datagram so the link can drop the others'. A MAVLink packet never
spans datagrams, so a datagram's incomplete tail is dropped rather than completed by the next
sender's bytes.
"""

from __future__ import annotations

import errno
import math
from collections import deque

from companion.mavlink._pymavlink import mavlink, mavutil

Address = tuple[str, int]


class PeerLock:
    """Which address is the autopilot's.

    The first address an autopilot HEARTBEAT comes from is locked. Another address takes over
    only with evidence of a restarted or moved autopilot: the locked one silent for
    ``relock_s`` and ``relock_heartbeats`` autopilot HEARTBEATs in a row from the new one.
    """

    def __init__(self, relock_s: float, relock_heartbeats: int = 2) -> None:
        self.relock_s = relock_s
        self.relock_heartbeats = relock_heartbeats
        self.address: Address | None = None
        self._last_seen_s = -math.inf
        self._candidate: Address | None = None
        self._candidate_count = 0

    def accepts(self, address: Address, autopilot_heartbeat: bool, now_s: float) -> bool:
        """True if a message from ``address`` is the autopilot's (locking or re-locking on it)."""
        if address == self.address:
            self._last_seen_s = now_s
            self._candidate = None
            return True
        if not autopilot_heartbeat:
            return False
        if self.address is not None and now_s - self._last_seen_s < self.relock_s:
            return False
        if address != self._candidate:
            self._candidate, self._candidate_count = address, 0
        self._candidate_count += 1
        if self.address is not None and self._candidate_count < self.relock_heartbeats:
            return False
        self.address, self._last_seen_s, self._candidate = address, now_s, None
        return True


class UdpinConnection(mavutil.mavudp):
    """pymavlink's listening UDP connection, sending to ``peer`` only (nothing until set) and
    telling the address of each message it returns (``rx_address``)."""

    def __init__(self, device: str, source_system: int, source_component: int) -> None:
        super().__init__(device, input=True, source_system=source_system,
                         source_component=source_component)
        self.peer: Address | None = None
        self.rx_address: Address | None = None
        self.unaddressed = 0  # messages not sent because no peer is locked yet
        self.partial_datagrams = 0
        self._pending: deque[tuple[object, Address]] = deque()

    def _recvfrom(self) -> tuple[bytes, Address | None]:
        try:
            return self.port.recvfrom(mavutil.UDP_MAX_PACKET_LEN)
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED):
                return b"", None
            raise

    def recv_msg(self) -> object | None:
        """The next message, ``rx_address`` its sender; None when no datagram is waiting."""
        if not self._pending:
            data, address = self._recvfrom()
            if not data:
                return None
            if self.first_byte:
                self.auto_mavlink_version(data)
            for msg in self.mav.parse_buffer(data) or ():
                self._pending.append((msg, address))
            if self.mav.buf_len():
                self.partial_datagrams += 1
                self.mav.buf, self.mav.buf_index = bytearray(), 0
                self.mav.expected_length = mavlink.HEADER_LEN_V1 + 2
            if not self._pending:
                return None
        msg, self.rx_address = self._pending.popleft()
        self.post_message(msg)
        return msg

    def write(self, buf: bytes) -> None:
        """To the locked peer only; an OSError reaches the link, which counts it."""
        if self.peer is None:
            self.unaddressed += 1
            return
        self.port.sendto(buf, self.peer)
