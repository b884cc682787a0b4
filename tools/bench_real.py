"""Real-data benchmark: consumer MEMS IMU + degraded GNSS on a car, against RTK truth and pyins.

Data: ../shared/data/rtklib_drive (see docs/replay.md for how the installation was worked out).
1. IMU clock -> GPST from the RTKLIB time tag (lower envelope of the arrival times).
2. Time offset: cross-correlation of the IMU yaw rate with the RTK course rate.
3. Mounting: Wahba fit of the IMU specific force to the one implied by the RTK velocity.
4. Degraded GNSS from RTK-fixed epochs: 1 Hz, first-order Gauss-Markov errors, two outages.
5. Our pipeline (companion.replay) and pyins' feedback filter run on exactly the same inputs with
   equivalent IMU/GNSS models; both scored against RTK-fixed truth.

6. Both with the same ground-vehicle constraints (NHC and ZUPT at the same epochs, from one
   rest detector, with the same sigmas) and, for comparison, without them.

7. ``--gnss-error-states``: ours models the Gauss-Markov GNSS error as 3 filter states with the
   degradation's sigma and tau (known by construction) and fuses the fixes with their white
   part only; pyins, which has no such states, keeps the white-equivalent R.

8. Ours also takes ZARU at the rest epochs (noise measured at the initial rest); pyins has no
   gyro-bias measurement, so ``ours_no_zaru`` is the like-for-like run.

9. ``--wheel-speed NOISE``: a what-if outside the real inputs, ours only: an odometer made from
   the RTK speed, its scale error estimated as a filter state.

Prints a table; ``--json PATH`` writes ``ours``, ``ours_no_zaru``, ``pyins`` (constrained),
``ours_unconstrained``, ``pyins_unconstrained``, ``gnss`` and ``speed_x_realtime`` (ours).
Timings are wall-clock on a shared 2-core machine: noisy.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from companion.core.initializer import InitConfig
from companion.logs.model import LogData, Reference, finalize_imu
from companion.logs.rtklib import PosSolution, fit_clock, read_pos, read_tagged_imu
from companion.nav.aiding.vehicle import VehicleDecision
from companion.nav.earth import G0_MPS2, OMEGA_IE_RADPS, gravity_mps2, offset_geodetic
from companion.nav.params import NavParams
from companion.replay.calibrate import (
    allan_deviation,
    mount_rotation,
    no_slip_offset_m,
    regular_sample_times,
    time_offset_s,
    vehicle_specific_force,
)
from companion.replay.compare import compare, summarize
from companion.replay.estimates import COLUMNS, Estimates
from companion.replay.runner import run_replay
from companion.types import GnssFix, SpeedSample

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data" / "rtklib_drive"
UPSTREAM = {"time_offset_s": -0.125, "mount_rpy_deg": (0.0, -6.79, 5.35),
            "lever_arm_imu_to_antenna_m": (0.0, -0.05, 0.0)}
# Outages of the degraded GNSS (s after the first RTK epoch)
# white part of the degraded fixes with --gnss-error-states: the degradation adds none to the
# RTK-fixed positions (cm); R must stay > 0, and 0.1 m is far below the GNSS error states'
# per-fix process noise (2.5 m x sqrt(1 - e^(-2/5)) = 1.4 m), so its value barely matters
GNSS_WHITE_SIGMA_M = 0.1
OUTAGES_S = ((120.0, 150.0), (300.0, 360.0))
# IMU error model (docs/replay.md): white noise from the data, bias walk from the data sheet
IMU_SPEC = {"gyro_noise_dps_rthz": 0.0038, "accel_noise_ug_rthz": 70.0,
            "gyro_bias_walk_dps_rthz": 3.8e-5, "accel_bias_walk_ug_rthz": 7.0}
INIT_GYRO_BIAS_SIGMA_DPS = 0.2
INIT_ACCEL_BIAS_SIGMA_MPS2 = 0.1
INIT_LEVEL_SIGMA_DEG = 3.0  # the start assumes level: roads here slope a few percent
INIT_HEADING_SIGMA_DEG = 5.0
COV_INTERVAL_S = 0.1  # covariance propagation interval, the same for both filters
# Ground-vehicle constraints (docs/replay.md, "Constraints"), the same for both filters: physics,
# not fitted to the evaluation. A car's rear axle slips sideways and its body heaves by ~0.1 m/s
# (1 sigma), correlated over ~1 s (a turn, a bump); at 10 Hz a white-noise filter needs the
# equivalent white sigma. At rest the roof shakes by mm/s with the engine idling: 0.02 m/s.
CONSTRAINT_INTERVAL_S = 0.1
NHC_SIGMA_MPS = 0.1
NHC_TAU_S = 1.0
ZUPT_SIGMA_MPS = 0.02
WHEEL_SCALE_SIGMA = 0.005  # an uncalibrated tyre's radius error (--wheel-speed)
ROOF_HEIGHT_M = 0.65  # IMU above the axle (upstream's lever arm), for the roll-rate term


@dataclass(frozen=True)
class Degradation:
    """How RTK-fixed epochs become standalone-like GNSS: ``rate_hz`` fixes with first-order
    Gauss-Markov position errors (per axis, 1 sigma, correlation time ``tau_s``) and white
    velocity noise. The default sits inside the issue's 2-5 m; ``--gnss-tau-s`` varies tau."""

    rate_hz: float = 1.0
    sigma_ned_m: tuple[float, float, float] = (2.5, 2.5, 4.0)
    tau_s: float = 5.0
    vel_sigma_mps: float = 0.1

    def white_equivalent_ned_m(self) -> np.ndarray:
        """The fixes' white-equivalent sigmas (per axis), for a filter without error states."""
        return white_equivalent(np.array(self.sigma_ned_m), 1.0 / self.rate_hz, self.tau_s)

    def fixes_sigma_ned_m(self, gnss_error_states: bool) -> np.ndarray:
        """The sigmas the degraded fixes report: their white part when the filter models the
        correlated part as states, else the white equivalent of the whole error."""
        if gnss_error_states:
            return np.full(3, GNSS_WHITE_SIGMA_M)
        return self.white_equivalent_ned_m()


@dataclass
class Drive:
    t0: float
    pos: PosSolution
    t_s: np.ndarray  # IMU times, s after t0 (GPST)
    accel_v: np.ndarray  # vehicle FRD
    gyro_v: np.ndarray
    calib: dict


def _rest_mask(t: np.ndarray, pos: PosSolution, t0: float) -> np.ndarray:
    speed = np.hypot(pos.vel_ned_mps[:, 0], pos.vel_ned_mps[:, 1])
    first_move = pos.t_s[np.argmax(speed > 0.3)] - t0
    return (t > 0.0) & (t < first_move - 1.0)


def load_drive(folder: Path, rest_gyro_bias: bool = False) -> Drive:
    """Read and calibrate: clock, time offset, mounting and noise, all from the data.

    ``rest_gyro_bias``: subtract the gyro mean over the initial rest (less the Earth rate's
    vertical component) from every sample, the zero-rate calibration of a static alignment;
    both filters then get the same compensated IMU."""
    pos = read_pos(folder / "gnss_1934_sf.pos")
    imu = read_tagged_imu(folder / "imu_1934.csv")
    a, b, delay = fit_clock(imu.t_imu_s, imu.arrival_gpst_s)
    t0 = float(pos.t_s[0])
    t = a + b * regular_sample_times(imu.t_imu_s) - t0
    rest = _rest_mask(t, pos, t0)
    down_s = -imu.accel_mps2[rest].mean(axis=0)
    down_s /= np.linalg.norm(down_s)
    # time offset: yaw rate about the at-rest down axis vs the RTK course rate
    speed = np.hypot(pos.vel_ned_mps[:, 0], pos.vel_ned_mps[:, 1])
    course = np.unwrap(np.arctan2(pos.vel_ned_mps[:, 1], pos.vel_ned_mps[:, 0]))
    course_rate = np.gradient(course, pos.t_s)
    moving = (speed > 3.0) & (pos.q == 1)
    box = np.ones(25) / 25.0  # 0.25 s mean, the RTK epoch interval
    yaw_rate = np.convolve(imu.gyro_radps @ down_s, box, mode="same")
    lag, corr = time_offset_s(t, yaw_rate, pos.t_s[moving] - t0, course_rate[moving],
                              max_lag_s=0.5, step_s=0.001)
    t = t + lag
    # mounting: sensor specific force (0.25 s means) vs the vehicle's from the RTK velocity
    g = gravity_mps2(math.radians(float(pos.lat_deg[0])), float(pos.height_m[0]))
    f_v, _ = vehicle_specific_force(pos.vel_ned_mps, pos.t_s, g)
    csum = np.vstack([np.zeros(3), np.cumsum(imu.accel_mps2, axis=0)])
    lo = np.searchsorted(t, pos.t_s - t0 - 0.125)
    hi = np.searchsorted(t, pos.t_s - t0 + 0.125)
    use = (hi > lo + 10) & (pos.q == 1) & (speed > 2.0)
    f_s = (csum[hi[use]] - csum[lo[use]]) / (hi[use] - lo[use])[:, None]
    c_sv, resid = mount_rotation(f_s, f_v[use])
    c_vs = c_sv.T
    accel_v = imu.accel_mps2 @ c_vs.T
    gyro_v = imu.gyro_radps @ c_vs.T
    # the same rotation written as upstream does: axes 180/0/180, then a small misalignment
    axes = Rotation.from_euler("xyz", [180.0, 0.0, 180.0], degrees=True).as_matrix()
    mis_ypr = Rotation.from_matrix(c_vs @ axes.T).as_euler("ZYX", degrees=True)
    # noise at rest: Allan deviation at the sample interval (white-noise density = adev *
    # sqrt(tau)); at 1 s it is 3-5x lower because the idling engine's vibration is not white,
    # but the filter must cover what each increment carries (see docs/replay.md)
    dt = float(np.median(np.diff(t)))
    def density(x: np.ndarray, tau: float) -> float:
        return float(np.sqrt(np.mean(allan_deviation(x[rest], dt, tau) ** 2)) * math.sqrt(tau))

    bias_rest = gyro_v[rest].mean(axis=0)
    # ZARU noise: spread of the constraint-interval gyro means at rest, per axis (the idling
    # engine shakes the roof differently about each axis)
    per = round(CONSTRAINT_INTERVAL_S / dt)
    still = gyro_v[rest][: rest.sum() // per * per]
    zaru_sigma = still.reshape(-1, per, 3).mean(axis=1).std(axis=0)
    # no-slip point: slip of the IMU/antenna course against the yaw rate (0.25 s means)
    yaw_rate_v = np.interp(pos.t_s - t0, t, np.convolve(gyro_v[:, 2] - bias_rest[2], box,
                                                          mode="same"))
    use_slip = (pos.q == 1) & (speed > 4.0)
    lever_x, lever_x_sd = no_slip_offset_m(pos.t_s, course, speed, yaw_rate_v, use_slip)
    roll_rate = np.convolve(gyro_v[:, 0] - bias_rest[0], box, mode="same")
    moving_imu = np.interp(t, pos.t_s - t0, speed) > 1.0
    lat0 = math.radians(float(pos.lat_deg[0]))
    earth_down = np.array([0.0, 0.0, -OMEGA_IE_RADPS * math.sin(lat0)])  # level at rest
    if rest_gyro_bias:
        gyro_v = gyro_v - (bias_rest - earth_down)
    calib = {
        "rest_gyro_bias_removed_dps": np.degrees(bias_rest - earth_down).tolist()
        if rest_gyro_bias else None,
        "rest_gyro_bias_sigma_dps": math.degrees(density(gyro_v, 1.0)) / math.sqrt(
            rest.sum() * dt),
        "clock_offset_s": a, "clock_rate_ppm": (b - 1.0) * 1e6,
        "arrival_delay_median_s": delay,
        "time_offset_s": lag, "time_offset_corr": corr,
        "down_axis_sensor": down_s.tolist(),
        "mount_rpy_deg": [float(mis_ypr[2]), float(mis_ypr[1]), float(mis_ypr[0])],
        "mount_fit_rms_mps2": resid,
        "rest_s": float(rest.sum() * 0.01),
        "gyro_bias_at_rest_dps": np.degrees(bias_rest).tolist(),
        "zaru_sigma_body_dps": np.degrees(zaru_sigma).tolist(),
        "gyro_noise_dps_rthz": math.degrees(density(gyro_v, dt)),
        "accel_noise_mps2_rthz": density(accel_v, dt),
        "gyro_noise_1s_dps_rthz": math.degrees(density(gyro_v, 1.0)),
        "accel_noise_1s_mps2_rthz": density(accel_v, 1.0),
        "imu_rows_skipped": imu.skipped_rows,
        "nhc_lever_x_m": lever_x, "nhc_lever_x_sigma_m": lever_x_sd,
        "nhc_roll_lever_rms_mps": float(ROOF_HEIGHT_M * np.sqrt(np.mean(
            roll_rate[moving_imu] ** 2))),
    }
    return Drive(t0, pos, t, accel_v, gyro_v, calib)


def nav_params(calib: dict, degradation: Degradation, noise_at: str = "sample",
               gnss_error_states: bool = False) -> NavParams:
    """Our filter's model of this IMU and GNSS (pyins gets the equivalent, see run_pyins).

    ``noise_at`` = "1s" takes the white noise from the Allan deviation at 1 s instead of at
    the sample interval (3-5x lower: the setting that exposed the GNSS re-admission problem).
    ``gnss_error_states``: the GNSS error as filter states (the degradation's sigma and tau)
    and R of the white part only (``Degradation.fixes_sigma_ned_m``).
    """
    suffix = "_1s" if noise_at == "1s" else ""
    gyro_walk = math.radians(IMU_SPEC["gyro_bias_walk_dps_rthz"])
    accel_walk = IMU_SPEC["accel_bias_walk_ug_rthz"] * 1e-6 * G0_MPS2
    # pyins models a bias as a random constant (sigma_0) plus a random walk; the equivalent
    # Gauss-Markov process has variance D = sigma_0^2 and the same driving noise 2 D / tau
    gyro_var = math.radians(INIT_GYRO_BIAS_SIGMA_DPS) ** 2
    accel_var = INIT_ACCEL_BIAS_SIGMA_MPS2**2
    return NavParams(
        accel_noise_psd=calib[f"accel_noise{suffix}_mps2_rthz"] ** 2,
        gyro_noise_psd=math.radians(calib[f"gyro_noise{suffix}_dps_rthz"]) ** 2,
        # the white noise is measured above (Allan deviation at rest, the same for pyins): the
        # filter's own measurement from the driving data would add the road's motion to it
        imu_noise_from_data=False,
        accel_bias_var_m2ps4=accel_var,
        accel_bias_tau_s=2.0 * accel_var / accel_walk**2,
        gyro_bias_var_rad2ps2=gyro_var,
        gyro_bias_tau_s=2.0 * gyro_var / gyro_walk**2,
        gnss_pos_var_ned_m2=tuple(
            float(s) ** 2 for s in degradation.fixes_sigma_ned_m(gnss_error_states)),
        gnss_vel_var_m2ps2=degradation.vel_sigma_mps**2,
        gnss_error_tau_s=degradation.tau_s,  # the correlation time (integrity sums, states)
        gnss_error_states=gnss_error_states,
        gnss_error_sigma_ned_m=degradation.sigma_ned_m,
        lever_arm_gnss_body_m=UPSTREAM["lever_arm_imu_to_antenna_m"],
        init_pos_sigma_ned_m=degradation.sigma_ned_m,
        init_vel_sigma_mps=degradation.vel_sigma_mps,
        init_level_sigma_rad=math.radians(INIT_LEVEL_SIGMA_DEG),
        init_heading_sigma_rad=math.radians(INIT_HEADING_SIGMA_DEG),
        init_accel_bias_sigma_mps2=INIT_ACCEL_BIAS_SIGMA_MPS2,
        init_gyro_bias_sigma_radps=math.radians(INIT_GYRO_BIAS_SIGMA_DPS),
        cov_interval_s=COV_INTERVAL_S,
        discretization="taylor2",  # 8x cheaper than Van Loan (pyins), same P at 0.1 s steps
    )


def white_equivalent(sigma: float | np.ndarray, interval_s: float, tau_s: float
                     ) -> float | np.ndarray:
    """1-sigma a filter that assumes white noise should use for Gauss-Markov errors sampled at
    ``interval_s``: the white variance with the same low-frequency power, sigma^2 (1 + phi) /
    (1 - phi), phi = exp(-T / tau) (Brown & Hwang 2012, eq. 2.9.x spectrum of a sampled GM)."""
    phi = math.exp(-interval_s / tau_s)
    return sigma * math.sqrt((1.0 + phi) / (1.0 - phi))


def white_model(params: NavParams, degradation: Degradation) -> NavParams:
    """``params`` for a filter without GNSS error states (pyins): white-equivalent R."""
    return replace(params, gnss_error_states=False, gnss_pos_var_ned_m2=tuple(
        float(s) ** 2 for s in degradation.white_equivalent_ned_m()))


def constrained(params: NavParams) -> NavParams:
    """The same model with NHC and ZUPT, the constraints both filters take. The IMU is already
    in the vehicle frame (mount rotation identity) and the no-slip point is the IMU itself (the
    fitted offset is 0.00 +- 0.02 m; docs/replay.md)."""
    nhc = white_equivalent(NHC_SIGMA_MPS, CONSTRAINT_INTERVAL_S, NHC_TAU_S)
    return replace(params, vehicle_nhc=True, vehicle_zupt=True,
                   vehicle_update_interval_s=CONSTRAINT_INTERVAL_S,
                   vehicle_nhc_lateral_sigma_mps=nhc, vehicle_nhc_vertical_sigma_mps=nhc,
                   vehicle_zupt_sigma_mps=ZUPT_SIGMA_MPS)


def with_zaru(params: NavParams, calib: dict) -> NavParams:
    """Add ZARU at the rest epochs, with the noise measured at the initial rest. Ours only:
    pyins has no gyro-bias measurement, so the like-for-like comparison is ``constrained``."""
    sigma = tuple(math.radians(v) for v in calib["zaru_sigma_body_dps"])
    return replace(params, vehicle_zaru=True, vehicle_zaru_sigma_body_radps=sigma)


def truth_mask(pos: PosSolution) -> np.ndarray:
    return pos.q == 1


def degraded_gnss(drive: Drive, degradation: Degradation, seed: int,
                  gnss_error_states: bool = False) -> list[GnssFix]:
    """Fixes from RTK-fixed epochs as ``degradation`` says; none inside the outages. The errors
    depend on ``seed`` and ``degradation`` only; the reported sigmas on ``gnss_error_states``."""
    rng = np.random.default_rng(seed)
    pos = drive.pos
    t = pos.t_s - drive.t0
    rate_hz = degradation.rate_hz
    on_grid = np.abs(t * rate_hz - np.round(t * rate_hz)) < 1e-3
    idx = np.flatnonzero(on_grid & truth_mask(pos))
    sigma = np.array(degradation.sigma_ned_m)
    phi = math.exp(-1.0 / (rate_hz * degradation.tau_s))
    err = np.empty((len(idx), 3))
    err[0] = rng.normal(0.0, sigma)
    for k in range(1, len(idx)):
        gap = round((t[idx[k]] - t[idx[k - 1]]) * rate_hz)
        ph = phi**gap
        err[k] = ph * err[k - 1] + rng.normal(0.0, sigma * math.sqrt(1.0 - ph * ph))
    vel_err = rng.normal(0.0, degradation.vel_sigma_mps, (len(idx), 3))
    sigma_eff = degradation.fixes_sigma_ned_m(gnss_error_states)
    fixes = []
    for k, i in enumerate(idx):
        if any(a <= t[i] < b for a, b in OUTAGES_S):
            continue
        lat, lon, h = offset_geodetic(math.radians(pos.lat_deg[i]), math.radians(pos.lon_deg[i]),
                                      pos.height_m[i], err[k])
        fixes.append(GnssFix(
            t_s=float(t[i]), lat_deg=math.degrees(lat), lon_deg=math.degrees(lon),
            height_m=float(h),
            vel_ned_mps=pos.vel_ned_mps[i] + vel_err[k],
            sigma_h_m=sigma_eff[0], sigma_v_m=sigma_eff[2],
            sigma_vel_mps=degradation.vel_sigma_mps, fix_type=3, satellites=8))
    return fixes


def wheel_speeds(drive: Drive, seed: int, noise_mps: float) -> list[SpeedSample]:
    """What-if: an odometer the drive did not have, made from the RTK-fixed speed (the antenna
    is over the no-slip point: docs/replay.md) with a seeded scale error (1 sigma
    WHEEL_SCALE_SIGMA, as an uncalibrated tyre) and white noise. The samples report the noise;
    the scale error is the filter's scale state (``with_wheel_speed``). Forward speed: the car
    never reverses."""
    rng = np.random.default_rng(10_000 + seed)
    scale = 1.0 + rng.normal(0.0, WHEEL_SCALE_SIGMA)
    pos = drive.pos
    ok = truth_mask(pos)
    speed = np.hypot(pos.vel_ned_mps[ok, 0], pos.vel_ned_mps[ok, 1])
    measured = scale * speed + rng.normal(0.0, noise_mps, len(speed))
    return [SpeedSample(float(t), float(v), noise_mps)
            for t, v in zip(pos.t_s[ok] - drive.t0, measured, strict=True)]


def with_wheel_speed(params: NavParams) -> NavParams:
    """The wheel speed's scale error as a filter state with the odometer's stated sigma."""
    return replace(params, vehicle_speed_scale_state=True,
                   vehicle_speed_scale_sigma=WHEEL_SCALE_SIGMA)


def imu_log(drive: Drive, fixes: list[GnssFix]) -> LogData:
    data = LogData(format="rtklib", path=str(DATA))
    data.imu = finalize_imu(drive.t_s, drive.accel_v, drive.gyro_v, data.issues, "imu")
    data.gnss = fixes
    return data


def truth_reference(drive: Drive) -> Reference:
    """RTK-fixed epochs; yaw truth = course and pitch truth = climb angle when moving > 3 m/s
    (a car does not slip or pitch much relative to its path); roll has no truth."""
    pos = drive.pos
    ok = truth_mask(pos)
    vel = pos.vel_ned_mps[ok]
    speed = np.hypot(vel[:, 0], vel[:, 1])
    euler = np.full((int(ok.sum()), 3), np.nan)
    fast = speed > 3.0
    euler[fast, 1] = np.degrees(np.arctan2(-vel[fast, 2], speed[fast]))
    euler[fast, 2] = np.degrees(np.arctan2(vel[fast, 1], vel[fast, 0])) % 360.0
    return Reference("rtk_fixed", pos.t_s[ok] - drive.t0, pos.lat_deg[ok], pos.lon_deg[ok],
                     pos.height_m[ok], vel, euler)


def run_pyins(data: LogData, params: NavParams, start: np.ndarray,
              constraints: list[VehicleDecision] = ()) -> Estimates:
    """pyins' loosely coupled feedback EKF with the equivalent models, from our start state;
    ``constraints``: our filter's constraint epochs and rest decisions, given to pyins as its
    own ``BodyVelocity`` measurements (ZUPT: all three axes zero; NHC: the lateral and vertical
    rows of it, as ours), with the same sigmas."""
    import pandas as pd
    from pyins import filters, inertial_sensor, measurements, strapdown

    t = np.array([s.t_s for s in data.imu])
    acc = np.array([s.accel_mps2 for s in data.imu])
    gyr = np.array([s.gyro_radps for s in data.imu])
    t_start = float(start[0])
    k0 = max(int(np.searchsorted(t, t_start)) - 1, 0)
    imu = pd.DataFrame(np.hstack([gyr[k0:], acc[k0:]]), index=t[k0:],
                       columns=["gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z"])
    increments = strapdown.compute_increments_from_imu(imu, "rate")
    pva = pd.Series(dict(zip(["lat", "lon", "alt", "VN", "VE", "VD", "roll", "pitch", "heading"],
                             start[1:10], strict=True)), name=t[k0])
    gyro_model = inertial_sensor.EstimationModel(
        bias_sd=params.init_gyro_bias_sigma_radps, noise=math.sqrt(params.gyro_noise_psd),
        bias_walk=math.sqrt(2 * params.gyro_bias_var_rad2ps2 / params.gyro_bias_tau_s))
    accel_model = inertial_sensor.EstimationModel(
        bias_sd=params.init_accel_bias_sigma_mps2, noise=math.sqrt(params.accel_noise_psd),
        bias_walk=math.sqrt(2 * params.accel_bias_var_m2ps4 / params.accel_bias_tau_s))
    fixes = [f for f in data.gnss if f.t_s > t[k0]]
    ft = np.array([f.t_s for f in fixes])
    pos_df = pd.DataFrame({"lat": [f.lat_deg for f in fixes], "lon": [f.lon_deg for f in fixes],
                           "alt": [f.height_m for f in fixes]}, index=ft)
    vel_df = pd.DataFrame(np.array([f.vel_ned_mps for f in fixes]), index=ft,
                          columns=["VN", "VE", "VD"])
    lever = np.asarray(params.lever_arm_gnss_body_m)
    pos_meas = measurements.Position(pos_df, 1.0, imu_to_antenna_b=lever)
    pos_meas.R = np.diag(params.gnss_pos_var_ned_m2)  # per-axis variances, as ours
    vel_meas = measurements.NedVelocity(vel_df, math.sqrt(params.gnss_vel_var_m2ps2),
                                        imu_to_antenna_b=lever)
    meas = [pos_meas, vel_meas]
    # the choice NavFilter.update_vehicle makes: ZUPT at rest if enabled, else NHC if enabled
    zupt = [params.vehicle_zupt and d.stationary for d in constraints if d.t_s > t[k0]]
    times = np.array([d.t_s for d in constraints if d.t_s > t[k0]])
    for rest in (True, False):
        use = np.array(zupt, dtype=bool) == rest
        if not use.any() or not (rest or params.vehicle_nhc):
            continue
        zero = pd.DataFrame(0.0, index=times[use], columns=["VX", "VY", "VZ"])
        if rest:
            meas.append(measurements.BodyVelocity(zero, params.vehicle_zupt_sigma_mps))
        else:
            nhc = _lateral_vertical_class()(zero, 1.0)
            nhc.R = np.diag([params.vehicle_nhc_lateral_sigma_mps**2,
                             params.vehicle_nhc_vertical_sigma_mps**2])
            meas.append(nhc)
    result = filters.run_feedback_filter(
        pva, params.init_pos_sigma_ned_m[0], params.init_vel_sigma_mps,
        math.degrees(params.init_level_sigma_rad), math.degrees(params.init_heading_sigma_rad),
        increments, gyro_model, accel_model, meas, time_step=COV_INTERVAL_S)
    traj = result.trajectory
    table = np.full((len(traj), len(COLUMNS)), np.nan)
    table[:, 0] = traj.index.to_numpy()
    table[:, 1:10] = traj[["lat", "lon", "alt", "VN", "VE", "VD", "roll", "pitch",
                           "heading"]].to_numpy()
    table[:, 9] %= 360.0
    return Estimates(table)


def _lateral_vertical_class() -> type:
    """pyins' ``BodyVelocity`` restricted to its lateral and vertical rows (its own z and H);
    a class factory so that pyins stays an optional import."""
    from pyins import measurements

    class LateralVerticalVelocity(measurements.BodyVelocity):
        def compute_matrices(self, time, pva, error_model):  # pyins' signature
            ret = super().compute_matrices(time, pva, error_model)
            if ret is None:
                return None
            z, h, _ = ret
            return np.asarray(z, dtype=float)[1:], h[1:], self.R

    return LateralVerticalVelocity


def score(est: Estimates, truth: Reference, t_from: float) -> dict:
    """Errors against truth from ``t_from`` on: overall, inside the outages, attitude."""
    c = compare(est, truth, max_gap_s=0.2)
    after = c.t_s >= t_from
    in_outage = np.zeros(len(c), dtype=bool)
    for a, b in OUTAGES_S:
        in_outage |= (c.t_s >= a) & (c.t_s < b)
    overall = summarize(c, after)
    inside = summarize(c, after & in_outage)
    h = np.hypot(c.d_ned_m[:, 0], c.d_ned_m[:, 1])
    # split along and across the true track: NHC bounds the drift across it inside an outage,
    # nothing bounds the drift along it (the drive has no odometer)
    v_ref = np.column_stack([np.interp(c.t_s, truth.t_s, truth.vel_ned_mps[:, k]) for k in (0, 1)])
    u = v_ref / np.maximum(np.hypot(v_ref[:, 0], v_ref[:, 1]), 1e-3)[:, None]
    along = np.sum(c.d_ned_m[:, :2] * u, axis=1)
    cross = u[:, 0] * c.d_ned_m[:, 1] - u[:, 1] * c.d_ned_m[:, 0]
    inside_m = after & in_outage
    out = {
        "h_rms_m": overall["h_rms_m"], "v_rms_m": overall["v_rms_m"],
        "outage_h_rms_m": inside["h_rms_m"], "outage_h_max_m": inside["h_max_m"],
        "outage_v_rms_m": inside["v_rms_m"],
        "outage_along_rms_m": float(np.sqrt(np.mean(along[inside_m] ** 2))),
        "outage_cross_rms_m": float(np.sqrt(np.mean(cross[inside_m] ** 2))),
        "h_rms_outside_outages_m": summarize(c, after & ~in_outage)["h_rms_m"],
        "vel_rms_mps": overall["vel_rms_mps"],
        "pitch_rms_deg": overall["pitch_rms_deg"], "yaw_rms_deg": overall["yaw_rms_deg"],
        "epochs": overall["epochs"],
    }
    for k, (a, b) in enumerate(OUTAGES_S):
        end = (c.t_s >= b - 1.0) & (c.t_s < b)
        out[f"outage{k + 1}_{int(b - a)}s_end_h_m"] = float(np.mean(h[end])) if end.any() \
            else math.nan
        out[f"outage{k + 1}_{int(b - a)}s_h_rms_m"] = summarize(
            c, after & (c.t_s >= a) & (c.t_s < b))["h_rms_m"]
    return out


def score_gnss(fixes: list[GnssFix], truth: Reference, t_from: float) -> dict:
    """The degraded GNSS itself at its own epochs (nothing inside the outages)."""
    table = np.full((len(fixes), len(COLUMNS)), np.nan)
    for i, f in enumerate(fixes):
        table[i, :7] = [f.t_s, f.lat_deg, f.lon_deg, f.height_m, *f.vel_ned_mps]
    c = compare(Estimates(table), truth, max_gap_s=1e-3)
    s = summarize(c, c.t_s >= t_from)
    return {"h_rms_m": s["h_rms_m"], "v_rms_m": s["v_rms_m"], "outage_h_rms_m": None,
            "h_rms_outside_outages_m": s["h_rms_m"],
            "vel_rms_mps": s["vel_rms_mps"], "epochs": s["epochs"]}




def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DATA, help="rtklib_drive folder")
    ap.add_argument("--seed", type=int, default=1, help="seed of the GNSS degradation")
    ap.add_argument("--json", type=Path, help="write the results as JSON here")
    ap.add_argument("--no-pyins", action="store_true", help="skip pyins (it is slow)")
    ap.add_argument("--no-unconstrained", action="store_true",
                    help="skip the runs without ground-vehicle constraints")
    ap.add_argument("--rest-gyro-bias", action="store_true",
                    help="remove the at-rest gyro mean from the IMU (both filters)")
    ap.add_argument("--imu-noise", choices=("sample", "1s"), default="sample",
                    help="white noise from the Allan deviation at the sample interval "
                         "(default) or at 1 s (a robustness check: too optimistic here)")
    ap.add_argument("--gnss-error-states", action="store_true",
                    help="ours: the GNSS error as 3 Gauss-Markov filter states (the "
                         "degradation's sigma and tau), fixes fused with their white part only")
    ap.add_argument("--gnss-tau-s", type=float, default=Degradation.tau_s,
                    help="correlation time of the degraded GNSS error (default %(default)s s; "
                         "above ~9 s the white-equivalent sigma exceeds the start's 10 m limit "
                         "unless --gnss-error-states)")
    ap.add_argument("--wheel-speed", type=float, metavar="NOISE_MPS",
                    help="what-if, ours only: add an odometer made from the RTK speed with this "
                         f"white noise and a {WHEEL_SCALE_SIGMA:.1%} (1 sigma) scale error")
    ap.add_argument("--report", type=Path, metavar="DIR",
                    help="plots and summary of our constrained run against RTK truth")
    ap.add_argument("--estimates", type=Path, metavar="DIR",
                    help="write ours.csv, pyins.csv (and *_no_zaru.csv, *_unconstrained.csv) "
                         "here")
    args = ap.parse_args(argv)
    if not args.gnss_tau_s > 0.0:
        ap.error("--gnss-tau-s must be > 0")
    if args.wheel_speed is not None and not args.wheel_speed > 0.0:
        ap.error("--wheel-speed must be > 0")
    degradation = Degradation(tau_s=args.gnss_tau_s)
    if not (args.data / "imu_1934.csv").exists():
        print(f"data absent: {args.data}", file=sys.stderr)
        return 2
    drive = load_drive(args.data, args.rest_gyro_bias)
    base = nav_params(drive.calib, degradation, args.imu_noise, args.gnss_error_states)
    fixes = degraded_gnss(drive, degradation, args.seed, args.gnss_error_states)
    data = imu_log(drive, fixes)
    if args.wheel_speed is not None:
        data.speed = wheel_speeds(drive, args.seed, args.wheel_speed)
        base = with_wheel_speed(base)
    # pyins gets no wheel speed: with one there is no like-for-like comparison
    compare_pyins = not args.no_pyins and args.wheel_speed is None
    truth = truth_reference(drive)
    report: dict = {"seed": args.seed, "calibration": drive.calib, "upstream": UPSTREAM}
    # (suffix, model, pyins too): pyins takes the constraints it can (not ZARU)
    variants = [("", with_zaru(constrained(base), drive.calib), True),
                ("_no_zaru", constrained(base), False)]
    if not args.no_unconstrained:
        variants.append(("_unconstrained", base, True))
    for suffix, params, with_pyins in variants:
        result = run_replay(data, params, InitConfig(mode="gnss"), every_s=0.05)
        if len(result.estimates) == 0:
            print(f"our filter never started: {result.status}", file=sys.stderr)
            return 1
        t_from = result.start_t_s  # the same start for every variant (the first fix >= 3 m/s)
        span = data.imu[-1].t_s - t_from
        report[f"ours{suffix}"] = score(result.estimates, truth, t_from)
        report[f"ours{suffix}"].update(
            speed_x_realtime=span / result.wall_s, speed_x_realtime_cpu=span / result.cpu_s,
            wall_s=result.wall_s, cpu_s=result.cpu_s, counters=result.counters,
            filter_counters=result.filter_counters)
        if args.estimates:
            args.estimates.mkdir(parents=True, exist_ok=True)
            result.estimates.write_csv(args.estimates / f"ours{suffix}.csv")
        if not suffix:
            report.update(speed_x_realtime=span / result.wall_s,
                          speed_x_realtime_cpu=span / result.cpu_s, replayed_s=span,
                          start_t_s=t_from, started_how=result.started_how,
                          rest_detector=detector_stats(result.constraints, drive),
                          settings=_settings(params, degradation))
            if args.report:
                from companion.replay.report import write_report

                data.reference = truth
                write_report(args.report, data, result, compare(result.estimates, truth, 0.2),
                             "gnss")
                data.reference = None
        if not (compare_pyins and with_pyins):
            continue
        wall0 = time.perf_counter()
        est_py = run_pyins(data, white_model(params, degradation), result.estimates.table[0, :10],
                           result.constraints)
        wall = time.perf_counter() - wall0
        report[f"pyins{suffix}"] = score(est_py, truth, t_from)
        report[f"pyins{suffix}"].update(speed_x_realtime=span / wall, wall_s=wall)
        if args.estimates:
            est_py.write_csv(args.estimates / f"pyins{suffix}.csv")
    report["gnss"] = score_gnss(fixes, truth, report["start_t_s"])
    _print_table(report)
    if args.json:
        args.json.write_text(json.dumps(report, indent=2, default=_json_default) + "\n")
    return 0


def detector_stats(decisions: list[VehicleDecision], drive: Drive) -> dict:
    """The rest decisions against the RTK speed over each decision's window: how often the
    detector called rest while the car moved (> 0.3 m/s) and how much true rest it found."""
    if not decisions:
        return {"epochs": 0}
    t = np.array([d.t_s for d in decisions])
    rest = np.array([d.stationary for d in decisions])
    ok = truth_mask(drive.pos)
    speed = np.hypot(drive.pos.vel_ned_mps[ok, 0], drive.pos.vel_ned_mps[ok, 1])
    t_ref = drive.pos.t_s[ok] - drive.t0
    window = NavParams().vehicle_rest_window_s
    fast = np.array([speed[(t_ref > x - window) & (t_ref <= x)].max(initial=0.0) for x in t])
    still = np.interp(t, t_ref, speed) < 0.02
    return {"epochs": len(t), "rest_epochs": int(rest.sum()),
            "rest_while_moving_gt_0p3mps": int((rest & (fast > 0.3)).sum()),
            "true_rest_epochs": int(still.sum()),
            "true_rest_detected": int((rest & still).sum())}


def _settings(params: NavParams, degradation: Degradation) -> dict:
    return {"gnss_rate_hz": degradation.rate_hz, "gnss_sigma_ned_m": degradation.sigma_ned_m,
            "gnss_tau_s": degradation.tau_s, "gnss_vel_sigma_mps": degradation.vel_sigma_mps,
            "outages_s": OUTAGES_S, "imu_spec": IMU_SPEC, "nav_params": params.to_dict()}


def _json_default(x: object) -> object:
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(type(x))


def _fmt(v: object) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.3f}" if isinstance(v, float) else str(v)


def _print_table(r: dict) -> None:
    names = [n for n in ("ours", "ours_no_zaru", "pyins", "ours_unconstrained",
                         "pyins_unconstrained", "gnss") if n in r]
    rows = ["h_rms_m", "v_rms_m", "h_rms_outside_outages_m", "outage_h_rms_m",
            "outage_along_rms_m", "outage_cross_rms_m", "outage_h_max_m",
            "outage1_30s_h_rms_m", "outage2_60s_h_rms_m", "outage1_30s_end_h_m",
            "outage2_60s_end_h_m", "vel_rms_mps", "pitch_rms_deg", "yaw_rms_deg", "epochs",
            "speed_x_realtime"]
    print("ours_no_zaru, pyins: NHC + ZUPT (the same epochs, rest decisions and sigmas for "
          "both); ours: also ZARU at rest (pyins has none); *_unconstrained: GNSS only")
    print(f"{'metric':<26}" + "".join(f"{n.replace('_unconstrained', '_unc'):>13}"
                                      for n in names))
    for row in rows:
        print(f"{row:<26}" + "".join(f"{_fmt(r[n].get(row)):>13}" for n in names))
    print(f"speed_x_realtime: ours {r['speed_x_realtime']:.1f} wall, "
          f"{r['speed_x_realtime_cpu']:.1f} CPU time (wall clock, shared 2-core machine: noisy)")
    d = r["rest_detector"]
    if d["epochs"]:
        print(f"rest detector: {d['rest_epochs']} of {d['epochs']} epochs at rest, "
              f"{d['rest_while_moving_gt_0p3mps']} while moving > 0.3 m/s, "
              f"{d['true_rest_detected']} of {d['true_rest_epochs']} RTK-still epochs found")
    c = r["calibration"]
    print(f"calibration: time offset {c['time_offset_s']:+.3f} s (r={c['time_offset_corr']:.3f}),"
          f" mount rpy {', '.join(f'{v:.2f}' for v in c['mount_rpy_deg'])} deg, clock "
          f"{c['clock_rate_ppm']:+.1f} ppm, noise gyro {c['gyro_noise_dps_rthz']:.4f} deg/s/rtHz"
          f" accel {c['accel_noise_mps2_rthz']:.4f} m/s^2/rtHz; IMU ahead of the no-slip point "
          f"by {c['nhc_lever_x_m']:+.3f} +- {c['nhc_lever_x_sigma_m']:.3f} m, roll rate x "
          f"{ROOF_HEIGHT_M} m {c['nhc_roll_lever_rms_mps']:.3f} m/s RMS")


if __name__ == "__main__":
    sys.exit(main())
