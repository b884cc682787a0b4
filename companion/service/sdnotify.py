"""systemd's sd_notify protocol without libsystemd: one datagram to ``$NOTIFY_SOCKET``.

The unit is ``Type=notify`` with ``WatchdogSec=``: the service says ``READY=1`` once the
autopilot link is up, sends ``WATCHDOG=1`` only while the pipeline is healthy (so a wedged
pipeline gets restarted), and ``STOPPING=1`` on shutdown. Outside systemd every call is a
no-op returning False, so the same code runs from a terminal. Protocol: sd_notify(3).
"""

from __future__ import annotations

import asyncio
import os
import socket
from collections.abc import Callable


def notify(*assignments: str) -> bool:
    """Send ``"KEY=VALUE"`` lines in one datagram; False when not run under systemd."""
    address = os.environ.get("NOTIFY_SOCKET", "")
    if not address or address[0] not in "/@":
        return False
    if address[0] == "@":  # abstract namespace: a leading NUL byte instead of '@'
        address = "\0" + address[1:]
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
        try:
            sock.sendto("\n".join(assignments).encode(), address)
        except OSError:
            return False
    return True


def ready(status: str = "") -> bool:
    """Start-up finished (``Type=notify`` units are "active" from here)."""
    return notify("READY=1", *([f"STATUS={status}"] if status else []))


def watchdog() -> bool:
    """Reset the watchdog timer; call only while the pipeline is healthy."""
    return notify("WATCHDOG=1")


def status(text: str) -> bool:
    """A one-line status shown by ``systemctl status``."""
    return notify(f"STATUS={text.splitlines()[0] if text else ''}")


def stopping() -> bool:
    """Shutdown has begun."""
    return notify("STOPPING=1")


def watchdog_interval_s() -> float | None:
    """How often to ping: half of ``$WATCHDOG_USEC`` (sd_watchdog_enabled(3)), None if off.

    ``$WATCHDOG_PID``, when set, must be our pid: the variables may be inherited by a child.
    """
    pid = os.environ.get("WATCHDOG_PID")
    if pid and pid != str(os.getpid()):
        return None
    try:
        usec = int(os.environ.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    return usec / 2e6 if usec > 0 else None


async def watchdog_loop(healthy: Callable[[], bool]) -> None:
    """Ping every ``watchdog_interval_s()`` while ``healthy()``; returns at once if the unit
    has no watchdog. Run it as a task of the service; a missed ping is systemd's cue to
    restart, so ``healthy`` should mean "the loop runs and IMU samples flow", not "GNSS good"."""
    interval_s = watchdog_interval_s()
    if interval_s is None:
        return
    while True:
        if healthy():
            watchdog()
        await asyncio.sleep(interval_s)
