"""The short flight the SITL tests fly: takeoff, one leg, landing, scored against truth."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from companion.loopback.gcs import Gcs
from companion.nav.earth import horizontal_distance_m, offset_geodetic


@dataclass
class Flight:
    """What ``fly_leg`` measured."""

    rms_m: float
    p95_m: float  # the latest truth and estimate pair up to one stream period apart
    max_m: float
    samples: int
    landing_error_m: float  # truth at touchdown from the planned landing point

    def __str__(self) -> str:
        return (f"estimate vs truth {self.rms_m:.2f} m RMS, 95 % {self.p95_m:.2f} m, max "
                f"{self.max_m:.2f} m over {self.samples} samples; landed "
                f"{self.landing_error_m:.2f} m from the planned point")


def fly_leg(gcs: Gcs, takeoff: Callable[[float], None], leg_ne_m: tuple[float, float],
            alt_m: float = 10.0) -> Flight:
    """Arm, ``takeoff(home_amsl_m)`` to ``alt_m``, fly ``leg_ne_m`` from launch, land there;
    the autopilot's error against truth is recorded from arming to touchdown."""
    lat0, lon0 = gcs.track.truth
    gcs.recording = True
    gcs.arm()
    home_amsl_m = gcs.get("GLOBAL_POSITION_INT").alt * 1e-3
    takeoff(home_amsl_m)
    gcs.wait(f"{alt_m:g} m up", lambda: gcs.track.estimate[2] > alt_m - 1.5, 40.0)
    lat, lon, _ = offset_geodetic(math.radians(lat0), math.radians(lon0), 0.0, (*leg_ne_m, 0.0))
    target = (math.degrees(lat), math.degrees(lon))
    gcs.goto(*target, home_amsl_m + alt_m)
    gcs.wait("the end of the leg",
             lambda: horizontal_distance_m(*gcs.track.truth, *target) < 2.0, 40.0)
    gcs.land()
    gcs.wait("touchdown", lambda: gcs.track.estimate[2] < 0.5, 40.0)
    gcs.recording = False
    errors = gcs.track.errors_m
    assert errors, "no estimate against truth was recorded"
    return Flight(gcs.track.rms_m(), float(np.percentile(errors, 95)), max(errors), len(errors),
                  horizontal_distance_m(*gcs.track.truth, *target))
