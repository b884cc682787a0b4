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
  freedom, so the threshold bounds the per-epoch false-alarm probability. With
  time-correlated GNSS errors (``gnss_error_tau_s`` > 0) consecutive NIS terms are
  correlated; the sum is then approximated by a scaled chi-square c chi2(dof / c) with the
  same mean and variance (Satterthwaite 1946), c = (1 + phi^2) / (1 - phi^2) for an AR(1)
  error of lag-one correlation phi = exp(-T / tau) (the NIS, quadratic in the error, has
  correlation ~phi^2). With the error as filter states (``gnss_error_states``) the innovations
  are white again and the plain quantile applies.

Re-admission depends on how the inconsistency began. At the first inconsistent epoch of a
run the filter also gives each part's NIS against P + D0, D0 the largest unmodelled INS upset
accepted between two fixes (attitude ``integrity_disturbance_att_rad``, velocity
``integrity_disturbance_vel_mps``, 1 sigma: a pothole, a shock, an optimistic noise model):

* **step** (a part fails its gate even against P + D0: the discrepancy appeared faster than
  the INS can err; a glitch or a spoofer's velocity step): GNSS is not fused until
  ``integrity_recover_epochs`` consecutive epochs pass their gates *and* the clipped NIS
  summed over every epoch since the flag passes the same chi-square test. The first condition
  alone would re-admit a continuing spoof as soon as the coasting covariance has grown enough
  to hide it; the sum remembers the step.
* **drift** (the onset is within P + D0, or the window test fired without a gate failure:
  the INS slid away from GNSS, or errors are correlated): the INS covariance is what failed,
  so after ``integrity_recover_epochs`` epochs of suspicion GNSS is re-admitted with P scaled
  by lambda = max(1, NIS / dof) of that epoch (fading memory, Sorenson & Sacks 1971), unless
  lambda exceeds ``integrity_max_inflation`` or an independent fix (vision) was fused during
  the episode (the INS had support: the GNSS is the odd one out); those cases fall back to
  the step rule.

An independent *direct* comparison (the service's GNSS-vs-vision check, which does not involve
the INS) that finds GNSS consistent again ends the step memory (``confirm_independent``): the
memory exists because a coasting INS covariance can grow to hide a continuing spoof, and a test
without the INS cannot be hidden that way. Without it GNSS would stay out for tens of minutes
after a long spoof had ended (the clipped NIS of every spoofed epoch must first be diluted).
Once confirmed, what still fails a gate is the INS's own error (the map already said GNSS is
right): after ``integrity_recover_epochs`` epochs with no self-contradiction GNSS is re-admitted
with P scaled by that epoch's lambda (as for drift), or, beyond ``integrity_max_inflation``,
followed with the INS re-aligned. On ArduCopter SITL a map-held INS whose velocity was 0.7 m/s
off (stated 0.25 m/s) refused the true fixes after a long spoof for good, vision stopped
matching in the descent and the landing was flown on the free INS, 364 m from the point
(docs/sitl.md). The confirmation counts for ``2 * integrity_recover_epochs`` epochs without a
self-contradiction (the receiver's jump back off the spoofed track is one).

**Return** (``evidence.SpoofedTrack``): the step memory cannot tell a spoof that ended from one
hidden under the coasting covariance, so a transient burst of forged fixes interleaved with real
ones (``tools/fuzz.py``) kept GNSS out for good: the clipped NIS of every forged epoch must be
diluted first. When the episode's evidence was the receiver contradicting itself (a rejected
fix that also failed ``GnssSelfCheck``: it marks the spoofed track), GNSS is re-admitted
(``returns``) once ``integrity_recover_epochs`` consecutive epochs pass their gates *and* lie
off that track (the receiver is back on the INS's track), with its last self-contradiction
older than ``integrity_evidence_s`` (the burst is over). A spoofer that keeps its offset, held
or ramped, stays on its track and out; when the grown covariance covers both tracks, the test
says "on the track" and the step rule holds.

A spoofer that drifts away slower than D0 allows is, by construction, indistinguishable from
INS drift without an independent source; docs/filter.md states the trade-off.

**Verdict** (``companion.nav.evidence``): a test that fires says GNSS and INS disagree, not
which is wrong. Spoofing is declared only when GNSS is the odd one out: it contradicts itself
(``gnss_doubts``: positions off its own velocity, fix type, satellites, sigma), an independent
fix (vision) backed the INS during the episode, or the INS is credible (``ins_doubts`` empty:
fast enough, not vibrating or clipping, aided recently). Otherwise the verdict is
**inconsistent**: GNSS is followed and the caller re-aligns the INS to it (``realign``; as
ArduPilot EKF3 resets to GPS after its glitch timeout), counted in ``inconsistencies`` and
logged. A suspicion is revisited at every epoch: once the INS is not credible (or no longer:
it has coasted for ``integrity_credible_coast_s``) and nothing is against GNSS any more (its
self-contradiction older than ``integrity_evidence_s``, no vision support), it ends the same
way, so the estimate does not stay away from a self-consistent GNSS without a decision.
``lost``: no usable fix for ``integrity_lost_s``; ``degraded``: a recent gate rejection or a
receiver sigma above ``integrity_max_sigma_h_m``.
"""

from __future__ import annotations

import logging
import math
from collections import deque

from companion.nav.evidence import GnssEpoch, SpoofedTrack
from companion.nav.kalman import chi2_threshold
from companion.nav.params import NavParams

log = logging.getLogger(__name__)

GOOD, DEGRADED, LOST, SPOOF = "good", "degraded", "lost", "spoof_suspected"
Parts = list[tuple[float, int]]  # (NIS, dof) per part of one fix


class GnssIntegrity:
    """Status of the GNSS stream and whether the next fix may be fused."""

    def __init__(self, params: NavParams) -> None:
        self.params = params
        self._window: deque[tuple[float, int, bool]] = deque(maxlen=params.integrity_window)
        self._consecutive_rejects = 0
        self._consistent_run = 0
        self._suspected = False
        self._since_flag = [0.0, 0]  # clipped NIS sum and dof since the flag
        self._episode = ""  # "step" | "drift" from the onset of the current rejection run
        self._epochs_suspected = 0
        self._independent_support = False  # an independent fix fused since the onset
        self._last_fix_t = -math.inf
        self._last_sigma_h_m = math.nan
        self._now = -math.inf
        self._corr = 1.0
        self.flags = 0  # times spoof_suspected was raised
        self.readmissions = 0  # times GNSS was trusted again after a flag
        self.confirmations = 0  # independent confirmations received while suspected
        self.inflation = 1.0  # P scale the caller applies when the last assess() re-admitted
        self.readmitted = False
        self.episode = ""  # class of the last flag: "step" or "drift"
        self.inconsistencies = 0  # undecided disagreements: GNSS followed, INS re-aligned
        self.realign = False  # the last assess() followed GNSS: the caller re-aligns the INS
        self._gnss_odd = False  # evidence against GNSS itself at the last epoch
        self._track = SpoofedTrack(params)  # where the self-contradicting rejected fixes went
        self._returned_run = 0  # consecutive epochs in their gates and off the spoofed track
        self.returns = 0  # re-admissions because GNSS came back to the INS's track
        self._confirmed_epochs = -1  # epochs since an independent confirmation (-1: none)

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

    def note_independent_fix(self) -> None:
        """An aiding source independent of GNSS (vision) was fused: the INS is supported."""
        if self._episode:
            self._independent_support = True

    def confirm_independent(self) -> None:
        """A source independent of the INS (vision, compared with GNSS directly) finds GNSS
        consistent again: forget the NIS summed since the flag, so the next run of
        ``integrity_recover_epochs`` consistent epochs re-admits it (see the module docstring)."""
        if self._suspected:
            self._since_flag = [0.0, 0]
            self._confirmed_epochs = 0
            self.confirmations += 1

    def _threshold(self, total_dof: int) -> float:
        """Chi-square quantile 1 - false alarm of a sum of ``total_dof`` NIS terms, scaled for
        correlated terms (c chi2(dof / c), see the module docstring)."""
        p = 1.0 - self.params.integrity_false_alarm
        if self._corr == 1.0:
            return chi2_threshold(p, total_dof)
        return self._corr * chi2_threshold(p, total_dof / self._corr)

    def _update_correlation(self, t_s: float) -> None:
        tau = self.params.gnss_error_tau_s
        gap = t_s - self._last_fix_t
        if tau > 0.0 and not self.params.gnss_error_states and math.isfinite(gap) and gap > 0.0:
            phi2 = math.exp(-2.0 * gap / tau)
            self._corr = (1.0 + phi2) / (1.0 - phi2)

    def _clip(self, parts: Parts) -> tuple[float, int, bool]:
        gate_p = self.params.gate_probability
        rejected, clipped, dof = False, 0.0, 0
        for nis, n in parts:
            gate = chi2_threshold(gate_p, n)
            rejected |= not nis <= gate  # NaN counts as a rejection
            clipped += min(nis, gate) if math.isfinite(nis) else gate
            dof += n
        return clipped, dof, rejected

    def assess(self, t_s: float, parts: Parts, sigma_h_m: float,
               parts_disturbed: Parts | None = None, ins_doubts: list[str] | None = None,
               gnss_doubts: list[str] | None = None, epoch: GnssEpoch | None = None) -> bool:
        """Record one epoch's (NIS, dof) per part against P and (``parts_disturbed``) against
        P + D0; True if this fix may be fused. When this call ends a suspicion, ``readmitted``
        is True and the caller scales P by ``inflation`` before fusing; when it follows GNSS
        after an undecided inconsistency, ``realign`` is True. ``ins_doubts``: why the INS
        cannot be believed now; ``gnss_doubts``: where GNSS contradicts itself (module
        docstring, "Verdict"; None = none known); ``epoch``: the innovations themselves, for
        the spoofed-track test (module docstring, "Return"; None = no such test)."""
        self._update_correlation(t_s)
        self._now = max(self._now, t_s)
        self._last_fix_t = t_s
        self._last_sigma_h_m = sigma_h_m
        self.readmitted = False
        self.realign = False
        self.inflation = 1.0
        clipped, dof, rejected = self._clip(parts)
        self._window.append((clipped, dof, rejected))
        self._consecutive_rejects = self._consecutive_rejects + 1 if rejected else 0
        self._consistent_run = 0 if rejected else self._consistent_run + 1

        if self._suspected:
            # evidence as of now: a self-contradiction expires, a consistent stream with a
            # non-credible INS is followed (bounded divergence); vision support lasts
            self._gnss_odd = bool(gnss_doubts) or self._independent_support
            if ins_doubts and not self._gnss_odd:
                self._suspected = False
                return self._follow(t_s, "suspicion with no evidence against GNSS left", ins_doubts)
            on_track = self._track.continues(epoch) if epoch is not None else None
            self._returned_run = self._returned_run + 1 if (
                not rejected and on_track is False) else 0
            self._note(epoch, rejected)
            self._epochs_suspected += 1
            self._since_flag[0] += clipped
            self._since_flag[1] += dof
            total, total_dof = self._since_flag
            scale = max(1.0, sum(n for n, _ in parts) / dof) if all(
                math.isfinite(n) for n, _ in parts) else math.inf
            if (self._consistent_run >= self.params.integrity_recover_epochs
                    and total <= self._threshold(total_dof)):
                return self._readmit(t_s, 1.0)
            if self._confirmed_epochs >= 0 and not gnss_doubts:
                self._confirmed_epochs += 1
                if self._confirmed_epochs > 2 * self.params.integrity_recover_epochs:
                    self._confirmed_epochs = -1  # the confirmation has expired
                elif (self._confirmed_epochs >= self.params.integrity_recover_epochs
                      and math.isfinite(scale)):
                    if scale <= self.params.integrity_max_inflation:
                        return self._readmit(t_s, scale, "confirmed by the map; the INS was off")
                    self._suspected = False
                    return self._follow(t_s, "confirmed by the map, the INS far off",
                                        ["its disagreement beyond integrity_max_inflation"])
            if (self._episode == "drift" and not self._independent_support
                    and self._epochs_suspected >= self.params.integrity_recover_epochs
                    and scale <= self.params.integrity_max_inflation):
                return self._readmit(t_s, scale)
            if self._returned_run >= self.params.integrity_recover_epochs and not gnss_doubts:
                self.returns += 1
                return self._readmit(t_s, 1.0, "back on the INS's track, off the spoofed one")
            return False

        if rejected and not self._episode:  # onset of a run: could the INS have done it?
            _, _, step = self._clip(parts_disturbed if parts_disturbed is not None else parts)
            self._episode = "step" if step else "drift"
            self._independent_support = False
            self._track.clear()
        elif not rejected and self._consistent_run >= self.params.integrity_window:
            self._episode = ""  # the run ended long ago without a verdict
            self._track.clear()
        self._note(epoch, rejected)

        reason = ""
        if self._consecutive_rejects >= self.params.integrity_reject_limit:
            reason = "consecutive_rejections"
        elif len(self._window) == self._window.maxlen:
            total = sum(c for c, _, _ in self._window)
            total_dof = sum(n for _, n, _ in self._window)
            if total > self._threshold(total_dof):
                reason = "windowed_nis"
        if reason:
            self._episode = self._episode or "drift"
            self._gnss_odd = bool(gnss_doubts) or self._independent_support
            if ins_doubts and not self._gnss_odd:
                return self._follow(t_s, reason, ins_doubts)
            log.warning("GNSS spoofing suspected at t=%.2f (%s, %s onset; %s)", t_s, reason,
                        self._episode, "; ".join(gnss_doubts) if gnss_doubts else
                        "vision backs the INS" if self._independent_support else
                        "the INS is credible")
            self._suspected = True
            self._consistent_run = 0
            self._returned_run = 0
            self._epochs_suspected = 0
            self._since_flag = [sum(c for c, _, _ in self._window),
                                sum(n for _, n, _ in self._window)]
            self.flags += 1
            self.episode = self._episode
            return False
        return True

    def _note(self, epoch: GnssEpoch | None, rejected: bool) -> None:
        if epoch is not None and self._episode:
            self._track.note(epoch, rejected)

    def _follow(self, t_s: float, reason: str, ins_doubts: list[str]) -> bool:
        """Inconsistent, nothing decides: follow GNSS, the caller re-aligns the INS to it."""
        log.warning("GNSS and INS inconsistent at t=%.2f (%s) with nothing against GNSS and "
                    "the INS not credible (%s): GNSS followed, INS re-aligned", t_s, reason,
                    ", ".join(ins_doubts))
        self._episode = ""
        self._track.clear()
        self._window.clear()
        self._consecutive_rejects = 0
        self._consistent_run = 0
        self.inconsistencies += 1
        self._confirmed_epochs = -1
        self.realign = True
        return True

    def _readmit(self, t_s: float, scale: float, why: str = "consistent again") -> bool:
        log.warning("GNSS re-admitted at t=%.2f after a %s suspicion (%s; P x %.1f)", t_s,
                    self._episode, why, scale)
        self._suspected = False
        self._episode = ""
        self._track.clear()
        self._window.clear()
        self._consecutive_rejects = 0
        self.readmissions += 1
        self._confirmed_epochs = -1
        self.readmitted = True
        self.inflation = scale
        return True
