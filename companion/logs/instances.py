"""Choosing one sensor instance when a log holds several (IMU/IMU2/IMU3, GPS/GPS2, ULog multi_id).

Autopilots log every IMU and receiver; the filter takes one stream of each. The choice is the
healthiest by evidence in the log, in this order: a full-rate stream (an instance logged at half
the rate of the best is not a candidate), then the autopilot's own health flags, then its error
counters, then (for GNSS) the fraction of 3-D fixes and the satellites used; ties go to the
lowest instance, the autopilot's primary. The reason is returned so the reader can say it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from companion.types import GnssFix

MIN_RATE_FRACTION = 0.5  # of the best instance's sample count


@dataclass(frozen=True, slots=True)
class ImuHealth:
    """What a log says about one IMU instance."""

    samples: int
    healthy_fraction: float = 1.0  # samples with the gyro and accel health flags set
    errors: int = 0  # growth of the autopilot's gyro + accel error counters over the log


def _full_rate(counts: dict[int, int]) -> list[int]:
    best = max(counts.values())
    return sorted(i for i, n in counts.items() if n >= MIN_RATE_FRACTION * best)


def choose_imu(health: dict[int, ImuHealth]) -> tuple[int, str]:
    """(instance, why) of the healthiest IMU; ``health`` must not be empty."""
    candidates = _full_rate({i: h.samples for i, h in health.items()})
    best = min(candidates, key=lambda i: (-health[i].healthy_fraction, health[i].errors, i))
    if len(health) == 1:
        return best, f"IMU instance {best} (the only one)"
    detail = ", ".join(f"{i}: {h.samples} samples, {100 * h.healthy_fraction:.0f} % healthy, "
                       f"{h.errors} errors" for i, h in sorted(health.items()))
    return best, f"IMU instance {best}, the healthiest of {len(health)} ({detail})"


def gnss_score(fixes: Sequence[GnssFix]) -> tuple[float, float, float]:
    """(fraction of 3-D fixes, median satellites, -median horizontal sigma): larger is better."""
    if not fixes:
        return (0.0, 0.0, -math.inf)
    sigma = [f.sigma_h_m for f in fixes if math.isfinite(f.sigma_h_m)]
    return (sum(f.fix_type >= 3 for f in fixes) / len(fixes),
            float(np.median([f.satellites for f in fixes])),
            -float(np.median(sigma)) if sigma else 0.0)


def choose_gnss(streams: dict[int, list[GnssFix]]) -> tuple[int, str]:
    """(instance, why) of the healthiest receiver; ``streams`` must not be empty."""
    candidates = _full_rate({i: len(f) for i, f in streams.items()})
    scores = {i: gnss_score(streams[i]) for i in streams}
    best = min(candidates, key=lambda i: (tuple(-s for s in scores[i]), i))
    if len(streams) == 1:
        return best, f"GNSS instance {best} (the only one)"
    detail = ", ".join(f"{i}: {len(streams[i])} fixes, {100 * scores[i][0]:.0f} % 3-D, "
                       f"{scores[i][1]:.0f} satellites" for i in sorted(streams))
    return best, f"GNSS instance {best}, the healthiest of {len(streams)} ({detail})"
