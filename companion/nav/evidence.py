"""Evidence for the integrity monitor's verdict: is GNSS the odd one out, or the INS?

An inconsistency between GNSS and the INS says that one of them is wrong, not which. Before the
monitor calls a disagreement spoofing (and coasts on the INS) it asks two questions here, and a
third before it ends a suspicion:

* ``GnssSelfCheck``: does GNSS contradict *itself*? Consecutive positions must move by the
  receiver's own mean velocity times the interval (trapezoid rule): with white position noise
  sigma_h per axis and velocity noise sigma_v, the horizontal miss d = dp - (v1 + v2)/2 dt has
  covariance (2 sigma_h^2 + sigma_v^2 dt^2 / 2) I (the height likewise with sigma_v of the
  height, when the receiver gives a vertical velocity), and d' S^-1 d above the chi-square
  quantile ``1 - integrity_false_alarm`` (2 or 3 dof) is a contradiction (a position step
  without the velocity to make it: a glitch, a step spoofer). A fix-type fall,
  ``integrity_sat_drop`` satellites lost between two fixes, or the reported sigma more than
  doubling (and by over 1 m) count as the receiver changing its story. Each is remembered
  for ``integrity_evidence_s``.
* ``InsCredibility``: may the INS be believed at all right now? Not when its samples come
  slower than ``integrity_credible_imu_hz`` (40 Hz: point samples of a vibrating vehicle at
  25 Hz carry coning, sculling and aliasing errors the strapdown model does not hold), when the
  vibration (RMS of the specific force about its 1 s low-pass) exceeds
  ``integrity_credible_vibration_mps2``, when a sample reached the clipping level
  ``integrity_clip_accel_mps2`` in the last ``integrity_evidence_s``, or when it has coasted
  for ``integrity_credible_coast_s`` without an accepted GNSS or vision fix.
* ``BaroWitness``: does the barometer contradict the receiver's height? A fix whose height
  is off the barometer's (once its offset from the ellipsoid is learned from agreeing fixes)
  beyond the 1-dof chi-square quantile carries an error of at least that size. A credible
  INS refuses it; one that cannot be believed either (the erle ``_181_gpsglitch`` log: 46 Hz,
  3-7 m/s^2 vibration) has nothing else to bound the horizontal (coasting: 2.9 km in 69 s), so
  the filter fuses it de-weighted: its variances raised by the disagreement squared on every
  axis (a receiver 100 m off in height is not assumed good horizontally), its velocity's by
  (d / ``integrity_evidence_s``)^2, and a floor of d^2 under the horizontal position variance;
  the height is held on the barometer. The stated covariance then covers the receiver's error.
* ``SpoofedTrack``: is GNSS still where the spoofer put it? The latest fix that failed its
  gate *and* contradicted the receiver's previous fix (a glitch, a spoofer's step, a forged fix
  interleaved with real ones) marks the spoofed track, as its innovation against the INS (b,
  position and velocity). A spoofer that holds or ramps its offset keeps later innovations on
  b_pos + b_vel dt (constant-velocity extrapolation); GNSS back on the INS's own track leaves
  it. The test is the chi-square of the difference of the two innovations with covariance
  S_now + S_b (the two epochs taken as independent: the INS error that grew in between is in
  S_now), plus dt^2 S_b,vel on the extrapolated position rows, at ``gate_probability``: "on the
  track" passes it, so the verdict errs towards a continuing spoof when the INS covariance
  has grown to cover both.

Pure bookkeeping, a few float operations per IMU sample (the filter's hot path).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from companion.nav.earth import offset_ne_m
from companion.nav.kalman import chi2_threshold
from companion.nav.params import NavParams
from companion.types import GnssFix

BARO_OFFSET_FIRST = 5  # fixes averaged for the barometer's first offset
BARO_MAX_AGE_S = 0.5  # a baro sample further than this from a fix cannot judge it
BARO_RATE_SPAN_S = 2.0  # the barometer's climb rate is taken over this span
LOWPASS_TAU_S = 1.0  # vibration is what the specific force does about its 1 s mean
RATE_TAU_S = 2.0  # averaging time of the sample-rate and vibration estimates


class InsCredibility:
    """Sample rate, vibration, clipping and time since the last good aiding of the INS."""

    def __init__(self, params: NavParams) -> None:
        self.params = params
        self._dt_s = math.nan  # smoothed sample interval
        self._lp = [0.0, 0.0, 0.0]
        self._lp_ready = False
        self._vib2 = 0.0  # smoothed squared residual about the low-pass, (m/s^2)^2
        self._last_clip_t = -math.inf
        self._last_aided_t = -math.inf

    def imu(self, t_s: float, dt_s: float, ax: float, ay: float, az: float) -> None:
        """One accepted IMU sample (specific force, m/s^2) over ``dt_s``."""
        if not self._lp_ready:
            self._lp = [ax, ay, az]
            self._dt_s = dt_s
            self._lp_ready = True
            return
        k_rate = min(dt_s / RATE_TAU_S, 1.0)
        self._dt_s += k_rate * (dt_s - self._dt_s)
        k = min(dt_s / LOWPASS_TAU_S, 1.0)
        lp = self._lp
        rx, ry, rz = ax - lp[0], ay - lp[1], az - lp[2]
        lp[0] += k * rx
        lp[1] += k * ry
        lp[2] += k * rz
        self._vib2 += k_rate * (rx * rx + ry * ry + rz * rz - self._vib2)
        if max(abs(ax), abs(ay), abs(az)) >= self.params.integrity_clip_accel_mps2:
            self._last_clip_t = t_s

    def aided(self, t_s: float) -> None:
        """A GNSS or vision fix was fused: the INS was corrected at ``t_s``."""
        self._last_aided_t = max(self._last_aided_t, t_s)

    def restart(self, t_s: float) -> None:
        """The filter (re)started at ``t_s`` from a fix: that counts as aiding."""
        self._last_aided_t = t_s

    @property
    def rate_hz(self) -> float:
        return 1.0 / self._dt_s if self._dt_s > 0.0 else math.nan

    @property
    def vibration_mps2(self) -> float:
        return math.sqrt(max(self._vib2, 0.0))

    def doubts(self, t_s: float) -> list[str]:
        """Why the INS cannot be believed against GNSS at ``t_s`` (empty: it can)."""
        p = self.params
        out = []
        if not self.rate_hz >= p.integrity_credible_imu_hz:
            out.append(f"IMU at {self.rate_hz:.0f} Hz < {p.integrity_credible_imu_hz:g} Hz")
        if self.vibration_mps2 > p.integrity_credible_vibration_mps2:
            out.append(f"vibration {self.vibration_mps2:.1f} m/s^2")
        if t_s - self._last_clip_t <= p.integrity_evidence_s:
            out.append("accelerometer clipping")
        if t_s - self._last_aided_t > p.integrity_credible_coast_s:
            out.append(f"coasting {t_s - self._last_aided_t:.0f} s without aiding")
        return out


class GnssSelfCheck:
    """Does the receiver contradict itself? (see the module docstring)"""

    def __init__(self, params: NavParams) -> None:
        self.params = params
        self._prev: GnssFix | None = None
        self._last_doubt_t = -math.inf
        self.last_doubt = ""
        self.contradicted = False  # the last fix pushed contradicted its predecessor
        self._gate = {n: chi2_threshold(1.0 - params.integrity_false_alarm, n) for n in (2, 3)}

    def push(self, fix: GnssFix) -> None:
        """The next fix (finite position) in arrival order."""
        prev, self._prev = self._prev, fix
        self.contradicted = False
        if prev is None:
            return
        dt = fix.t_s - prev.t_s
        if not 0.0 < dt <= 2.0:
            return
        d_ne_m = offset_ne_m(fix.lat_deg, fix.lon_deg, prev.lat_deg, prev.lon_deg, prev.height_m)
        doubt = self._contradiction(prev, fix, dt, (float(d_ne_m[0]), float(d_ne_m[1])))
        if doubt:
            self._last_doubt_t = fix.t_s
            self.last_doubt = doubt
            self.contradicted = True

    def _contradiction(self, prev: GnssFix, fix: GnssFix, dt: float,
                       d_ne_m: tuple[float, float]) -> str:
        p = self.params
        if fix.fix_type < prev.fix_type:
            return f"fix type {prev.fix_type} -> {fix.fix_type}"
        if prev.satellites - fix.satellites >= p.integrity_sat_drop:
            return f"satellites {prev.satellites} -> {fix.satellites}"
        if fix.sigma_h_m > max(2.0 * prev.sigma_h_m, prev.sigma_h_m + 1.0):  # NaN: False
            return f"sigma_h {prev.sigma_h_m:.1f} -> {fix.sigma_h_m:.1f} m"
        v0 = [float(v) for v in prev.vel_ned_mps]
        v1 = [float(v) for v in fix.vel_ned_mps]
        if not all(math.isfinite(v) for v in (v0[0], v0[1], v1[0], v1[1])):
            return ""
        vel_var = _var(fix.sigma_vel_mps, p.gnss_vel_var_m2ps2) * 0.5 * dt * dt
        var_h = 2.0 * max(_var(fix.sigma_h_m, p.gnss_pos_var_ned_m2[0]),
                          _var(prev.sigma_h_m, p.gnss_pos_var_ned_m2[0])) + vel_var
        miss = [d_ne_m[0] - 0.5 * (v0[0] + v1[0]) * dt, d_ne_m[1] - 0.5 * (v0[1] + v1[1]) * dt]
        stat = (miss[0] ** 2 + miss[1] ** 2) / var_h
        gate = self._gate[2]
        if math.isfinite(v0[2]) and math.isfinite(v1[2]):  # and the height, when vd is given
            var_v = 2.0 * max(_var(fix.sigma_v_m, p.gnss_pos_var_ned_m2[2]),
                              _var(prev.sigma_v_m, p.gnss_pos_var_ned_m2[2])) + vel_var
            miss.append((prev.height_m - fix.height_m) - 0.5 * (v0[2] + v1[2]) * dt)
            stat += miss[2] ** 2 / var_v
            gate = self._gate[3]
        if stat > gate:
            return (f"moved {math.sqrt(sum(m * m for m in miss)):.1f} m off its own velocity "
                    f"in {dt:.2f} s")
        return ""

    def doubts(self, t_s: float) -> list[str]:
        """The receiver's last self-contradiction, if within ``integrity_evidence_s``."""
        if t_s - self._last_doubt_t <= self.params.integrity_evidence_s:
            return [self.last_doubt]
        return []


class BaroWitness:
    """Does the barometer contradict the receiver's height? (module docstring, "BaroWitness")

    The barometer's offset from the ellipsoid, ``o = h_gnss - h_baro``, is learned from the
    fixes it agrees with (the mean of the first ``BARO_OFFSET_FIRST`` fixes, then a first-order
    low-pass of time constant ``baro_offset_tau_s``, so weather and temperature drift follow).
    A fix whose d = h_gnss - h_baro - o has d^2 / (sigma_v^2 + baro_var) above the 1-dof
    chi-square quantile ``1 - integrity_false_alarm`` is contradicted by ``d`` metres. A
    receiver in a glitch wanders through the right height now and then, so the largest
    disagreement is held for ``integrity_evidence_s`` and then decays with that time constant
    (``error_m``); while it lasts no fix moves the offset."""

    def __init__(self, params: NavParams) -> None:
        self.params = params
        self._baro: tuple[float, float] | None = None  # (t_s, altitude m) of the latest sample
        self._recent: deque[tuple[float, float]] = deque()  # the last BARO_RATE_SPAN_S of them
        self._offset_m = 0.0
        self._n = 0
        self._offset_t = -math.inf
        self._peak = (-math.inf, 0.0)  # (t_s, |d| m) of the largest recent disagreement
        self.agreement_var_m2 = params.baro_var_m2  # mean square of the offset's (clipped) steps
        self.contradictions = 0
        self._gate = chi2_threshold(1.0 - params.integrity_false_alarm, 1)

    def baro(self, t_s: float, alt_m: float) -> None:
        if math.isfinite(t_s) and math.isfinite(alt_m):
            self._baro = (t_s, alt_m)
            self._recent.append(self._baro)
            while t_s - self._recent[0][0] > BARO_RATE_SPAN_S:
                self._recent.popleft()

    def climb_mps(self) -> tuple[float, float]:
        """Vertical speed (m/s, up) over the last ``BARO_RATE_SPAN_S`` of samples and its
        variance (NaN: too short a span)."""
        (t0, a0), (t1, a1) = self._recent[0], self._recent[-1]
        span = t1 - t0
        if span < 0.5 * BARO_RATE_SPAN_S:
            return math.nan, math.nan
        return (a1 - a0) / span, 2.0 * self.params.baro_var_m2 / (span * span)

    def height_m(self, alt_m: float) -> float | None:
        """A barometric altitude as an ellipsoidal height, once the offset is learned."""
        return alt_m + self._offset_m if self._n >= BARO_OFFSET_FIRST else None

    def _current(self, t_s: float) -> tuple[float, float] | None:
        """The latest baro sample, if within ``BARO_MAX_AGE_S`` of ``t_s``."""
        b = self._baro
        return None if b is None or abs(t_s - b[0]) > BARO_MAX_AGE_S else b

    def error_m(self, t_s: float) -> float:
        """The receiver's height error the barometer has shown lately (held, then decaying)."""
        t_peak, d = self._peak
        late = t_s - t_peak - self.params.integrity_evidence_s
        return d if late <= 0.0 else d * math.exp(-late / self.params.integrity_evidence_s)

    def check(self, fix: GnssFix) -> float:
        """``error_m`` after judging this fix (0: the barometer has nothing against GNSS, or
        cannot tell: no current baro sample); a fix it agrees with refines the offset."""
        b = self._current(fix.t_s)
        if b is None or not math.isfinite(fix.height_m):
            return self.error_m(fix.t_s)
        raw = fix.height_m - b[1]
        if self._n < BARO_OFFSET_FIRST:
            self._n += 1
            self._offset_m += (raw - self._offset_m) / self._n
            self._offset_t = fix.t_s
            return 0.0
        d = raw - self._offset_m
        var = _var(fix.sigma_v_m, self.params.gnss_pos_var_ned_m2[2]) + self.params.baro_var_m2
        if d * d > self._gate * var:
            self.contradictions += 1
            if abs(d) >= self.error_m(fix.t_s):
                self._peak = (fix.t_s, abs(d))
        error = self.error_m(fix.t_s)
        k = min(max(fix.t_s - self._offset_t, 0.0) / self.params.baro_offset_tau_s, 1.0)
        self._offset_t = fix.t_s
        if error * error <= self.params.baro_var_m2:  # no glitch (left): the offset follows,
            # by at most one sigma a fix (Huber): a glitch growing inside the gate moves it little
            step = max(-math.sqrt(var), min(d, math.sqrt(var)))
            self._offset_m += k * step
            self.agreement_var_m2 += k * (step * step - self.agreement_var_m2)
            return 0.0
        return error


def _var(sigma: float, default_var: float) -> float:
    return sigma * sigma if math.isfinite(sigma) and sigma > 0.0 else default_var


@dataclass(frozen=True, slots=True)
class GnssEpoch:
    """One fix against the INS before fusing: position innovation (NED m) and its S = H P H' + R,
    velocity innovation (N, E[, D] m/s) and its S (None without a usable velocity), and whether
    the fix contradicted the receiver's previous one (``GnssSelfCheck.contradicted``)."""

    t_s: float
    pos_ned_m: np.ndarray
    pos_s: np.ndarray
    vel_ned_mps: np.ndarray | None = None
    vel_s: np.ndarray | None = None
    contradicted: bool = False


class SpoofedTrack:
    """Where a spoofer put GNSS, as seen from the INS (see the module docstring)."""

    def __init__(self, params: NavParams) -> None:
        self._gate_p = params.gate_probability
        self._mark: GnssEpoch | None = None

    def clear(self) -> None:
        self._mark = None

    def note(self, epoch: GnssEpoch, rejected: bool) -> None:
        """A fix that failed its gate and contradicted its predecessor marks the track."""
        if rejected and epoch.contradicted:
            self._mark = epoch

    def continues(self, epoch: GnssEpoch) -> bool | None:
        """Does ``epoch`` lie on the marked track? None when nothing marked it."""
        b = self._mark
        if b is None:
            return None
        dt = epoch.t_s - b.t_s
        ref, cov = b.pos_ned_m.copy(), epoch.pos_s + b.pos_s
        if b.vel_ned_mps is not None and b.vel_s is not None:
            n = len(b.vel_ned_mps)
            ref[:n] += b.vel_ned_mps * dt
            cov[:n, :n] += b.vel_s * (dt * dt)
        d = epoch.pos_ned_m - ref
        stat, dof = float(d @ np.linalg.solve(cov, d)), len(d)
        if (epoch.vel_ned_mps is not None and epoch.vel_s is not None and b.vel_s is not None
                and b.vel_ned_mps is not None and len(epoch.vel_ned_mps) == len(b.vel_ned_mps)):
            dv = epoch.vel_ned_mps - b.vel_ned_mps
            stat += float(dv @ np.linalg.solve(epoch.vel_s + b.vel_s, dv))
            dof += len(dv)
        return stat <= chi2_threshold(self._gate_p, dof)
