"""The replay's one-line status: what happened, not only whether the filter is running.

"navigating" alone would hide a run that ended kilometres from a healthy GNSS; the status names
the resets, the times GNSS was followed after an undecided inconsistency (the INS re-aligned to
it), the spoofing claims, and says "diverged" instead of "navigating" when the last estimate is
further from the last fix than 3 sigma of the estimate plus 3 sigma of the fix while the
integrity monitor does not exclude GNSS (docs/replay.md, "Status").
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from companion.nav.earth import offset_ne_m
from companion.replay.estimates import Estimates
from companion.types import GnssFix

MAX_FIX_AGE_S = 1.0  # the last fix must be this close to the last estimate to judge it
DEFAULT_GNSS_SIGMA_H_M = 5.0  # per axis, for a fix that reports none (Table 1 order)


def divergence_m(estimates: Estimates, gnss: list[GnssFix]) -> tuple[float, float]:
    """(distance, bound) of the last estimate from the last 3-D fix at most ``MAX_FIX_AGE_S``
    before it, horizontal m; NaNs when there is nothing to compare."""
    if len(estimates) == 0:
        return math.nan, math.nan
    t_end = float(estimates.col("t_s")[-1])
    fixes = [f for f in gnss if f.fix_type >= 3 and t_end - MAX_FIX_AGE_S <= f.t_s <= t_end
             and math.isfinite(f.lat_deg) and math.isfinite(f.lon_deg)]
    if not fixes:
        return math.nan, math.nan
    fix = fixes[-1]
    last = estimates.table[-1]
    d = offset_ne_m(float(last[1]), float(last[2]), fix.lat_deg, fix.lon_deg, fix.height_m)
    sigma_est = math.hypot(estimates.col("sigma_north_m")[-1], estimates.col("sigma_east_m")[-1])
    sigma_fix = (fix.sigma_h_m if math.isfinite(fix.sigma_h_m) and fix.sigma_h_m > 0
                 else DEFAULT_GNSS_SIGMA_H_M) * math.sqrt(2.0)
    return float(np.hypot(*d)), 3.0 * sigma_est + 3.0 * sigma_fix


def describe(status: str, gnss_status: str, counters: Mapping[str, int],
             estimates: Estimates, gnss: list[GnssFix]) -> str:
    """The pipeline's last status with what happened on the way (module docstring); far from a
    GNSS that the monitor excludes at the end is its verdict, not a divergence."""
    events = []
    resets = {k.removeprefix("reset_"): v for k, v in counters.items() if k.startswith("reset_")}
    if resets:
        why = ", ".join(f"{k} {v}x" for k, v in sorted(resets.items()))
        events.append(f"{sum(resets.values())} reset(s) ({why})")
    if counters.get("gnss_followed_inconsistent"):
        events.append(f"GNSS followed after an inconsistency (INS re-aligned) "
                      f"{counters['gnss_followed_inconsistent']}x")
    if counters.get("gnss_spoof_suspected"):
        events.append(f"GNSS spoofing suspected {counters['gnss_spoof_suspected']}x")
    if gnss_status == "spoof_suspected":
        events.append("GNSS excluded at the end (spoofing suspected)")
    dist, bound = divergence_m(estimates, gnss)
    if status == "navigating" and gnss_status != "spoof_suspected" and dist > bound:
        status = (f"diverged: {dist:.0f} m from the last GNSS fix at the end, beyond 3 sigma "
                  f"of both ({bound:.0f} m)")
    return "; ".join([status, *events])
