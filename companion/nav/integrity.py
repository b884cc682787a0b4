"""GNSS integrity monitor: catches glitches and spoofing the per-epoch gate lets through.

Two tests run on every GNSS epoch, on innovations computed against the INS *before* the
fix is fused (so a fix that is not fused still counts):

* consecutive gate rejections: ``integrity_reject_limit`` epochs in a row whose position or
  velocity innovation fails its chi-square gate (a step spoof, or a ramp with matching
  velocity whose velocity innovation exceeds the gate);
* windowed NIS: over the last ``integrity_window`` epochs the sum of NIS values, each
  clipped at its gate threshold (one outlier cannot trip the test alone), is compared with
  the chi-square quantile 1 - ``integrity_false_alarm`` of the summed degrees of freedom.
  Under a consistent filter the unclipped sum is chi-square with that many degrees of
  freedom, so the threshold bounds the per-epoch false-alarm probability.

Once flagged (``spoof_suspected``) GNSS is not fused until it is consistent again over the
whole suspicion: ``integrity_recover_epochs`` consecutive epochs pass their gates *and* the
clipped NIS summed over every epoch since the flag passes the same chi-square test. The
first condition alone would re-admit a continuing spoof as soon as the coasting covariance
has grown enough to hide it (~20 s with the Table 1 gyro and heading-only aiding); the
second remembers that the discrepancy appeared as a step the INS could not have made, while
after a false alarm (a few rejected epochs) it passes within seconds of consistent data.
``lost``: no usable fix for ``integrity_lost_s``; ``degraded``: a recent gate rejection or a
receiver sigma above ``integrity_max_sigma_h_m``.
"""

from __future__ import annotations

import logging
import math
from collections import deque

from companion.nav.kalman import chi2_threshold
from companion.nav.params import NavParams

log = logging.getLogger(__name__)

GOOD, DEGRADED, LOST, SPOOF = "good", "degraded", "lost", "spoof_suspected"


class GnssIntegrity:
    """Status of the GNSS stream and whether the next fix may be fused."""

    def __init__(self, params: NavParams) -> None:
        self.params = params
        self._window: deque[tuple[float, int, bool]] = deque(maxlen=params.integrity_window)
        self._consecutive_rejects = 0
        self._consistent_run = 0
        self._suspected = False
        self._since_flag = [0.0, 0]  # clipped NIS sum and dof since the flag
        self._last_fix_t = -math.inf
        self._last_sigma_h_m = math.nan
        self._now = -math.inf
        self.flags = 0  # times spoof_suspected was raised
        self.last_reason = ""

    def set_time(self, t_s: float) -> None:
        self._now = t_s

    @property
    def status(self) -> str:
        if self._suspected:
            return SPOOF
        if self._now - self._last_fix_t > self.params.integrity_lost_s:
            return LOST
        if any(rejected for _, _, rejected in self._window) or (
            self._last_sigma_h_m > self.params.integrity_max_sigma_h_m
        ):
            return DEGRADED
        return GOOD

    @property
    def suspected(self) -> bool:
        return self._suspected

    def assess(self, t_s: float, parts: list[tuple[float, int]], sigma_h_m: float) -> bool:
        """Record one epoch's (NIS, dof) per part; True if this fix may be fused."""
        self._now = max(self._now, t_s)
        self._last_fix_t = t_s
        self._last_sigma_h_m = sigma_h_m
        gate_p = self.params.gate_probability
        rejected = False
        clipped = 0.0
        dof = 0
        for nis, n in parts:
            gate = chi2_threshold(gate_p, n)
            rejected |= not nis <= gate  # NaN counts as a rejection
            clipped += min(nis, gate) if math.isfinite(nis) else gate
            dof += n
        self._window.append((clipped, dof, rejected))
        self._consecutive_rejects = self._consecutive_rejects + 1 if rejected else 0
        self._consistent_run = 0 if rejected else self._consistent_run + 1

        if self._suspected:
            self._since_flag[0] += clipped
            self._since_flag[1] += dof
            total, total_dof = self._since_flag
            if (self._consistent_run >= self.params.integrity_recover_epochs
                    and total <= chi2_threshold(1.0 - self.params.integrity_false_alarm,
                                                total_dof)):
                log.warning("GNSS consistent again after spoofing suspicion at t=%.2f", t_s)
                self._suspected = False
                self._window.clear()
                self._consecutive_rejects = 0
                return True
            return False

        reason = ""
        if self._consecutive_rejects >= self.params.integrity_reject_limit:
            reason = "consecutive_rejections"
        elif len(self._window) == self._window.maxlen:
            total = sum(c for c, _, _ in self._window)
            total_dof = sum(n for _, n, _ in self._window)
            if total > chi2_threshold(1.0 - self.params.integrity_false_alarm, total_dof):
                reason = "windowed_nis"
        if reason:
            log.warning("GNSS spoofing suspected at t=%.2f (%s)", t_s, reason)
            self._suspected = True
            self._consistent_run = 0
            self._since_flag = [sum(c for c, _, _ in self._window),
                                sum(n for _, n, _ in self._window)]
            self.flags += 1
            self.last_reason = reason
            return False
        return True
