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

from companion.nav.consensus import median_inliers
from companion.nav.earth import offset_ne_m
from companion.types import GnssFix, NavState, VisionFix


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
    offset = offset_ne_m(fix.lat_deg, fix.lon_deg, prior.lat_deg, prior.lon_deg, prior.height_m)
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


class GnssVisionCheck:
    """GNSS against vision directly: two absolute positions, the INS not involved.

    Each ok vision fix is paired with the GNSS fix nearest in time (within ``max_dt_s``, moved by
    its own ground velocity to the fix's time); over the last ``window`` pairs the mean difference
    ``m`` is tested against its covariance, ``d² = mᵀ (S̄ / n + Ā + σ_map² I)⁻¹ m`` with ``S̄``
    the mean of ``R_gnss + R_vision``, ``Ā`` the mean of the fixes' attitude terms
    (``shared_cov_ne_m2``, ``vision_worker.attitude_cov_ne_m2``) and ``σ_map`` the map's
    georeferencing error (``map_sigma_m``). The last two are errors the fixes of a window share
    (the INS attitude error changes over tens of seconds, the map's not at all), so averaging n
    of them does not shrink them. Without the map term a 5 m offset between the map and the
    receiver, 2 sigma of a NAIP map, read as a spoofed receiver once the receiver claimed 0.1 m
    (ArduCopter SITL, the landing of the jammed and spoofed mission). A slow spoofing
    ramp that drags the whole solution along shows up here, while the filter (following the
    GNSS) would still accept it. Pairs off the window's median by more than their own
    covariance allows (false matches) are left out (``outliers``); without a majority left there
    is no verdict. ``add_vision`` returns True (inconsistent), False (a full consistent window)
    or None (not enough pairs).
    """

    def __init__(self, window: int = 10, probability: float = 0.9999, max_dt_s: float = 0.3,
                 default_sigma_m: float = 5.0, max_sigma_m: float = 10.0,
                 map_sigma_m: float = 0.0) -> None:
        self.window = window
        self.map_var_m2 = map_sigma_m**2
        # the receiver's own sigma, at most this: the device under test must not size its own
        # tolerance (a spoofer may claim 50 m and pass 60 m off; the verdict also ends the
        # filter's spoofing suspicion)
        self.max_sigma_m = max_sigma_m
        self.threshold = float(chi2.ppf(probability, 2))
        self.max_dt_s = max_dt_s
        self.default_sigma_m = default_sigma_m
        self._gnss: deque[GnssFix] = deque(maxlen=32)
        self._pairs: deque[tuple[np.ndarray, np.ndarray, np.ndarray]] = deque(maxlen=window)
        self.last_d2 = math.nan
        self.outliers = 0  # pairs of the last full window left out as off its median

    def add_gnss(self, fix: GnssFix) -> None:
        if math.isfinite(fix.lat_deg) and math.isfinite(fix.lon_deg):
            self._gnss.append(fix)

    def _pair(self, fix: VisionFix) -> tuple[np.ndarray, np.ndarray] | None:
        """(GNSS minus vision, their independent covariance), or None without a GNSS fix
        near enough in time."""
        near = min(self._gnss, key=lambda g: abs(g.t_s - fix.t_s), default=None)
        if near is None or abs(near.t_s - fix.t_s) > self.max_dt_s:
            return None
        vel = np.asarray(near.vel_ned_mps[:2], dtype=float)
        if not np.all(np.isfinite(vel)):
            return None
        d = (offset_ne_m(fix.lat_deg, fix.lon_deg, near.lat_deg, near.lon_deg, near.height_m)
             - vel * (fix.t_s - near.t_s))
        sigma = min(near.sigma_h_m if math.isfinite(near.sigma_h_m) else self.default_sigma_m,
                    self.max_sigma_m)
        return d, np.eye(2) * sigma**2 + np.asarray(fix.cov_neh[:2, :2], dtype=float)

    def add_vision(self, fix: VisionFix, shared_cov_ne_m2: np.ndarray | None = None
                   ) -> bool | None:
        """Pair the fix with GNSS and test the window; ``shared_cov_ne_m2``: the part of the
        fix's error the window's fixes share (the attitude term), not averaged."""
        shared = np.zeros((2, 2)) if shared_cov_ne_m2 is None else np.asarray(shared_cov_ne_m2)
        if not (fix.ok and np.all(np.isfinite(fix.cov_neh[:2, :2]))
                and np.all(np.isfinite(shared))):
            return None
        pair = self._pair(fix)
        if pair is None:
            return None
        self._pairs.append((*pair, shared))
        if len(self._pairs) < self.window:
            return None
        pairs = self._inliers()
        self.outliers = len(self._pairs) - len(pairs)
        if 2 * len(pairs) <= self.window:
            return None  # no majority agrees: no verdict either way
        n = len(pairs)
        mean = np.mean([d for d, _, _ in pairs], axis=0)
        s_mean = (np.mean([s for _, s, _ in pairs], axis=0) / n
                  + np.mean([a for _, _, a in pairs], axis=0)
                  + self.map_var_m2 * np.eye(2))
        self.last_d2 = float(mean @ np.linalg.solve(s_mean, mean))
        return self.last_d2 > self.threshold

    def _inliers(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """The pairs within the chi-square bound of the window's median offset, judged by
        their own independent covariance (the shared terms cancel in the difference): a false
        match 60 m off would move the mean of ten by 6 m on its own. A spoofer moves every
        pair, and with them the median."""
        keep = median_inliers(np.array([d for d, _, _ in self._pairs]),
                              np.array([s for _, s, _ in self._pairs]), self.threshold)
        return [pair for pair, ok in zip(self._pairs, keep, strict=True) if ok]

    def reset(self) -> None:
        self._pairs.clear()
