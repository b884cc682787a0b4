"""Opening a pymavlink connection from a standard connection string, and MAVLink 2 signing."""

from __future__ import annotations

import time
from importlib.util import find_spec
from pathlib import Path

from companion.mavlink._pymavlink import mavutil
from companion.mavlink.udpin import UdpinConnection

NETWORK_SCHEMES = ("udpin", "udpout", "udp", "udpbcast", "tcp", "tcpin")
LISTENING_UDP_SCHEMES = ("udpin", "udp")  # pymavlink's ``udp:`` listens like ``udpin:``
SIGNING_EPOCH_UNIX_S = 1_420_070_400  # 2015-01-01T00:00:00Z, MAVLink 2 signing timestamp epoch


def check_connection_string(connect: str) -> None:
    """Raise ValueError unless ``connect`` is SCHEME:HOST:PORT or a serial device path."""
    scheme, _, rest = connect.partition(":")
    if scheme in NETWORK_SCHEMES:
        host, _, port = rest.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ValueError(f"connection string {connect!r}: expected {scheme}:HOST:PORT")
        return
    if not (connect.startswith("/") or connect.upper().startswith("COM")):
        raise ValueError(
            f"connection string {connect!r}: expected one of "
            f"{', '.join(s + ':HOST:PORT' for s in NETWORK_SCHEMES)} or a serial device path"
        )


def open_connection(
    connect: str, baud: int, source_system: int, source_component: int
) -> mavutil.mavfile:
    """A pymavlink connection (MAVLink 2, robust parsing: bad bytes become BAD_DATA); a
    listening UDP one answers a single peer (``UdpinConnection``)."""
    check_connection_string(connect)
    scheme, _, address = connect.partition(":")
    if scheme in LISTENING_UDP_SCHEMES:
        return UdpinConnection(address, source_system, source_component)
    if scheme not in NETWORK_SCHEMES and find_spec("serial") is None:
        raise RuntimeError(f"{connect}: serial devices need the pyserial package")
    conn = mavutil.mavlink_connection(
        connect,
        baud=baud,
        source_system=source_system,
        source_component=source_component,
        robust_parsing=True,
        retries=0,  # one attempt: the link's own loop retries without blocking for long
    )
    if hasattr(conn, "handle_eof"):
        # pymavlink's TCP socket prints and returns b"" forever once the peer has gone; raise
        # instead so the link closes it and reconnects.
        conn.handle_eof = conn.handle_disconnect = _peer_closed
    return conn


def _peer_closed() -> None:
    raise ConnectionResetError("peer closed the stream connection")


def is_datagram(connect: str) -> bool:
    """UDP needs no reconnection: the socket stays and a restarted peer is learned anew."""
    return connect.partition(":")[0] in ("udpin", "udpout", "udp", "udpbcast")


def read_signing_key(path: str | Path) -> bytes:
    """A 32-byte MAVLink 2 signing key from a file: 32 raw bytes or 64 hex digits."""
    data = Path(path).read_bytes()
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    if len(data) == 32:
        return data
    raise ValueError(f"{path}: a signing key is 32 raw bytes or 64 hex digits, got {len(data)} B")


def setup_signing(conn: mavutil.mavfile, key: bytes, link_id: int = 0) -> None:
    """Sign outgoing messages and reject unsigned or badly signed incoming ones.

    The initial timestamp is the current time in 10 µs units since 2015 (MAVLink 2 signing).
    """
    if len(key) != 32:
        raise ValueError("a MAVLink 2 signing key is 32 bytes")
    stamp = int((time.time() - SIGNING_EPOCH_UNIX_S) * 1e5)
    conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=None,
                       initial_timestamp=stamp, link_id=link_id)
