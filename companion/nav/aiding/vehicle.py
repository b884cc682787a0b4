"""Ground-vehicle motion constraints: non-holonomic (NHC), zero velocity (ZUPT), zero rate (ZARU),
and the one measurement a wheeled vehicle adds: its forward speed (odometer, wheel speed).

Valid only for a wheeled vehicle on the ground (a car, a UAV taxiing on its wheels); never in
flight: a flying vehicle side-slips and climbs. Opt-in through ``NavParams.vehicle_*``.

Frames: the IMU body frame b (FRD, the filter's) and the vehicle frame v (FRD: x forward along
the wheels' rolling direction, z down normal to the axles). ``C_vb`` rotates body vectors into
the vehicle frame (the IMU mounting rotation). ``l_b`` is the lever arm from the IMU to the
point whose lateral and vertical velocity is zero (the rear-axle centre), body frame.

Error state (``companion.nav.errormodel``): true minus estimate, C_nb_true = (I + [phi x])
C_nb_est, measured rate w = w_true + b_g. With v_b = C_bn v_n and C_bn_true = C_bn (I - [phi x]):

* NHC (Groves 2013 section 15.4.1; Shin 2005, UCGE report 20219): the velocity of the
  constrained point in the vehicle frame is v_v = C_vb (C_bn v_n + w_b x l_b), with
  pseudo-measurement v_v,y = v_v,z = 0; to first order
  dv_v = C_vb C_bn dv_n + C_vb C_bn [v_n x] phi + C_vb [l_b x] db_g,
  so H = rows y, z of [0, C_vb C_bn, C_vb C_bn [v_n x], 0, C_vb [l_b x]];
* forward speed (odometry, Groves 2013 ch. 6; the section is not checked): the same point's
  v_v,x is measured (signed: negative when reversing) with a relative scale error k,
  s = (1 + k) v_v,x: nu = s - (1 + k) v_v,x, H = (1 + k) x row x of the NHC matrix, and, when
  k is a state, v_v,x on it. NHC bounds the drift across the track; only this observes the
  drift along it;
* ZUPT (Groves section 15.3.2): at rest v_n = 0, H = [0, I, 0, 0, 0];
* ZARU (Groves section 15.3.3): at rest the bias-free rate is the Earth rate C_bn w_ie^n, so
  the mean raw gyro over a rest interval measures b_g: nu = w_mean - C_bn w_ie^n - b_g_est,
  H = [0, 0, 0, 0, I] (the phi term, |w_ie| |phi|, is below 1e-6 rad/s and neglected).

Stationarity (Groves section 15.3.1): the IMU's specific force and rate are averaged over each
constraint interval (0.1 s by default), and the vehicle is at rest when, over the last
``vehicle_rest_window_s``, the spread (standard deviation) of those interval means stays below
``vehicle_rest_accel_std_mps2`` and ``vehicle_rest_gyro_std_radps`` on every axis. Interval
means, not raw samples: an idling engine shakes a roof-mounted consumer IMU more, sample to
sample, than smooth driving does (docs/filter.md), while driving moves the 0.1 s means by far
more than the idle does. A vehicle at constant velocity on a perfectly smooth road is
indistinguishable from rest for any IMU-only test: the ZUPT's chi-square gate is the guard.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from companion.nav import earth
from companion.nav.aiding import Measurement, Model, Nominal, Rejected
from companion.nav.errormodel import ATT, BG, N_STATES, VEL
from companion.nav.params import NavParams
from companion.nav.rotations import euler_to_dcm, skew
from companion.nav.strapdown import Strapdown
from companion.types import ImuSample, SpeedSample

MAX_SPEED_MPS = 100.0  # a wheel speed above this is a broken sensor, not a car


def mount_dcm(params: NavParams) -> np.ndarray:
    """C_vb from the IMU's mounting angles relative to the vehicle (ZYX roll, pitch, yaw)."""
    return euler_to_dcm(*params.vehicle_imu_mount_rpy_rad)


def _vehicle_velocity(ins: Strapdown, params: NavParams) -> tuple[np.ndarray, np.ndarray]:
    """The no-slip point's velocity in the vehicle frame and its 3 x N H (module docstring)."""
    c_vb = mount_dcm(params)
    c_bn = ins.c_nb().T
    v_n = ins.vel_ned()
    lever_b = np.asarray(params.lever_arm_nhc_body_m, dtype=float)
    w_b = np.asarray(ins.w_body, dtype=float)
    v_v = c_vb @ (c_bn @ v_n + np.cross(w_b, lever_b))
    c_vn = c_vb @ c_bn
    h = np.zeros((3, N_STATES))
    h[:, VEL] = c_vn
    h[:, ATT] = c_vn @ skew(v_n)
    h[:, BG] = c_vb @ skew(lever_b)
    return v_v, h


def nhc_model(x: Nominal, z: VehicleDecision, params: NavParams) -> Measurement:
    """Zero lateral and vertical velocity of the constrained point (module docstring)."""
    v_v, h = _vehicle_velocity(x.ins, params)
    r = np.diag([params.vehicle_nhc_lateral_sigma_mps**2, params.vehicle_nhc_vertical_sigma_mps**2])
    return Measurement("nhc", -v_v[1:], h[1:], r)


@dataclass(slots=True)
class SpeedMeasurement(Measurement):
    """A wheel speed's measurement with the predicted true forward speed v_v,x: the H column of
    its scale error k, placed by ``companion.nav.augmented`` when k is a state."""

    v_forward_mps: float = 0.0


def speed_model(x: Nominal, z: SpeedSample, params: NavParams) -> SpeedMeasurement:
    """Measured forward speed of the constrained point (odometer or wheel speed), signed, with
    the scale error estimate ``x.speed_scale``."""
    if not math.isfinite(z.speed_mps) or abs(z.speed_mps) > MAX_SPEED_MPS:
        raise Rejected("speed_out_of_range")
    if not (math.isfinite(z.sigma_mps) and z.sigma_mps > 0.0):
        raise Rejected("speed_bad_sigma")
    v_v, h = _vehicle_velocity(x.ins, params)
    k = x.speed_scale
    return SpeedMeasurement("speed", np.array([z.speed_mps - (1.0 + k) * v_v[0]]),
                            (1.0 + k) * h[:1], np.array([[z.sigma_mps**2]]), float(v_v[0]))


def zupt_model(x: Nominal, z: VehicleDecision, params: NavParams) -> Measurement:
    """Zero NED velocity at rest."""
    h = np.zeros((3, N_STATES))
    h[:, VEL] = np.eye(3)
    return Measurement("zupt", -x.ins.vel_ned(), h, np.eye(3) * params.vehicle_zupt_sigma_mps**2)


def zaru_model(x: Nominal, z: VehicleDecision, params: NavParams) -> Measurement:
    """Gyro bias from the mean raw rate at rest, less the Earth rate resolved in the body."""
    ins = x.ins
    w_ie_b = ins.c_nb().T @ earth.earth_rate_ned_radps(ins.lat)
    h = np.zeros((3, N_STATES))
    h[:, BG] = np.eye(3)
    innov = (np.asarray(z.gyro_mean_body_radps, dtype=float) - w_ie_b
             - np.asarray(x.gyro_bias_radps))
    return Measurement("zaru", innov, h, np.diag(np.square(params.vehicle_zaru_sigma_body_radps)))


@dataclass(frozen=True, slots=True)
class VehicleDecision:
    """One constraint epoch: at rest or not, and the interval's mean raw gyro (for ZARU)."""

    t_s: float
    stationary: bool
    gyro_mean_body_radps: tuple[float, float, float]


def constraint_models(decision: VehicleDecision, params: NavParams) -> list[Model]:
    """The enabled constraints of one epoch, in the order they are fused: at rest ZUPT (else
    NHC, valid at rest too) and ZARU; moving, NHC."""
    models: list[Model] = []
    if decision.stationary and params.vehicle_zupt:
        models.append(zupt_model)
    elif params.vehicle_nhc:
        models.append(nhc_model)
    if decision.stationary and params.vehicle_zaru:
        models.append(zaru_model)
    return models


class ConstraintScheduler:
    """Interval means of the IMU, the stationarity test over the last window, and the epochs
    (every ``vehicle_update_interval_s`` of IMU time) at which the constraints are applied.

    Pure function of the IMU samples it is given, so a replay repeats its decisions exactly.
    """

    def __init__(self, params: NavParams) -> None:
        self.interval_s = params.vehicle_update_interval_s
        self.accel_std_mps2 = params.vehicle_rest_accel_std_mps2
        self.gyro_std_radps = params.vehicle_rest_gyro_std_radps
        n = max(round(params.vehicle_rest_window_s / self.interval_s), 2)
        self._means: deque[tuple[float, ...]] = deque(maxlen=n)
        self.reset()

    def reset(self) -> None:
        """Forget the window (a time-base reset or a filter restart)."""
        self._means.clear()
        self._sum = [0.0] * 6
        self._count = 0
        self._t_start = math.nan

    def push(self, sample: ImuSample) -> VehicleDecision | None:
        """Add one IMU sample; a decision when an interval is complete, else None."""
        if math.isnan(self._t_start):  # the first interval starts at the previous sample
            self._t_start = sample.t_s - (sample.dt_s if math.isfinite(sample.dt_s) else 0.0)
        s = self._sum
        a, w = sample.accel_mps2, sample.gyro_radps
        for i in range(3):
            s[i] += float(a[i])
            s[3 + i] += float(w[i])
        self._count += 1
        if sample.t_s - self._t_start < self.interval_s - 1e-9:
            return None
        mean = tuple(x / self._count for x in s)
        self._means.append(mean)
        self._sum = [0.0] * 6
        self._count = 0
        self._t_start = sample.t_s
        return VehicleDecision(sample.t_s, self.stationary(), mean[3:])

    def stationary(self) -> bool:
        """Whether the interval means of the full window stay within the rest thresholds."""
        if len(self._means) < (self._means.maxlen or 0):
            return False
        std = np.asarray(self._means).std(axis=0)
        return bool(std[:3].max() < self.accel_std_mps2 and std[3:].max() < self.gyro_std_radps)
