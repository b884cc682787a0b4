"""Service health: what the autopilot and the operator are told, and the EKF source-set decision.

Three verdicts, each from the part that knows best:

* GNSS (good / degraded / lost / spoof_suspected): the filter's integrity monitor, which tests the
  consistency of GNSS innovations against the INS (aided by vision when fixes arrive);
* vision (ok / stale / off): an accepted map-matching fix within ``vision.stale_s``;
* filter (initialising / ok / diverged): started, and covariance finite and bounded.

Changes are reported once (STATUSTEXT); the numbers periodically (NAMED_VALUE_FLOAT); the heartbeat
carries a MAV_STATE. The EKF source-set switch has hysteresis: to vision at once when GNSS is
judged lost or spoofed while the filter navigates (before it has started there is nothing to
fuse: the "lost" of a service still waiting for its first fix must not move the autopilot off
GNSS), back to GNSS only after it has been good for ``ekf_switch_back_s``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from companion.service.config import HealthConfig
from companion.types import NavState

# MAV_STATE values (common.xml; tests/service/test_health.py checks them against pymavlink's),
# here so that health stays free of the MAVLink I/O
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_STATE_CRITICAL = 5
MAV_STATE_EMERGENCY = 6

GNSS_CODES = {"good": 0, "degraded": 1, "lost": 2, "spoof_suspected": 3}
VISION_CODES = {"ok": 0, "stale": 1, "off": 2}
FILTER_CODES = {"ok": 0, "initialising": 1, "diverged": 2}


@dataclass(frozen=True, slots=True)
class Health:
    gnss: str
    vision: str
    filter: str

    @property
    def mav_state(self) -> int:
        """Heartbeat system_status: ACTIVE when the output is trustworthy."""
        if self.filter == "diverged":
            return MAV_STATE_EMERGENCY
        if self.filter == "initialising":
            return MAV_STATE_STANDBY
        if self.gnss in ("good", "degraded") or self.vision == "ok":
            return MAV_STATE_ACTIVE
        return MAV_STATE_CRITICAL

    def text(self) -> str:
        return f"companion gnss={self.gnss} vision={self.vision} filter={self.filter}"


def horizontal_sigma_m(nav: NavState) -> float:
    return math.sqrt(max(float(nav.cov[0, 0]), 0.0) + max(float(nav.cov[1, 1]), 0.0))


class HealthMonitor:
    """Turns the pipeline's condition into a ``Health``, change events and a source-set wish."""

    def __init__(self, cfg: HealthConfig, vision_stale_s: float, vision_configured: bool) -> None:
        self.cfg = cfg
        self.vision_stale_s = vision_stale_s
        self.vision_configured = vision_configured
        self.current = Health("lost", "off" if not vision_configured else "stale", "initialising")
        self.source_set = cfg.ekf_source_set_gnss
        self._gnss_good_since_s = math.nan
        self._gnss_judged_good = False  # once: a later "lost" is a loss, not the start-up verdict
        self._nav_since_s = math.nan

    def assess(
        self, t_s: float, gnss_status: str, nav: NavState | None, last_vision_ok_t_s: float,
        diverged: bool = False,
    ) -> Health | None:
        """Update the verdicts at time ``t_s``; return the new Health if it changed, else None.

        ``diverged``: the pipeline dropped a diverged filter and has not re-started it (the
        pipeline itself tests the covariance against ``diverged_sigma_m``, so every ``nav``
        handed here has passed that test)."""
        if diverged:
            filt = "diverged"
        elif nav is None:
            filt = "initialising"
        else:
            filt = "ok"
        if not self.vision_configured:
            vision = "off"
        else:
            vision = "ok" if t_s - last_vision_ok_t_s <= self.vision_stale_s else "stale"
        self._gnss_judged_good |= gnss_status == "good"
        if filt != "ok":
            self._nav_since_s = math.nan
        elif math.isnan(self._nav_since_s):
            self._nav_since_s = t_s
        new = Health(gnss_status, vision, filt)
        if new == self.current:
            return None
        self.current = new
        return new

    @property
    def autopilot_on_our_position(self) -> bool:
        """The autopilot's EKF was switched to the set that fuses companion's position
        (``ekf_source_set_vision``): its attitude is then shaped by our own estimate."""
        return self.cfg.ekf_source_switch and self.source_set == self.cfg.ekf_source_set_vision

    def wanted_source_set(self, t_s: float) -> int | None:
        """The EKF source set to switch to now, or None to leave it (and when switching is off)."""
        if not self.cfg.ekf_source_switch:
            return None
        gnss = self.current.gnss
        if gnss != "good":  # the hold counts uninterrupted good GNSS only
            self._gnss_good_since_s = math.nan
        if gnss in ("lost", "spoof_suspected"):
            # navigating, and GNSS judged good before or not for ekf_switch_back_s since the
            # filter started (denied from power-on): not the verdict of a fix not yet judged
            navigating = self.current.filter == "ok" and (
                self._gnss_judged_good
                or t_s - self._nav_since_s >= self.cfg.ekf_switch_back_s)
            want = self.cfg.ekf_source_set_vision if navigating else self.source_set
        elif gnss == "good":
            if math.isnan(self._gnss_good_since_s):
                self._gnss_good_since_s = t_s
            held = t_s - self._gnss_good_since_s >= self.cfg.ekf_switch_back_s
            want = self.cfg.ekf_source_set_gnss if held else self.source_set
        else:
            want = self.source_set
        if want == self.source_set:
            return None
        self.source_set = want
        return want

    def named_values(self, nav: NavState | None, vision_fixes: int) -> dict[str, float]:
        """NAMED_VALUE_FLOAT payload (names <= 10 characters)."""
        h = self.current
        return {
            "CMP_GNSS": float(GNSS_CODES.get(h.gnss, 2)),
            "CMP_VIS": float(VISION_CODES[h.vision]),
            "CMP_FILT": float(FILTER_CODES[h.filter]),
            "CMP_SIGH": horizontal_sigma_m(nav) if nav is not None else -1.0,
            "CMP_VFIX": float(vision_fixes),
        }
