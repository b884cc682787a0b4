"""The rate of a log's boot clock measured against GNSS time, so a clock that runs wrong is seen.

An autopilot stamps its messages with its own boot clock; its GNSS messages also carry the
receiver's GPS time of week, an atomic clock. A crystal is good to 100 ppm, so the two agree to
1e-4. Some boards' boot clocks do not: the Erle PXF logs of 2014 (ArduCopter 3.3-dev, Linux HAL
on a BeagleBone) count 12 boot seconds for every 13 GPS seconds, so at face value every rate in
the log (IMU, GNSS, the integration step) is 8.3 % off and an INS integrated on that clock runs
away from a healthy receiver. The rate is the least-squares slope of boot time against GPS time
over the 3-D fixes; it is trusted only with enough fixes, span and a small residual, and used
only when it differs from 1 by more than any crystal could.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_FIXES = 50
MIN_SPAN_S = 20.0  # of GPS time
MAX_RESIDUAL_S = 0.1  # 95th percentile of |boot - fitted|: the message's logging latency
MIN_DEVIATION = 1e-3  # 1000 ppm: ten times what a crystal oscillator is allowed


@dataclass(frozen=True, slots=True)
class BootClock:
    """Boot seconds per GPS second (1.0 when the boot clock is taken as it is)."""

    boot_per_gps: float = 1.0

    def gps_seconds(self, boot_s: float) -> float:
        """A boot time (s) on a time axis ticking at GPS seconds (same origin)."""
        return boot_s / self.boot_per_gps


def measure_boot_clock(boot_s: np.ndarray, gps_s: np.ndarray) -> BootClock | None:
    """The boot clock's rate against GPS time from paired stamps of the same fixes, or None when
    the pairs cannot tell (too few, too short, or not on one straight line: a GPS time that
    jumps, or a receiver without time)."""
    boot_s = np.asarray(boot_s, dtype=float)
    gps_s = np.asarray(gps_s, dtype=float)
    good = np.isfinite(boot_s) & np.isfinite(gps_s)
    boot_s, gps_s = boot_s[good], gps_s[good]
    if len(boot_s) < MIN_FIXES or np.ptp(gps_s) < MIN_SPAN_S:
        return None
    slope, offset = np.polyfit(gps_s - gps_s[0], boot_s - boot_s[0], 1)
    residual = boot_s - boot_s[0] - (slope * (gps_s - gps_s[0]) + offset)
    if slope <= 0 or np.percentile(np.abs(residual), 95) > MAX_RESIDUAL_S:
        return None
    return BootClock(float(slope))


def needs_rescale(clock: BootClock) -> bool:
    """Whether the boot clock is off by more than any crystal could be."""
    return abs(clock.boot_per_gps - 1.0) > MIN_DEVIATION
