"""Vision as an independent witness: does the navigation solution disagree with the map?

The filter's own gate judges each vision fix against its covariance, so a filter that follows a
spoofed GNSS (or an INS that drifted during an outage while believing itself) rejects the very
fixes that would correct it. This check looks at the fixes from outside the filter: the offset of
each fix from the state it was matched against, normalised by both covariances,

    d² = δᵀ (P_ne + R_ne)⁻¹ δ        (Mahalanobis distance, 2 dof)

When ``window`` consecutive fixes all exceed the chi-square threshold *and* agree with each other
(their offsets spread less than ``max_spread_m``: a slowly drifting error, not scattered false
matches), the solution is judged off and the check raises; the service then repositions the
filter on the map and, if GNSS was being fused, stops trusting it (``Pipeline.block_gnss``).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from companion.nav import earth
from companion.types import NavState, VisionFix


@dataclass(frozen=True, slots=True)
class Disagreement:
    """The latest fix's offset from the state (north, east m) and its covariance."""

    t_s: float
    offset_ne_m: np.ndarray
    cov_ne_m2: np.ndarray
    d2: float


def fix_offset(fix: VisionFix, prior: NavState) -> Disagreement | None:
    """Offset and normalised distance of an ok fix from the state it was matched against."""
    if not fix.ok or not (math.isfinite(fix.lat_deg) and math.isfinite(fix.lon_deg)):
        return None
    lat = math.radians(prior.lat_deg)
    r_n, r_e = earth.radii_m(lat)
    offset = np.array([
        math.radians(fix.lat_deg - prior.lat_deg) * (r_n + prior.height_m),
        math.radians(fix.lon_deg - prior.lon_deg) * (r_e + prior.height_m) * math.cos(lat),
    ])
    cov = np.asarray(fix.cov_neh[:2, :2], dtype=float)
    s = np.asarray(prior.cov[:2, :2], dtype=float) + cov
    if not (np.all(np.isfinite(s)) and np.linalg.det(s) > 0):
        return None
    return Disagreement(fix.t_s, offset, cov, float(offset @ np.linalg.solve(s, offset)))


class VisionCrossCheck:
    """Raises once ``window`` consecutive consistent fixes all disagree with the solution."""

    def __init__(self, window: int = 5, probability: float = 0.999,
                 max_spread_m: float = 15.0) -> None:
        self.window = window
        self.threshold = float(chi2.ppf(probability, 2))
        self.max_spread_m = max_spread_m
        self._recent: deque[Disagreement] = deque(maxlen=window)
        self.alarms = 0

    def add(self, item: Disagreement) -> Disagreement | None:
        """Feed one fix; returns the latest disagreement when the check raises (then resets)."""
        if item.d2 <= self.threshold:
            self._recent.clear()
            return None
        self._recent.append(item)
        if len(self._recent) < self.window:
            return None
        offsets = np.array([d.offset_ne_m for d in self._recent])
        spread = float(np.max(np.linalg.norm(offsets - np.median(offsets, axis=0), axis=1)))
        if spread > self.max_spread_m:
            self._recent.popleft()
            return None
        self._recent.clear()
        self.alarms += 1
        return item

    def reset(self) -> None:
        self._recent.clear()
