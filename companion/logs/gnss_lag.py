"""When a logged GNSS fix was measured: the receiver's latency, as the autopilot budgets it.

An ArduPilot DataFlash GPS message is stamped when the autopilot received the fix, which the
receiver measured earlier: its navigation solution, its serial output and the transfer take
0.1-0.2 s. ArduPilot's own EKF fuses each fix that much in the past (``AP_GPS::get_lag``): the
``GPS_DELAY_MS`` parameter when it is set, else the driver's figure, 0.12 s for a u-blox 7 or
later ("based on flight logs the 7 and 8 series seem to produce about 120ms lag",
``AP_GPS_UBLOX::get_lag``), 0.22 s for an older or undetected u-blox, 0.2 s for the other
drivers (``AP_GPS_Backend::get_lag``). A replay that fused the fix at its log stamp would
take a 5 m/s flight's position 0.6-1 m ahead of where it was, and during every acceleration
read the lag as an INS velocity error, which is what dead reckoning then carries on with.
PX4's EKF2 does the same with ``EKF2_GPS_DELAY`` (110 ms unless set) on the fix's ULog
timestamp.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping

# the delay parameter of receiver instance 0 and 1 (4.x names, then the 4.6 and later names)
DELAY_PARAMS = {0: ("GPS_DELAY_MS", "GPS1_DELAY_MS"), 1: ("GPS_DELAY_MS2", "GPS2_DELAY_MS")}
# "u-blox 1 HW: 00080000 SW: ...": the receiver's hardware version; its high half is the
# generation (0004 u-blox 5/6, 0007 u-blox 7, 0008 M8, 000A M10, 0019 M9/F9)
UBLOX_HW = re.compile(r"u-blox (\d) HW: ([0-9A-Fa-f]{4})[0-9A-Fa-f]{4}")
RECEIVER = re.compile(r"\b(?:GPS|u-blox) (\d)\b")  # "GPS 1: detected as u-blox at 230400 baud"
UBLOX_7_AND_LATER_LAG_S = 0.12
UBLOX_OLDER_LAG_S = 0.22
DRIVER_DEFAULT_LAG_S = 0.2
PX4_DELAY_PARAM = "EKF2_GPS_DELAY"
PX4_DEFAULT_DELAY_MS = 110.0


def receiver_lag_s(params: Mapping[str, float], texts: Iterable[str],
                   instance: int) -> tuple[float, str]:
    """(lag s, where it came from) of receiver ``instance`` (0-based) from the log's
    parameters and its text messages (MSG), by ArduPilot's rules above."""
    for name in DELAY_PARAMS.get(instance, ()):
        if params.get(name, 0.0) > 0.0:
            return params[name] * 1e-3, f"{name} {params[name]:g}"
    ublox = False
    for text in texts:
        if (m := UBLOX_HW.search(text)) is not None and int(m.group(1)) == instance + 1:
            generation = int(m.group(2), 16)
            if generation >= 7:
                return UBLOX_7_AND_LATER_LAG_S, f"u-blox hardware {m.group(2)}"
            return UBLOX_OLDER_LAG_S, f"u-blox hardware {m.group(2)}"
        named = RECEIVER.search(text)
        ublox = ublox or ("u-blox" in text and named is not None
                          and int(named.group(1)) == instance + 1)
    if ublox:
        return UBLOX_OLDER_LAG_S, "u-blox of unreported generation"
    return DRIVER_DEFAULT_LAG_S, "the driver default"


def px4_lag_s(params: Mapping[str, float]) -> tuple[float, str]:
    """(lag s, where it came from) of a PX4 log's receiver: EKF2's own GNSS delay."""
    if (delay_ms := params.get(PX4_DELAY_PARAM)) is not None:
        return float(delay_ms) * 1e-3, f"{PX4_DELAY_PARAM} {delay_ms:g}"
    return PX4_DEFAULT_DELAY_MS * 1e-3, f"{PX4_DELAY_PARAM} unset: PX4's default"
