"""Sensor error simulation on top of a truth trajectory: IMU, GNSS, optical fixes, barometer.

The IMU model uses the same parameters and noise convention as the filter (companion.nav.params):
white noises are power spectral densities, so a sample averaged over dt carries variance psd / dt;
bias and drift are first-order Gauss-Markov with steady-state variance D and correlation time tau,
simulated with the exact discrete recursion x_k+1 = a x_k + w_k, a = exp(-dt/tau),
var(w) = D (1 - a^2) (Gelb 1974, Table 3.9-1 / Maybeck vol. 1 eq. 4-113). Every random draw comes
from the numpy Generator passed in, so a seed reproduces a run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.signal import lfilter

from companion.nav.earth import offset_geodetic
from companion.nav.params import NavParams
from companion.nav.rotations import quat_to_dcm, wrap_pi
from companion.sim.trajectory import Trajectory
from companion.types import GnssFix, VisionFix

Vec3 = tuple[float, float, float]


def gauss_markov(rng: np.random.Generator, n: int, dt_s: float, var: float, tau_s: float,
                 dims: int = 3) -> np.ndarray:
    """n samples of a stationary first-order Gauss-Markov process (exact discretisation),
    starting from its steady-state distribution N(0, var)."""
    if n <= 0:
        return np.zeros((0, dims))
    a = math.exp(-dt_s / tau_s)
    w = rng.standard_normal((n, dims)) * math.sqrt(var * (1.0 - a * a))
    x0 = rng.standard_normal(dims) * math.sqrt(var)
    w[0] = x0
    return lfilter([1.0], [1.0, -a], w, axis=0)


# ---------------------------------------------------------------- IMU


@dataclass(frozen=True)
class ImuErrors:
    """IMU error model; the defaults of :meth:`from_params` are Table 1 via NavParams."""

    accel_noise_psd: float
    gyro_noise_psd: float
    accel_bias_var_m2ps4: float
    accel_bias_tau_s: float
    gyro_bias_var_rad2ps2: float
    gyro_bias_tau_s: float
    accel_const_bias_mps2: Vec3 = (0.0, 0.0, 0.0)
    gyro_const_bias_radps: Vec3 = (0.0, 0.0, 0.0)
    accel_scale: Vec3 = (0.0, 0.0, 0.0)  # scale-factor error, fraction (1e-3 = 1000 ppm)
    gyro_scale: Vec3 = (0.0, 0.0, 0.0)

    @classmethod
    def from_params(cls, p: NavParams, **overrides) -> ImuErrors:
        return cls(p.accel_noise_psd, p.gyro_noise_psd, p.accel_bias_var_m2ps4,
                   p.accel_bias_tau_s, p.gyro_bias_var_rad2ps2, p.gyro_bias_tau_s, **overrides)


@dataclass
class ImuMeasurements:
    """Measured IMU samples and the true errors that went into them (for bias-estimate checks).

    ``accel_bias_mps2[k]`` / ``gyro_bias_radps[k]`` is the total additive bias (constant +
    Gauss-Markov) of sample k, i.e. what the filter's bias states should converge to.
    """

    accel_mps2: np.ndarray
    gyro_radps: np.ndarray
    accel_bias_mps2: np.ndarray
    gyro_bias_radps: np.ndarray


def simulate_imu(traj: Trajectory, errors: ImuErrors, rng: np.random.Generator) -> ImuMeasurements:
    """Corrupt the ideal IMU of ``traj``: (1 + scale) * ideal + bias + white noise."""
    n, dt = len(traj.accel_mps2), traj.dt_s
    acc_b = np.asarray(errors.accel_const_bias_mps2) + gauss_markov(
        rng, n, dt, errors.accel_bias_var_m2ps4, errors.accel_bias_tau_s)
    gyr_b = np.asarray(errors.gyro_const_bias_radps) + gauss_markov(
        rng, n, dt, errors.gyro_bias_var_rad2ps2, errors.gyro_bias_tau_s)
    acc = (1.0 + np.asarray(errors.accel_scale)) * traj.accel_mps2 + acc_b
    gyr = (1.0 + np.asarray(errors.gyro_scale)) * traj.gyro_radps + gyr_b
    acc += rng.standard_normal((n, 3)) * math.sqrt(errors.accel_noise_psd / dt)
    gyr += rng.standard_normal((n, 3)) * math.sqrt(errors.gyro_noise_psd / dt)
    return ImuMeasurements(acc, gyr, acc_b, gyr_b)


# ---------------------------------------------------------------- GNSS


@dataclass(frozen=True)
class GnssJump:
    """A position step of ``offset_ned_m`` between ``t0_s`` and ``t1_s`` (glitch, multipath)."""

    t0_s: float
    t1_s: float
    offset_ned_m: Vec3


@dataclass(frozen=True)
class SpoofRamp:
    """Slow spoofing from ``t0_s``: the reported position drifts at ``rate_ned_mps`` from zero
    offset and the reported velocity carries the same rate, so both stay mutually consistent."""

    t0_s: float
    rate_ned_mps: Vec3
    t1_s: float = math.inf


@dataclass(frozen=True)
class GnssConfig:
    """GNSS receiver errors; white sigmas default to Table 1 (5, 6, 10 m; 0.05 m/s)."""

    rate_hz: float = 5.0
    pos_sigma_ned_m: Vec3 = (5.0, 6.0, 10.0)
    vel_sigma_mps: float = 0.05
    corr_sigma_ned_m: Vec3 = (0.0, 0.0, 0.0)  # first-order time-correlated part
    corr_tau_s: float = 60.0
    outages: tuple[tuple[float, float], ...] = ()
    jumps: tuple[GnssJump, ...] = ()
    spoof: SpoofRamp | None = None
    lever_arm_body_m: Vec3 = (0.0, 0.0, 0.0)
    report_sigmas: bool = False  # fill GnssFix sigma fields (else the filter uses its params)

    @classmethod
    def from_params(cls, p: NavParams, **overrides) -> GnssConfig:
        base = {"pos_sigma_ned_m": tuple(math.sqrt(v) for v in p.gnss_pos_var_ned_m2),
                "vel_sigma_mps": math.sqrt(p.gnss_vel_var_m2ps2)}
        return cls(**{**base, **overrides})


@dataclass
class GnssSeries:
    """Simulated fixes and, per fix, the IMU epoch index and the total error injected."""

    fixes: list[GnssFix]
    index: np.ndarray
    pos_err_ned_m: np.ndarray
    vel_err_ned_mps: np.ndarray
    spoofed: np.ndarray  # bool per fix: a jump or spoofing offset is active


def _epochs(traj: Trajectory, rate_hz: float) -> np.ndarray:
    """IMU epoch indices of a sensor running at ``rate_hz`` (the nearest integer divisor)."""
    if rate_hz <= 0.0:
        raise ValueError("sensor rate must be > 0")
    step = max(1, round(1.0 / (rate_hz * traj.dt_s)))
    return np.arange(step, len(traj.t_s), step)


def simulate_gnss(traj: Trajectory, cfg: GnssConfig, rng: np.random.Generator) -> GnssSeries:
    """GNSS fixes at the antenna: white + correlated errors, outages, jumps and spoofing."""
    idx = _epochs(traj, cfg.rate_hz)
    t = traj.t_s[idx]
    keep = np.ones(len(idx), bool)
    for t0, t1 in cfg.outages:
        keep &= ~((t >= t0) & (t < t1))
    n = len(idx)
    err = rng.standard_normal((n, 3)) * np.asarray(cfg.pos_sigma_ned_m)
    if any(cfg.corr_sigma_ned_m):
        dt = float(t[1] - t[0]) if n > 1 else 1.0
        err += gauss_markov(rng, n, dt, 1.0, cfg.corr_tau_s) * np.asarray(cfg.corr_sigma_ned_m)
    verr = rng.standard_normal((n, 3)) * cfg.vel_sigma_mps
    spoofed = np.zeros(n, bool)
    for j in cfg.jumps:
        on = (t >= j.t0_s) & (t < j.t1_s)
        err[on] += np.asarray(j.offset_ned_m)
        spoofed |= on
    if cfg.spoof is not None:
        on = (t >= cfg.spoof.t0_s) & (t < cfg.spoof.t1_s)
        rate = np.asarray(cfg.spoof.rate_ned_mps)
        err[on] += (t[on] - cfg.spoof.t0_s)[:, None] * rate
        verr[on] += rate
        spoofed |= on
    lever = np.asarray(cfg.lever_arm_body_m, float)
    fixes: list[GnssFix] = []
    for i in np.flatnonzero(keep):
        k = int(idx[i])
        c_nb = quat_to_dcm(traj.q_nb[k])
        w_nb_body = traj.gyro_radps[k - 1]  # lever-arm velocity; Earth/transport rates negligible
        pos = c_nb @ lever + err[i]
        vel = traj.vel_ned_mps[k] + c_nb @ np.cross(w_nb_body, lever) + verr[i]
        lat, lon, h = offset_geodetic(traj.lat_rad[k], traj.lon_rad[k], traj.height_m[k], pos)
        sig = cfg.pos_sigma_ned_m
        fixes.append(GnssFix(
            t_s=float(t[i]), lat_deg=math.degrees(lat), lon_deg=math.degrees(lon), height_m=h,
            vel_ned_mps=vel,
            sigma_h_m=math.hypot(sig[0], sig[1]) / math.sqrt(2) if cfg.report_sigmas else math.nan,
            sigma_v_m=sig[2] if cfg.report_sigmas else math.nan,
            sigma_vel_mps=cfg.vel_sigma_mps if cfg.report_sigmas else math.nan,
            fix_type=3, satellites=12))
    return GnssSeries(fixes, idx[keep], err[keep], verr[keep], spoofed[keep])


# ---------------------------------------------------------------- optical


@dataclass(frozen=True)
class OpticalConfig:
    """Scene-matching fixes: heading (Table 1 variance) and optionally horizontal position.

    ``pos_sigma_m=None`` gives the paper's heading-only fixes. Each fix is stamped at capture
    and delivered ``latency_s`` later. With ``ground_height_m`` (flat ground, ellipsoidal) a fix
    carries its line of sight along ``axis_body`` to that ground, as the scene matcher's do, so
    the filter fuses the ground point; the noise is then that of the ground point.
    """

    rate_hz: float = 1.0
    heading_var_rad2: float = 1.225e-5
    pos_sigma_m: float | None = None
    latency_s: float = 0.15
    outages: tuple[tuple[float, float], ...] = ()
    lever_arm_body_m: Vec3 = (0.0, 0.0, 0.0)  # IMU to camera centre, body FRD
    ground_height_m: float | None = None
    axis_body: Vec3 = (0.0, 0.0, 1.0)  # the camera's optical axis, body FRD (unit)

    @classmethod
    def from_params(cls, p: NavParams, **overrides) -> OpticalConfig:
        return cls(heading_var_rad2=p.optical_heading_var_rad2, **overrides)


@dataclass(frozen=True)
class OpticalFix:
    """A fix with its delivery time; ``fix.ok`` and finite lat/lon iff it carries position."""

    arrival_s: float
    fix: VisionFix
    has_position: bool


def simulate_optical(traj: Trajectory, cfg: OpticalConfig,
                     rng: np.random.Generator) -> list[OpticalFix]:
    """Optical fixes of the camera centre (IMU position + C_nb lever arm)."""
    out: list[OpticalFix] = []
    lever = np.asarray(cfg.lever_arm_body_m, float)
    for k in _epochs(traj, cfg.rate_hz):
        t = float(traj.t_s[k])
        if any(t0 <= t < t1 for t0, t1 in cfg.outages):
            continue
        hdg = wrap_pi(float(traj.euler_rad[k, 2])
                      + rng.standard_normal() * math.sqrt(cfg.heading_var_rad2))
        cov = np.zeros((3, 3))
        cov[2, 2] = cfg.heading_var_rad2
        lat = lon = math.nan
        los = np.full(3, np.nan)
        if cfg.pos_sigma_m is not None:
            c_nb = quat_to_dcm(traj.q_nb[k])
            d = c_nb @ lever
            if cfg.ground_height_m is not None:
                axis_ned = c_nb @ np.asarray(cfg.axis_body, float)
                los = axis_ned * (traj.height_m[k] - d[2] - cfg.ground_height_m) / axis_ned[2]
            d[:2] += rng.standard_normal(2) * cfg.pos_sigma_m
            lat_r, lon_r, _ = offset_geodetic(traj.lat_rad[k], traj.lon_rad[k],
                                              traj.height_m[k], d)
            lat, lon = math.degrees(lat_r), math.degrees(lon_r)
            cov[0, 0] = cov[1, 1] = cfg.pos_sigma_m**2
        else:
            cov[0, 0] = cov[1, 1] = math.inf
        fix = VisionFix(t_s=t, ok=True, lat_deg=lat, lon_deg=lon, heading_rad=hdg, cov_neh=cov,
                        quality=1.0, inliers=100)
        if cfg.ground_height_m is not None and cfg.pos_sigma_m is not None:
            fix.los_ned_m, fix.ground_height_m = los, float(cfg.ground_height_m)
            fix.los_body = np.asarray(cfg.axis_body, float)
        out.append(OpticalFix(t + cfg.latency_s, fix, cfg.pos_sigma_m is not None))
    return out


# ---------------------------------------------------------------- barometer


@dataclass(frozen=True)
class BaroConfig:
    """Barometric height: white noise plus a slowly wandering Gauss-Markov offset."""

    rate_hz: float = 10.0
    sigma_m: float = 0.5
    bias_sigma_m: float = 0.0
    bias_tau_s: float = 300.0


@dataclass
class BaroSeries:
    t_s: np.ndarray
    height_m: np.ndarray
    index: np.ndarray
    var_m2: float = field(default=0.0)


def simulate_baro(traj: Trajectory, cfg: BaroConfig, rng: np.random.Generator) -> BaroSeries:
    idx = _epochs(traj, cfg.rate_hz)
    h = traj.height_m[idx] + rng.standard_normal(len(idx)) * cfg.sigma_m
    if cfg.bias_sigma_m > 0.0:
        h += gauss_markov(rng, len(idx), 1.0 / cfg.rate_hz, cfg.bias_sigma_m**2,
                          cfg.bias_tau_s, dims=1)[:, 0]
    return BaroSeries(traj.t_s[idx], h, idx, cfg.sigma_m**2 + cfg.bias_sigma_m**2)
