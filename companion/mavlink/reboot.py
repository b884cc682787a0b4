"""Autopilot reboot detection from its time since boot, on consistent evidence only.

Unsigned MAVLink cannot tell a forged frame that carries the autopilot's ids from a real one,
so one low boot time must not reset the navigation (issue 13: forged stamps caused 1 443
resets in 20 s). A reboot is declared only when

* ``samples`` consecutive current-time stamps (IMU, ATTITUDE, SYSTEM_TIME, PX4's TIMESYNC
  request) lie more than ``threshold_s`` below the latest accepted one, with no stamp of the
  old timeline between them (the real autopilot, still running, interleaves its own);
* they form one timeline, never going back (its rate is not bounded: SITL's clock may run
  several times faster than ours with ``--speedup``);
* they span at least ``confirm_s`` of arrival time and an autopilot HEARTBEAT arrived
  during them (a rebooted autopilot heart-beats on its new timeline);
* the previous reboot is at least ``holdoff_s`` old (a real boot takes seconds).

A stamp ahead of the latest by more than its arrival allows is rejected as well: taken, it
would make every real stamp after it look low. Pure logic, no clock: times are passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from companion.mavlink.decode import Rejected


@dataclass(slots=True)
class _Candidate:
    """A run of low stamps that may be the rebooted autopilot's new timeline."""

    first_arrival_s: float
    last_boot_s: float
    count: int = 1


@dataclass(frozen=True, slots=True)
class RebootRules:
    """The evidence a reboot needs (see the module docstring)."""

    threshold_s: float = 1.0
    samples: int = 5
    confirm_s: float = 0.5
    holdoff_s: float = 5.0
    max_skew: float = 0.5  # autopilot clock rate error tolerated (SITL ran up to 13 % fast)


def allowed_advance_s(arrival_advance_s: float, rules: RebootRules) -> float:
    """Most a boot clock may advance over ``arrival_advance_s`` of our clock: the skew
    tolerance plus ``threshold_s`` for transport delays."""
    return max(arrival_advance_s, 0.0) * (1.0 + rules.max_skew) + rules.threshold_s


class RebootDetector:
    """Classifies each current-time stamp as on the timeline, rejected, or a proven reboot."""

    def __init__(self, rules: RebootRules = RebootRules()) -> None:
        self.rules = rules
        self.latest_boot_s: float | None = None
        self._latest_arrival_s = 0.0
        self._last_heartbeat_s = -math.inf
        self._last_reboot_s = -math.inf
        self._candidate: _Candidate | None = None

    def heartbeat(self, arrival_s: float) -> None:
        """An autopilot HEARTBEAT arrived (evidence that a candidate timeline is alive)."""
        self._last_heartbeat_s = arrival_s

    def may_reboot(self, arrival_s: float) -> bool:
        """False within ``holdoff_s`` of the previous reboot."""
        return arrival_s - self._last_reboot_s >= self.rules.holdoff_s

    def rebooted(self, arrival_s: float) -> None:
        """A reboot was declared (here or by TIMESYNC): start the hold-off, forget the timeline."""
        self._last_reboot_s = arrival_s
        self.latest_boot_s = None
        self._candidate = None

    def observe(self, time_boot_s: float, arrival_s: float) -> bool:
        """True if the stamp proves a reboot (it starts the new timeline; the caller resets what
        depends on the old one), False if it is on the timeline; raises ``Rejected`` for a stamp
        whose message must be dropped (``boot_time_jump``, ``boot_time_low``,
        ``reboot_held_off``)."""
        latest = self.latest_boot_s
        if latest is None or time_boot_s >= latest - self.rules.threshold_s:
            self._candidate = None  # the old timeline is alive
            if latest is not None and time_boot_s - latest > allowed_advance_s(
                    arrival_s - self._latest_arrival_s, self.rules):
                raise Rejected("boot_time_jump", f"time since boot jumped to {time_boot_s:.3f} s")
            if latest is None or time_boot_s > latest:
                self._take(time_boot_s, arrival_s)
            return False
        self._extend_candidate(time_boot_s, arrival_s)
        c = self._candidate
        proven = (
            c.count >= self.rules.samples
            and arrival_s - c.first_arrival_s >= self.rules.confirm_s
            and self._last_heartbeat_s >= c.first_arrival_s
        )
        if not proven:
            raise Rejected("boot_time_low", f"time since boot went back to {time_boot_s:.3f} s, "
                           f"{c.count} stamp(s) on that timeline")
        if not self.may_reboot(arrival_s):
            raise Rejected("reboot_held_off", f"another reboot within {self.rules.holdoff_s} s")
        self.rebooted(arrival_s)
        self._take(time_boot_s, arrival_s)
        return True

    def _take(self, time_boot_s: float, arrival_s: float) -> None:
        self.latest_boot_s = time_boot_s
        self._latest_arrival_s = arrival_s

    def _extend_candidate(self, time_boot_s: float, arrival_s: float) -> None:
        c = self._candidate
        if c is not None and time_boot_s >= c.last_boot_s:
            c.last_boot_s = time_boot_s
            c.count += 1
        else:
            self._candidate = _Candidate(arrival_s, time_boot_s)
