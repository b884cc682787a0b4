"""Whether a reported EKF origin (GPS_GLOBAL_ORIGIN) is taken.

Every local position we send is relative to the autopilot's origin, so a wrong origin moves the
whole output: a forged origin at 0,0 made the autopilot decode our positions to latitude 94°
(issue 13). An origin is taken only if

* it is not 0,0 (the "no origin" marker of a zeroed message), and range checks passed in
  ``decode_global_origin``;
* it lies within ``max_distance_m`` of where the vehicle is (the latest GNSS fix or the
  service's own solution); with neither known it is not judged and waits (the link asks again);
* once an origin is held, a different one is reported ``confirmations`` times in a row with
  none of the held one in between, over at least ``confirm_s`` (the link asks the autopilot
  as soon as a change appears, so the real autopilot's answer interrupts a forged run).

Pure logic: positions and times are passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from companion.mavlink import apgeo
from companion.mavlink.decode import GlobalOrigin, Rejected

# an EKF origin further than this from the vehicle is implausible; as far, the output refuses
# to encode a position (a multicopter flies far less; long-range users raise it)
MAX_ORIGIN_DISTANCE_M = 100_000.0


@dataclass(frozen=True, slots=True)
class OriginRules:
    max_distance_m: float = MAX_ORIGIN_DISTANCE_M
    confirmations: int = 3
    confirm_s: float = 1.0


def horizontal_distance_m(origin: GlobalOrigin, lat_deg: float, lon_deg: float) -> float:
    """Distance from the origin in ArduPilot's spherical convention (``apgeo``)."""
    ned_m = apgeo.ned_from_geodetic(origin.lat_deg, origin.lon_deg, 0.0, lat_deg, lon_deg, 0.0)
    return math.hypot(float(ned_m[0]), float(ned_m[1]))


class OriginGate:
    """Decides on each reported origin; ``position`` is where the vehicle is now."""

    def __init__(self, rules: OriginRules = OriginRules()) -> None:
        self.rules = rules
        self.position: tuple[float, float] | None = None  # (lat, lon) deg
        self._candidate: GlobalOrigin | None = None
        self._candidate_since_s = 0.0
        self._candidate_count = 0

    @property
    def changing(self) -> bool:
        """A different origin was reported and is not yet confirmed."""
        return self._candidate is not None

    def take(self, reported: GlobalOrigin, held: GlobalOrigin | None, now_s: float) -> bool:
        """True if ``reported`` becomes the origin (False if it is the held one); raises
        ``Rejected`` (reason = counter key) when it must not be used."""
        if reported == held:
            self._candidate = None
            return False
        if reported.lat_deg == 0.0 and reported.lon_deg == 0.0:
            raise Rejected("origin_null_island", "lat=lon=0")
        if self.position is None:
            raise Rejected("origin_unverified", "no GNSS fix or solution to check it against")
        distance_m = horizontal_distance_m(reported, *self.position)
        if distance_m > self.rules.max_distance_m:
            raise Rejected("origin_implausible", f"{distance_m / 1000.0:.1f} km from the vehicle")
        if held is None:
            return True
        if reported != self._candidate:
            self._candidate, self._candidate_since_s, self._candidate_count = reported, now_s, 0
        self._candidate_count += 1
        if (self._candidate_count < self.rules.confirmations
                or now_s - self._candidate_since_s < self.rules.confirm_s):
            raise Rejected("origin_change_unconfirmed",
                           f"{self._candidate_count} of {self.rules.confirmations} reports")
        self._candidate = None
        return True

    def forget(self) -> None:
        """The autopilot rebooted: its next origin is a first one again."""
        self._candidate = None
