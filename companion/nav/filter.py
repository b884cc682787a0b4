"""15-state closed-loop error-state Kalman filter: INS + GNSS + optical (+ baro, vehicle).

Prediction: the strapdown mechanization runs at IMU rate; the covariance is propagated
every ``params.cov_interval_s`` (0: every sample) with F evaluated at the current nominal
state and the interval's mean specific force, Phi and Qd from ``errormodel.discretize``.
Updates (one small module per aiding source in ``companion.nav.aiding``, every model with one
signature): the measurement is built at the nominal state, extended over the augmented states
and predicted at its own stamp; then chi-square gate, Joseph form and closed-loop feedback:
the error estimate corrects the INS and biases and is reset to zero (the attitude reset
Jacobian is taken as identity, a second-order effect).

Delayed measurements are fused at their own stamp by a rewind to a snapshot of the filter
and a replay of what followed it (``companion.nav.history``). Optional augmented states, the
correlated GNSS error and a wheel speed's scale error, are kept in
``companion.nav.augmented``; ``state().cov`` stays the 15x15 INS block.
"""

from __future__ import annotations

import contextlib
import logging
import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, replace
from enum import Enum
from typing import Any

import numpy as np

from companion.nav import earth
from companion.nav.aiding import (
    Measurement,
    Model,
    Nominal,
    Rejected,
    attitude,
    baro,
    gnss,
    optical,
    vehicle,
)
from companion.nav.augmented import AugmentedStates
from companion.nav.errormodel import (
    ATT,
    N_STATES,
    POS,
    VEL,
    AxisPsd,
    continuous_model,
    discretize_q,
    is_isotropic,
    noise_psd,
    state_noise_psd,
)
from companion.nav.evidence import BaroWitness, GnssEpoch, GnssSelfCheck, InsCredibility
from companion.nav.history import EPS_T, Event, History, ImuGap, ImuStep, Snapshot
from companion.nav.integrity import GnssIntegrity
from companion.nav.kalman import (
    PartResult,
    UpdateResult,
    chi2_threshold,
    inflate_leading,
    innovation_stats,
    joseph_update,
)
from companion.nav.params import NavParams
from companion.nav.rotations import quat_mult, quat_normalize, quat_to_euler, rotvec_to_quat
from companion.nav.strapdown import Strapdown
from companion.types import GnssFix, ImuSample, NavState, SpeedSample, VisionFix

__all__ = ["NavFilter", "PartResult", "UpdateResult"]

log = logging.getLogger(__name__)

BARO_INTERVAL_S = 1.0  # barometric heights fused at most this often (their error is slow)


class Source(Enum):
    """An aiding source; the value names it in results and counter keys."""

    GNSS = "gnss"
    VISION = "vision"
    HEADING = "heading"
    BARO = "baro"
    VEHICLE = "vehicle"
    SPEED = "speed"
    ATTITUDE = "attitude"


# sources fused as one model's measurement; GNSS (position and velocity parts, the integrity
# monitor) and the vehicle constraints (fused in turn) have their own paths
_MODELS: dict[Source, Model] = {
    Source.VISION: optical.vision_model,
    Source.HEADING: optical.heading_model,
    Source.BARO: baro.height_model,
    Source.SPEED: vehicle.speed_model,
    Source.ATTITUDE: attitude.attitude_model,
}


@dataclass(frozen=True, slots=True)
class Admission:
    """The integrity monitor's decision on a GNSS fix, kept so that a replay repeats it."""

    allowed: bool
    inflation: float  # P scale of a re-admission; 0 when the fix does not re-admit GNSS
    realign: bool = False  # an undecided inconsistency: the INS is re-aligned to this fix


@dataclass(frozen=True, slots=True)
class Fused:
    """A measurement as recorded in the history: re-applied (re-gated) on a replay."""

    t_s: float  # filter time it was fused at
    source: Source
    z: Any  # GnssFix, VisionFix, HeadingSample, ...: ``z.t_s`` is its own stamp
    admission: Admission | None = None  # GNSS only


@dataclass(frozen=True, slots=True)
class OpenedFix:
    """A vision fix fused after the INS's horizontal position and velocity variances were opened
    (``NavFilter.readmit_vision``); kept in the history as one, so a replay opens them again."""

    fix: VisionFix
    pos_var_m2: float  # added to the north and east position variances
    vel_var_m2ps2: float  # added to the north and east velocity variances

    @property
    def t_s(self) -> float:
        return self.fix.t_s


class NavFilter:
    """The navigation filter; see the module docstring for the algorithm."""

    def __init__(self, params: NavParams | None = None) -> None:
        self.params = params if params is not None else NavParams()
        self.integrity = GnssIntegrity(self.params)
        self.credibility = InsCredibility(self.params)  # evidence for the integrity verdict
        self.gnss_check = GnssSelfCheck(self.params)
        self.baro_witness = BaroWitness(self.params)
        self._gnss_height_t = -math.inf  # latest fused fix whose height the barometer accepted
        self.gnss_deweighted = False  # the last fix was fused de-weighted (``_baro_weighed``)
        self._baro_fused_t = -math.inf
        self._counters: Counter[str] = Counter()
        self._qc = noise_psd(self.params)
        self._q = state_noise_psd(self.params)
        self._q_turns = False  # per-axis PSDs: Q = G Qc G^T follows the attitude
        self._aug = AugmentedStates(self.params)
        self.ins: Strapdown | None = None
        self.p = np.zeros((self._aug.n, self._aug.n))
        self.ba = (0.0, 0.0, 0.0)
        self.bg = (0.0, 0.0, 0.0)
        self.t = math.nan
        self._acc = [0.0, 0.0, 0.0]  # specific-force increments in NED since the last P epoch
        self._acc_dt = 0.0
        self._f_ned = np.array([0.0, 0.0, -earth.GAMMA_E_MPS2])
        self._diverged = False
        self._replaying = False
        self._history = History(self.params.max_delay_s)
        self._dist0 = self._aug.embed(disturbance_covariance(self.params))  # integrity D0

    # ------------------------------------------------------------------ set-up
    def initialize(
        self,
        t_s: float,
        lat_rad: float,
        lon_rad: float,
        height_m: float,
        vel_ned_mps: np.ndarray,
        q_nb: np.ndarray,
        p0: np.ndarray | None = None,
        pos_from_gnss: bool = False,
    ) -> None:
        """Start the INS at a known state; P0 from params unless ``p0`` (15x15) is given.

        ``pos_from_gnss``: the start position is a GNSS fix (its cross-covariance with the
        GNSS error states: ``AugmentedStates.start``)."""
        vals = [t_s, lat_rad, lon_rad, height_m, *np.asarray(vel_ned_mps, dtype=float),
                *np.asarray(q_nb, dtype=float)]
        if len(vals) != 11 or not all(math.isfinite(v) for v in vals):
            raise ValueError("initialize: every input must be finite (3 velocities, 4 quaternion)")
        if abs(lat_rad) > math.pi / 2 - 1e-6:
            raise ValueError(f"initialize: latitude {lat_rad!r} rad is at or beyond a pole")
        if np.linalg.norm(q_nb) < 1e-6:
            raise ValueError("initialize: q_nb has zero norm")
        self.ins = Strapdown(lat_rad, lon_rad, height_m, vel_ned_mps, q_nb)
        p_ins = initial_covariance(self.params) if p0 is None else np.array(p0, dtype=float)
        if p_ins.shape != (N_STATES, N_STATES) or not np.isfinite(p_ins).all():
            raise ValueError("initialize: p0 must be a finite 15x15 matrix")
        self.p = self._aug.start(p_ins, pos_from_gnss)
        self.ba = (0.0, 0.0, 0.0)
        self.bg = (0.0, 0.0, 0.0)
        self.t = float(t_s)
        self._acc = [0.0, 0.0, 0.0]
        self._acc_dt = 0.0
        self._last_p_t = self.t
        self._diverged = False
        self._history.clear()
        self._new_epoch()
        self.integrity.set_time(self.t)
        self.credibility.restart(self.t)

    @property
    def initialized(self) -> bool:
        return self.ins is not None

    @property
    def counters(self) -> dict[str, int]:
        return dict(self._counters)

    @property
    def gnss_err_ned_m(self) -> np.ndarray:
        """Correlated GNSS error estimate, NED m (zero without GNSS error states)."""
        return self._aug.estimate.gnss_err_ned_m

    @property
    def speed_scale(self) -> float:
        """Wheel-speed scale error k estimate (zero without its state)."""
        return self._aug.estimate.speed_scale

    def _count(self, key: str, detail: str = "") -> None:
        if not self._replaying:
            self._counters[key] += 1
            log.debug("%s at t=%.4f %s", key, self.t, detail)

    # ------------------------------------------------------------------ prediction
    def set_imu_noise(self, accel_psd: AxisPsd, gyro_psd: AxisPsd) -> None:
        """White-noise PSDs of the IMU from now on ((m/s^2)^2/Hz, rad^2/s; one for all axes or
        one per body axis), e.g. measured from the data (``companion.nav.imunoise``); the bias
        and drift models are unchanged. Per-axis PSDs are resolved through the attitude at
        every covariance step; equal ones keep Q constant."""
        values = np.concatenate([np.atleast_1d(accel_psd), np.atleast_1d(gyro_psd)])
        if not (values.size in (2, 6) and np.all(np.isfinite(values)) and np.all(values > 0.0)):
            raise ValueError(f"set_imu_noise: PSDs must be finite and > 0, one or three each "
                             f"({accel_psd!r}, {gyro_psd!r})")
        self._propagate_p()  # the interval so far with the noise it had
        self._q_turns = not (is_isotropic(accel_psd) and is_isotropic(gyro_psd))
        self._qc = noise_psd(self.params, accel_psd, gyro_psd)
        self._q = state_noise_psd(self.params, accel_psd, gyro_psd)

    def predict(self, imu: ImuSample) -> bool:
        """Propagate with one IMU sample (rates over the interval since the last sample).

        The interval is taken from the timestamps (``dt_s`` is checked, not trusted), so a
        dropped sample is bridged by holding the rates. False if rejected (counted).
        """
        try:
            ax, ay, az = _floats3(imu.accel_mps2)
            wx, wy, wz = _floats3(imu.gyro_radps)
            dt = self._check_imu(imu.t_s, imu.dt_s, ax, ay, az, wx, wy, wz)
        except (TypeError, ValueError):
            return self._reject_imu("imu_bad_shape")
        if dt is None:
            return False
        self.credibility.imu(imu.t_s, dt, ax, ay, az)
        self._propagate(ImuStep(imu.t_s, (wx * dt, wy * dt, wz * dt),
                                (ax * dt, ay * dt, az * dt), dt))
        return True

    def predict_increments(
        self, t_s: float, dtheta_body_rad: np.ndarray, dvel_body_mps: np.ndarray
    ) -> bool:
        """Propagate with delta-angle / delta-velocity increments over (previous t, t_s]."""
        try:
            tx, ty, tz = _floats3(dtheta_body_rad)
            ux, uy, uz = _floats3(dvel_body_mps)
            gap = t_s - self.t if self.initialized and t_s > self.t else 1.0  # rates for checks
            dt = self._check_imu(t_s, 0.0, ux / gap, uy / gap, uz / gap, tx / gap, ty / gap,
                                 tz / gap)
        except (TypeError, ValueError):
            return self._reject_imu("imu_bad_shape")
        if dt is None:
            return False
        self.credibility.imu(t_s, dt, ux / dt, uy / dt, uz / dt)
        self._propagate(ImuStep(t_s, (tx, ty, tz), (ux, uy, uz), dt))
        return True

    def _reject_imu(self, reason: str) -> bool:
        self._count(reason)
        return False

    def _check_imu(self, t_s: float, dt_s: float, ax: float, ay: float, az: float,
                   wx: float, wy: float, wz: float) -> float | None:
        """Interval to integrate over, or None (rejection counted, gap handled)."""
        if self.ins is None:
            self._count("imu_not_initialized")
            return None
        isf = math.isfinite
        if not (isf(t_s) and isf(ax) and isf(ay) and isf(az) and isf(wx) and isf(wy)
                and isf(wz)):
            self._count("imu_not_finite")
            return None
        if not (isf(dt_s) and dt_s >= 0.0):
            self._count("imu_bad_dt")
            return None
        p = self.params
        if max(abs(ax), abs(ay), abs(az)) > p.max_accel_mps2:
            self._count("imu_accel_range")
            return None
        if max(abs(wx), abs(wy), abs(wz)) > p.max_gyro_radps:
            self._count("imu_gyro_range")
            return None
        gap = t_s - self.t
        if gap < 0.0:
            self._count("imu_time_backwards")
            return None
        if gap == 0.0:
            self._count("imu_time_repeat")
            return None
        if gap > p.max_imu_gap_s:
            self._count("imu_gap_reset", f"gap {gap:.3f} s")
            log.warning("IMU gap of %.3f s at t=%.3f: time base reset", gap, t_s)
            self._coast_gap(ImuGap(t_s, gap))
            return None
        return gap

    def _coast_gap(self, gap: ImuGap) -> None:
        """Bridge an IMU outage, P grown over it: up to ``imu_gap_hold_max_s`` with the last
        rates and specific force held (``Strapdown.bridge``), P opened by their unknown change
        over the gap (a change growing linearly across it moves the attitude and velocity by
        half the change times the gap); a longer one dead-reckoned at constant velocity and
        attitude."""
        self._history.record(gap)
        self._propagate_p()
        self._propagate_p_over(gap.gap_s, self._f_ned)
        p = self.params
        if gap.gap_s <= p.imu_gap_hold_max_s:
            self.ins.bridge(gap.gap_s)
            half_s = 0.5 * gap.gap_s
            self.p[ATT, ATT] += np.eye(3) * (p.imu_gap_rate_sigma_radps * half_s) ** 2
            self.p[VEL, VEL] += np.eye(3) * (p.imu_gap_accel_sigma_mps2 * half_s) ** 2
        else:
            self.ins.coast(gap.gap_s)
        self.t = gap.t_s
        self._last_p_t = gap.t_s
        self._new_epoch()

    def _propagate(self, step: ImuStep) -> None:
        """Bias-correct raw increments, integrate, accumulate for P (hot path)."""
        self._history.record(step)
        t_s, dth, dv, dt = step.t_s, step.dtheta, step.dvel, step.dt
        bg, ba = self.bg, self.ba
        fn, fe, fd = self.ins.step(
            (dth[0] - bg[0] * dt, dth[1] - bg[1] * dt, dth[2] - bg[2] * dt),
            (dv[0] - ba[0] * dt, dv[1] - ba[1] * dt, dv[2] - ba[2] * dt),
            dt,
        )
        acc = self._acc
        acc[0] += fn
        acc[1] += fe
        acc[2] += fd
        self._acc_dt += dt
        self.t = t_s
        if t_s - self._last_p_t >= self.params.cov_interval_s or self._history.epoch_full:
            self._propagate_p()
            self._new_epoch()

    def _propagate_p(self) -> None:
        dt = self._acc_dt
        if dt <= 0.0:
            return
        self._f_ned = np.array(self._acc) / dt
        self._propagate_p_over(dt, self._f_ned)
        self._acc = [0.0, 0.0, 0.0]
        self._acc_dt = 0.0
        self._last_p_t = self.t
        self.integrity.set_time(self.t)  # so that "lost" shows without a state() call

    def _transition(self, dt: float, f_ned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Phi and Qd of the 15 INS error states over ``dt``."""
        ins = self.ins
        f, g = continuous_model(ins.lat, ins.h, ins.v, ins.c_nb(), f_ned, self.params)
        q = self._q
        if self._q_turns:  # body-frame noise per axis, resolved at this attitude
            q = g @ self._qc @ g.T
        return discretize_q(f, q, dt, self.params.discretization)

    def _propagate_p_over(self, dt: float, f_ned: np.ndarray) -> None:
        phi, qd = self._aug.propagate(*self._transition(dt, f_ned), dt)
        p = phi @ self.p @ phi.T + qd
        self.p = 0.5 * (p + p.T)
        self._check_health()

    def _check_health(self) -> None:
        d = self.p.diagonal()
        bad = not (np.isfinite(d).all() and (d > 0.0).all()
                   and d[:3].max() < self.params.max_pos_sigma_m**2)
        if bad and not self._diverged:
            self._count("filter_diverged")
            log.error("navigation filter diverged at t=%.3f", self.t)
        self._diverged = bad

    # ------------------------------------------------------------------ history
    def _new_epoch(self) -> None:
        self._history.open_epoch(Snapshot(self.t, self.ins.snapshot(), self.ba, self.bg,
                                          self.p.copy(), self._last_p_t, self._f_ned,
                                          self._aug.estimate))

    def _restore(self, snap: Snapshot) -> None:
        self.t = snap.t_s
        self.ins.restore(snap.ins)
        self.ba, self.bg = snap.ba, snap.bg
        self.p = snap.p.copy()
        self._last_p_t = snap.last_p_t_s
        self._f_ned = snap.f_ned
        self._aug.estimate = snap.augmented
        self._acc = [0.0, 0.0, 0.0]
        self._acc_dt = 0.0

    def _replay(self, events: list[Event]) -> None:
        """Re-apply recorded events (recorded anew, not counted again)."""
        self._replaying = True
        try:
            for event in events:
                if isinstance(event, ImuStep):
                    self._propagate(event)
                elif isinstance(event, ImuGap):
                    self._coast_gap(event)
                else:
                    self._apply(event.source, event.z, event.admission)
        finally:
            self._replaying = False

    # ------------------------------------------------------------------ updates
    def update_gnss(self, fix: GnssFix) -> UpdateResult:
        """Fuse a GNSS position (3) and, when finite, velocity (3), each with its own gate; a
        fix the barometer contradicts is de-weighted first (``_baro_weighed``). Without
        ``gnss_receiver_vel_sigma`` the receiver's velocity accuracy is set aside for the
        configured one, here, before any check or test uses it."""
        if not self.params.gnss_receiver_vel_sigma and math.isfinite(fix.sigma_vel_mps):
            fix = replace(fix, sigma_vel_mps=math.nan)
        try:
            gnss.check_fix(fix)
        except Rejected as e:  # the reason _fuse would give, checked once
            self.gnss_deweighted = False
            return self._rejected("gnss", e.reason if self.initialized else "not_initialized")
        original = fix
        self.gnss_check.push(fix)
        fix = self._baro_weighed(fix)
        self.gnss_deweighted = fix is not original
        if self.gnss_deweighted and not self.credibility.doubts(fix.t_s):
            # a credible INS coasts (the barometer holds the height) rather than take it
            return self._rejected("gnss", "baro_contradicted")
        result = self._fuse(Source.GNSS, fix)
        if result.accepted and not self.gnss_deweighted:
            self._gnss_height_t = max(self._gnss_height_t, fix.t_s)
        return result

    def _baro_weighed(self, fix: GnssFix) -> GnssFix:
        """The fix as fused while the barometer shows the receiver's height d metres off
        (``evidence.BaroWitness.error_m``): a receiver that far off is not assumed good on any
        axis, so sigma_h and sigma_v become hypot(sigma, d), its velocity sigma
        hypot(sigma_vel, d / integrity_evidence_s) (the erle log's glitch reported 72 m/s), and
        ``error_floor_m`` = d: the glitch is one slowly varying error, not white noise that
        dozens of fixes average away."""
        d = self.baro_witness.check(fix)
        if not d:
            return fix
        self._count("gnss_baro_deweighted", f"{d:.1f} m")
        p = self.params

        def raised(sigma: float, default_var: float, by: float) -> float:
            return math.hypot(sigma if math.isfinite(sigma) else math.sqrt(default_var), by)

        return replace(fix, sigma_h_m=raised(fix.sigma_h_m, p.gnss_pos_var_ned_m2[0], d),
                       sigma_v_m=raised(fix.sigma_v_m, p.gnss_pos_var_ned_m2[2], d),
                       sigma_vel_mps=raised(fix.sigma_vel_mps, p.gnss_vel_var_m2ps2,
                                            d / p.integrity_evidence_s),
                       error_floor_m=d)

    def baro(self, t_s: float, alt_m: float) -> UpdateResult | None:
        """A barometric altitude (m, on the barometer's own datum): the witness of GNSS height
        always; while no fix with a height the barometer accepted has been fused for
        ``integrity_lost_s``, fused with its climb rate (``update_baro``, at most once per
        ``BARO_INTERVAL_S``) with the variance its agreement with GNSS showed. None when not
        fused."""
        w = self.baro_witness
        w.baro(t_s, alt_m)
        height_m = w.height_m(alt_m)
        if (height_m is None or not self.initialized
                or t_s - self._gnss_height_t <= self.params.integrity_lost_s
                or t_s - self._baro_fused_t < BARO_INTERVAL_S):
            return None
        self._baro_fused_t = t_s
        climb_mps, climb_var = w.climb_mps()
        # in a glitch (GNSS height shown off) a refused height means the INS's is the one off
        return self._fuse(Source.BARO, baro.HeightSample(
            t_s, height_m, self.params.baro_var_m2 + w.agreement_var_m2, climb_mps, climb_var,
            realign_if_refused=w.error_m(t_s) > 0.0))

    def _realign_height(self, z: baro.HeightSample) -> None:
        """Move the INS height (and vertical velocity, with a climb rate) onto the barometer's,
        their variances to its, their correlations dropped: while GNSS height is shown off by
        the barometer, a barometric height the gate refuses means the INS height ran away
        (the erle ``_181_gpsglitch`` log: 46 Hz, vibrating), as ``_realign`` for GNSS."""
        rows = [(2, -(z.height_m - self.ins.h), z.var_m2)]  # dp_D = -(h_true - h_est)
        if math.isfinite(z.climb_mps) and math.isfinite(z.climb_var_m2ps2):
            rows.append((5, -z.climb_mps - self.ins.vel_ned()[2], z.climb_var_m2ps2))
        dx = np.zeros(self._aug.n)
        for i, err, var in rows:
            self.p[i, :] = 0.0
            self.p[:, i] = 0.0
            self.p[i, i] = var
            dx[i] = err
        self._correct(dx)
        self._count("baro_realigned")

    def confirm_gnss(self) -> None:
        """An independent check (vision against GNSS directly) finds GNSS consistent again; the
        integrity monitor may re-admit it after a consistent run (``GnssIntegrity``)."""
        self.integrity.confirm_independent()

    def update_vision(self, fix: VisionFix) -> UpdateResult:
        """Fuse a map-matching fix (north, east and heading when finite) at ``fix.t_s``."""
        return self._fuse(Source.VISION, fix, optical.check_fix)

    def update_heading(self, t_s: float, heading_rad: float, var_rad2: float) -> UpdateResult:
        """Fuse an absolute heading (the paper's optical v7 measurement)."""
        return self._fuse(Source.HEADING, optical.HeadingSample(t_s, heading_rad, var_rad2))

    def update_baro(self, t_s: float, height_m: float, var_m2: float) -> UpdateResult:
        """Fuse a barometric height, already referenced to the ellipsoid."""
        return self._fuse(Source.BARO, baro.HeightSample(t_s, height_m, var_m2))

    def update_attitude(self, t_s: float, euler_rad: np.ndarray) -> UpdateResult:
        """Fuse the autopilot's roll, pitch (and yaw) at ``t_s`` (``attitude.attitude_model``;
        ``params.attitude_aiding`` says which). Counted ``attitude_accepted`` / ``_gate``."""
        return self._fuse(Source.ATTITUDE, attitude.AttitudeFix(
            t_s, tuple(float(v) for v in np.asarray(euler_rad, dtype=float).ravel())))

    def inflate_attitude(self, var_rad2: float) -> None:
        """Add ``var_rad2`` to the variance of each attitude error axis: the INS attitude is
        known to be further off than P says (the autopilot's attitude, from its full-rate IMU,
        disagreed beyond the gate several times running); the next attitude update then pulls
        it back instead of being refused."""
        if not (self.initialized and math.isfinite(var_rad2) and var_rad2 > 0.0):
            raise ValueError(f"inflate_attitude: needs a running filter and a variance > 0, "
                             f"got {var_rad2!r}")
        self._propagate_p()
        self.p[ATT, ATT] += np.eye(3) * var_rad2
        self._count("attitude_inflated")

    def readmit_vision(self, fix: VisionFix, pos_var_m2: float, vel_var_m2ps2: float
                       ) -> UpdateResult:
        """Fuse ``fix`` at its own time after adding ``pos_var_m2`` to the north and east
        position variances and ``vel_var_m2ps2`` to the north and east velocity variances: the
        INS is known to be further off than P says (vision fixes it refused agreed with one
        another, ``companion.nav.readmission``). Counted ``vision_inflated``."""
        if not (math.isfinite(pos_var_m2) and math.isfinite(vel_var_m2ps2)
                and pos_var_m2 >= 0.0 and vel_var_m2ps2 >= 0.0):
            raise ValueError(f"readmit_vision: needs finite variances >= 0, got "
                             f"{pos_var_m2!r}, {vel_var_m2ps2!r}")
        return self._fuse(Source.VISION, OpenedFix(fix, pos_var_m2, vel_var_m2ps2),
                          lambda z: optical.check_fix(z.fix))

    def update_vehicle(self, decision: vehicle.VehicleDecision) -> UpdateResult:
        """Apply the enabled ground-vehicle constraints for one epoch
        (``vehicle.constraint_models``). Each constraint is gated and counted on its own
        (``nhc_accepted``, ``zupt_gate``, ...). Nothing enabled applies: not accepted, reason
        ``vehicle_none``, not counted."""
        return self._fuse(Source.VEHICLE, decision)

    def update_speed(self, t_s: float, speed_mps: float, sigma_mps: float) -> UpdateResult:
        """Fuse a wheeled vehicle's measured forward speed (odometer, wheel speed) at ``t_s``:
        the no-slip point's velocity along the vehicle's x axis, signed, 1-sigma
        ``sigma_mps`` (``vehicle.speed_model``). Counted ``speed_accepted`` / ``speed_gate``."""
        return self._fuse(Source.SPEED, SpeedSample(t_s, speed_mps, sigma_mps))

    def _rejected(self, kind: str, reason: str, innov: np.ndarray | None = None
                  ) -> UpdateResult:
        self._count(reason if reason.startswith(kind) else f"{kind}_{reason}")
        return UpdateResult(False, math.nan, 0, reason,
                            innov if innov is not None else np.zeros(0))

    def _fuse(self, source: Source, z: Any, check: Callable[[Any], None] | None = None
              ) -> UpdateResult:
        """Route measurement ``z`` to now, or to its own time in the history (delayed).
        ``check`` rejects input that no state could use, before any rewind."""
        kind = source.value
        if not self.initialized:
            return self._rejected(kind, "not_initialized")
        if check is not None:
            try:
                check(z)
            except Rejected as e:
                return self._rejected(kind, e.reason)
        t_m = z.t_s
        if not math.isfinite(t_m):
            return self._rejected(kind, "bad_time")
        if t_m > self.t + self.params.max_imu_gap_s:
            return self._rejected(kind, "from_future")
        if t_m >= self.t - EPS_T:
            return self._apply(source, z)
        rewound = self._history.rewind(t_m)
        if rewound is None:
            return self._rejected(kind, "too_late")
        snapshot, before, after = rewound
        self._restore(snapshot)
        self._replay(before)
        result = self._apply(source, z)
        self._replay(after)
        self._count(f"{kind}_delayed")
        return result

    def _apply(self, source: Source, z: Any, admission: Admission | None = None
               ) -> UpdateResult:
        """Fuse at the current state and record it. ``admission``: the GNSS decision on a
        replay."""
        self._propagate_p()
        if source is Source.GNSS:
            result, admission = self._apply_gnss(z, admission)
        elif source is Source.VEHICLE:
            result = self._apply_vehicle(z)
        else:
            result = self._apply_model(source, z)
        self._history.record(Fused(self.t, source, z, admission))
        return result

    def _measure(self, model: Model, z: Any) -> Measurement:
        """``model``'s measurement at the current nominal state, over all the states."""
        x = Nominal(self.ins, self.bg, self._aug.estimate.speed_scale)
        return self._aug.extend(model(x, z, self.params))

    def _apply_model(self, source: Source, z: Any) -> UpdateResult:
        if isinstance(z, OpenedFix):
            self._open_horizontal(z.pos_var_m2, z.vel_var_m2ps2)
            z = z.fix
        try:
            m = self._measure(_MODELS[source], z)
        except Rejected as e:
            return self._rejected(source.value, e.reason)
        self._align_to_stamp([m], z.t_s)
        result = self._gated_update(source.value, [m])
        if source is Source.BARO and not result.accepted and z.realign_if_refused:
            self._realign_height(z)
        if source is Source.VISION and result.accepted:
            self.integrity.note_independent_fix()
            self.credibility.aided(z.t_s)
        return result

    def _apply_gnss(self, fix: GnssFix, admission: Admission | None
                    ) -> tuple[UpdateResult, Admission]:
        """Integrity decision (kept on a replay), then each part gated and fused on its own."""
        if fix.error_floor_m > 0.0:
            self._floor_horizontal(fix.error_floor_m)
        parts = [self._measure(gnss.position_model, fix)]
        with contextlib.suppress(Rejected):  # a fix without a usable velocity: position only
            parts.append(self._measure(gnss.velocity_model, fix))
        self._align_to_stamp(parts, fix.t_s)
        stats = [innovation_stats(self.p, m.h, m.r, m.innovation) for m in parts]
        if admission is None:
            p_d = self.p + self._dist0  # could an unmodelled INS upset explain it?
            nis_d = [_nis(innovation_stats(p_d, m.h, m.r, m.innovation), m) for m in parts]
            allowed = self.integrity.assess(
                fix.t_s, [_nis(s, m) for s, m in zip(stats, parts, strict=True)],
                fix.sigma_h_m, nis_d, self.credibility.doubts(fix.t_s),
                self.gnss_check.doubts(fix.t_s),
                _epoch(fix.t_s, parts, stats, self.gnss_check.contradicted))
            admission = Admission(allowed, self.integrity.inflation
                                  if self.integrity.readmitted else 0.0,
                                  self.integrity.realign)
        if admission.realign:
            return self._realign(parts, stats), admission
        if admission.inflation > 0.0:
            self._count("gnss_readmitted")
            if admission.inflation > 1.0:  # drift: the INS covariance was too small for GNSS
                self.p = inflate_leading(self.p, N_STATES, admission.inflation)
                self._count("gnss_readmitted_inflated")
                stats = [innovation_stats(self.p, m.h, m.r, m.innovation) for m in parts]
        if not admission.allowed:
            innov = np.concatenate([m.innovation for m in parts])
            return self._rejected("gnss", "integrity", innov), admission
        result = self._gated_update("gnss", parts, stats)
        if result.accepted:
            self.credibility.aided(fix.t_s)
        return result, admission

    def _floor_horizontal(self, sigma_m: float) -> None:
        """Keep the horizontal position variance at least ``sigma_m``^2 (both axes scaled with
        their cross terms, ``inflate_leading``): see ``GnssFix.error_floor_m``."""
        var = float(max(self.p[0, 0], self.p[1, 1]))
        if var < sigma_m * sigma_m:
            self.p = inflate_leading(self.p, 2, sigma_m * sigma_m / max(var, 1e-12))

    def _open_horizontal(self, pos_var_m2: float, vel_var_m2ps2: float) -> None:
        """Add the variances to the north and east position and velocity errors (a PSD
        addition: P stays positive definite, its cross terms are kept)."""
        for i, var in ((POS.start, pos_var_m2), (POS.start + 1, pos_var_m2),
                       (VEL.start, vel_var_m2ps2), (VEL.start + 1, vel_var_m2ps2)):
            self.p[i, i] += var
        self._count("vision_inflated")

    def _realign(self, parts: list[Measurement], stats: list) -> UpdateResult:
        """Follow GNSS after an undecided inconsistency (``GnssIntegrity``, "Verdict"): the INS
        position and velocity are moved onto the fix (the whole innovation; its H blocks are
        unit rows), their covariance becomes the fix's, their correlations are dropped, and
        the attitude block is widened by D0 so that the fixes that follow can correct the tilt
        that made the INS diverge. ArduPilot EKF3 does the same when it resets to GPS."""
        dx = np.zeros(self._aug.n)
        p = self.p
        kept_var = p.diagonal()[:6].copy()  # of a component the fix does not give (vd)
        p[:6, :] = 0.0
        p[:, :6] = 0.0
        observed = np.zeros(6, dtype=bool)
        for m in parts:
            blk = POS if m.kind == "gnss_pos" else VEL
            h_blk = m.h[:, blk]
            dx[blk] += h_blk.T @ m.innovation
            p[blk, blk] += h_blk.T @ m.r @ h_blk
            observed[blk] |= h_blk.any(axis=0)
        for i in np.flatnonzero(~observed):
            p[i, i] = kept_var[i]
        p[ATT, ATT] += self._dist0[ATT, ATT]
        self.p = 0.5 * (p + p.T)
        self._correct(dx)
        self.credibility.aided(self.t)
        self._count("gnss_realigned")
        innov = np.concatenate([m.innovation for m in parts])
        nis = sum(st[2] for st in stats if st is not None)
        return UpdateResult(True, nis, len(innov), "gnss_realigned", innov,
                            tuple(PartResult(m.kind, True, st[2] if st is not None else math.nan,
                                             len(m.innovation), "gnss_realigned")
                                  for m, st in zip(parts, stats, strict=True)))

    def _apply_vehicle(self, decision: vehicle.VehicleDecision) -> UpdateResult:
        """Each constraint fused in turn, built from the state the previous one corrected
        (independent measurements: sequential updates equal one batch)."""
        results = []
        for model in vehicle.constraint_models(decision, self.params):
            m = self._measure(model, decision)
            results.append(self._gated_update(m.kind, [m]))
        if not results:
            return UpdateResult(False, math.nan, 0, "vehicle_none")
        return UpdateResult(any(r.accepted for r in results), sum(r.nis for r in results),
                            sum(r.dof for r in results),
                            ",".join(r.reason for r in results if r.reason),
                            np.concatenate([r.innovation for r in results]),
                            tuple(p for r in results for p in r.parts))

    def _align_to_stamp(self, parts: list[Measurement], t_m: float) -> None:
        """Predict position (and velocity) rows at the measurement's own stamp.

        A measurement is fused at the IMU sample at or before its stamp (or the latest one),
        up to one IMU interval off: at 20 m/s and 100 Hz that is 0.2 m of along-track bias,
        so the innovation takes the INS position at t_m, p + v (t_m - t), velocity
        v + a (t_m - t), a = f + g from the last covariance interval (a wheel speed through its
        H's velocity columns), and for vision and the autopilot's attitude also the attitude
        turned by the body rate over t_m - t (first order). Other kinds (heading, height) are
        fused at the IMU sample.
        """
        lead = t_m - self.t
        if lead == 0.0 or abs(lead) > self.params.max_imu_gap_s:
            return
        v = np.array(self.ins.v)
        for m in parts:
            if m.kind in ("vision", "attitude"):
                # the INS at the stamp: moved by v lead and turned by the body rate (NED) times
                # lead; h(x at t_m) ~ h(x) + H_pos v lead + H_att w lead, so the ground point's
                # attitude columns (agl x rate: 2 m at 750 m, 0.3 rad/s, 10 ms) are included,
                # and an attitude sample is compared with the INS turned to its stamp
                w_ned = self.ins.c_nb() @ np.asarray(self.ins.w_body, dtype=float)
                m.innovation = m.innovation - (m.h[:, POS] @ v + m.h[:, ATT] @ w_ned) * lead
            elif m.kind in ("gnss_vel", "speed"):
                acc = self._f_ned + np.array([0.0, 0.0, earth.gravity_mps2(self.ins.lat,
                                                                           self.ins.h)])
                if m.kind == "speed":  # the velocity at the stamp, through the speed's H
                    m.innovation = m.innovation - m.h[:, VEL] @ acc * lead
                else:
                    m.innovation = m.innovation - acc[:len(m.innovation)] * lead
            elif m.kind == "gnss_pos":  # N, E, D
                m.innovation = m.innovation - v[:len(m.innovation)] * lead

    def _gated_update(self, kind: str, parts: list[Measurement],
                      part_stats: list | None = None) -> UpdateResult:
        """Gate each part on its own chi-square test; fuse the parts that pass together.

        A GNSS velocity upset (a bump the error model does not cover) then leaves the position
        fused, and a position glitch leaves the velocity.
        """
        innov_all = np.concatenate([m.innovation for m in parts])
        if part_stats is None:
            part_stats = [innovation_stats(self.p, m.h, m.r, m.innovation) for m in parts]
        results: list[PartResult] = []
        passed: list[Measurement] = []
        for m, st in zip(parts, part_stats, strict=True):
            n = len(m.innovation)
            nis = st[2] if st is not None else math.nan
            reason = ""
            if st is None:
                reason = f"{m.kind}_not_pd"
            elif not nis <= chi2_threshold(self.params.gate_probability, n):
                reason = f"{m.kind}_gate"
            if reason:
                self._count(reason, f"nis {nis:.1f}")
            else:
                passed.append(m)
            results.append(PartResult(m.kind, not reason, nis, n, reason))
        refused = ",".join(r.reason for r in results if r.reason)
        if not passed:
            total = sum(r.nis for r in results)
            return UpdateResult(False, total, len(innov_all), refused, innov_all, tuple(results))
        if len(passed) == 1:
            h, r = passed[0].h, passed[0].r
            stats = part_stats[parts.index(passed[0])]
            innov = passed[0].innovation
        else:
            h = np.vstack([m.h for m in passed])
            r = _block_diag([m.r for m in passed])
            innov = np.concatenate([m.innovation for m in passed])
            stats = innovation_stats(self.p, h, r, innov)
        upd = None if stats is None else joseph_update(self.p, h, r, innov, stats[0], stats[1])
        if upd is None:
            self._count(f"{kind}_not_pd")
            results = [PartResult(x.kind, False, x.nis, x.dof, x.reason or f"{kind}_not_pd")
                       for x in results]
            return UpdateResult(False, math.nan, len(innov_all), f"{kind}_not_pd", innov_all,
                                tuple(results))
        dx, self.p = upd
        self._correct(dx)
        self._count(f"{kind}_accepted")
        if len(parts) > 1:
            for m in passed:
                self._count(f"{m.kind}_accepted")
        return UpdateResult(True, stats[2], len(innov), refused, innov_all, tuple(results))

    def _correct(self, dx: np.ndarray) -> None:
        """Closed-loop feedback of the error estimate into the INS (then dx is zero)."""
        ins = self.ins
        ins.lat, ins.lon, ins.h = earth.offset_geodetic(ins.lat, ins.lon, ins.h,
                                                        [float(v) for v in dx[:3]])
        ins.v = [ins.v[i] + float(dx[3 + i]) for i in range(3)]
        q = quat_normalize(quat_mult(rotvec_to_quat(dx[6:9]), np.array(ins.q)))
        ins.q = [float(v) for v in q]
        self.ba = tuple(self.ba[i] + float(dx[9 + i]) for i in range(3))
        self.bg = tuple(self.bg[i] + float(dx[12 + i]) for i in range(3))
        self._aug.correct(dx)

    # ------------------------------------------------------------------ output
    def covariance(self) -> np.ndarray:
        """15x15 INS P at the current time (pending interval propagated on a copy, schedule
        unchanged); the augmented states are block-diagonal in Phi, so this is their block."""
        p_ins = self.p[:N_STATES, :N_STATES]
        if self._acc_dt <= 0.0:
            return p_ins.copy()
        phi, qd = self._transition(self._acc_dt, np.array(self._acc) / self._acc_dt)
        p = phi @ p_ins @ phi.T + qd
        return 0.5 * (p + p.T)

    def gnss_error_covariance(self) -> np.ndarray:
        """3x3 covariance of ``gnss_err_ned_m`` at the last covariance epoch (augmented only)."""
        return self._aug.gnss_error_covariance(self.p)

    def state(self) -> NavState:
        if self.ins is None:
            raise RuntimeError("NavFilter.state() before initialize()")
        ins = self.ins
        q = ins.q_nb()
        self.integrity.set_time(self.t)
        return NavState(
            t_s=self.t,
            lat_deg=math.degrees(ins.lat),
            lon_deg=math.degrees(ins.lon),
            height_m=ins.h,
            vel_ned_mps=ins.vel_ned(),
            q_nb=q,
            euler_rad=quat_to_euler(q),
            accel_bias_mps2=np.array(self.ba),
            gyro_bias_radps=np.array(self.bg),
            cov=self.covariance(),
            health={"filter": "diverged" if self._diverged else "ok",
                    "gnss": self.integrity.status},
        )


def initial_covariance(params: NavParams) -> np.ndarray:
    """Diagonal P0 from the initial sigmas in params (eq. 5 order)."""
    s = [*params.init_pos_sigma_ned_m, *[params.init_vel_sigma_mps] * 3,
         params.init_level_sigma_rad, params.init_level_sigma_rad, params.init_heading_sigma_rad,
         *[params.init_accel_bias_sigma_mps2] * 3, *[params.init_gyro_bias_sigma_radps] * 3]
    return np.diag(np.square(s))


def disturbance_covariance(params: NavParams) -> np.ndarray:
    """D0: the unmodelled attitude and velocity upset the integrity monitor allows the INS
    between two fixes when it classifies the onset of an inconsistency (docs/filter.md)."""
    d = np.zeros((N_STATES, N_STATES))
    d[ATT, ATT] = np.eye(3) * params.integrity_disturbance_att_rad**2
    d[VEL, VEL] = np.eye(3) * params.integrity_disturbance_vel_mps**2
    return d


def _floats3(v: Any) -> list[float]:
    """Three Python floats from an array or sequence (ValueError/TypeError otherwise)."""
    out = v.tolist() if isinstance(v, np.ndarray) else list(v)
    if len(out) != 3:
        raise ValueError("needs 3 numbers")
    return out  # non-numbers raise TypeError in the finiteness check


def _nis(stats: tuple | None, m: Measurement) -> tuple[float, int]:
    """(NIS, dof) of a part for the integrity monitor; NaN when S is not positive definite."""
    return (stats[2] if stats is not None else math.nan, len(m.innovation))


def _epoch(t_s: float, parts: list[Measurement], stats: list, contradicted: bool
           ) -> GnssEpoch | None:
    """The fix's innovations and their S for the integrity monitor's spoofed-track test."""
    got = {m.kind: (m.innovation, st[0]) for m, st in zip(parts, stats, strict=True)
           if st is not None}
    if "gnss_pos" not in got:
        return None
    vel, vel_s = got.get("gnss_vel", (None, None))
    return GnssEpoch(t_s, *got["gnss_pos"], vel, vel_s, contradicted)


def _block_diag(blocks: list[np.ndarray]) -> np.ndarray:
    """Block-diagonal R of independent parts (scipy.linalg.block_diag costs ~0.2 ms here)."""
    n = sum(b.shape[0] for b in blocks)
    out = np.zeros((n, n))
    i = 0
    for b in blocks:
        k = b.shape[0]
        out[i:i + k, i:i + k] = b
        i += k
    return out
