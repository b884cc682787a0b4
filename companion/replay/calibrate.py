"""Working out an IMU installation from data: noise by Allan deviation, the time offset to a
reference by cross-correlation, and the mounting rotation by a Wahba fit.

These answer, from a recording, what a data sheet or an integrator's notes may get wrong: how
noisy the IMU really is where it sits, how late its time stamps are, and how it is turned
relative to the vehicle; and where its no-slip point is (for a non-holonomic constraint).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation


def allan_deviation(x: np.ndarray, dt_s: float, tau_s: float) -> np.ndarray:
    """Non-overlapping Allan deviation of each column at cluster time ``tau_s``
    (IEEE Std 952-1997, eq. C.1). Multiply by sqrt(tau) for a white-noise density."""
    m = max(round(tau_s / dt_s), 1)
    x = np.asarray(x, dtype=float).reshape(len(x), -1)
    n = len(x) // m
    if n < 3:
        raise ValueError(f"need at least 3 clusters of {tau_s} s, have {len(x) * dt_s:.1f} s")
    y = x[: n * m].reshape(n, m, -1).mean(axis=1)
    return np.sqrt(0.5 * np.mean(np.diff(y, axis=0) ** 2, axis=0))


def time_offset_s(t_a: np.ndarray, a: np.ndarray, t_b: np.ndarray, b: np.ndarray,
                  max_lag_s: float = 0.5, step_s: float = 0.005) -> tuple[float, float]:
    """Lag to add to ``t_a`` so that signal ``a`` best matches ``b`` (normalised
    cross-correlation over a grid of lags); returns (lag, peak correlation)."""
    lags = np.arange(-max_lag_s, max_lag_s + step_s / 2, step_s)
    b0 = b - b.mean()
    best = (0.0, -math.inf)
    for lag in lags:
        ai = np.interp(t_b, t_a + lag, a, left=np.nan, right=np.nan)
        ok = np.isfinite(ai)
        if ok.sum() < 10:
            continue
        x, y = ai[ok] - ai[ok].mean(), b0[ok] - b0[ok].mean()
        r = float(x @ y / math.sqrt((x @ x) * (y @ y)))
        if r > best[1]:
            best = (float(lag), r)
    return best


def vehicle_specific_force(vel_ned_mps: np.ndarray, t_s: np.ndarray,
                           gravity_mps2: float) -> tuple[np.ndarray, np.ndarray]:
    """Specific force in the vehicle frame (FRD, roll taken as 0) from a reference velocity.

    f_v = C_vn (a_n - g_n), with heading from the course and pitch from the climb angle
    (Groves 2013 eq. 2.24 for C, eq. 5.50's f = a - g). Returns (f_v (n,3), course rad).
    """
    acc_n = np.gradient(vel_ned_mps, t_s, axis=0)
    course = np.arctan2(vel_ned_mps[:, 1], vel_ned_mps[:, 0])
    pitch = np.arctan2(-vel_ned_mps[:, 2], np.hypot(vel_ned_mps[:, 0], vel_ned_mps[:, 1]))
    f_n = acc_n - np.array([0.0, 0.0, gravity_mps2])
    c_nv = Rotation.from_euler("ZYX", np.column_stack([course, pitch, np.zeros_like(course)]))
    return c_nv.inv().apply(f_n), course


def mount_rotation(f_sensor: np.ndarray, f_vehicle: np.ndarray) -> tuple[np.ndarray, float]:
    """C_sv (vehicle -> sensor axes) minimising sum |f_s - C_sv f_v|^2 (Wahba's problem, solved
    by SVD in scipy's ``align_vectors``); returns (C_sv, RMS residual m/s^2)."""
    rot, _ = Rotation.align_vectors(f_sensor, f_vehicle)
    resid = f_sensor - rot.apply(f_vehicle)
    return rot.as_matrix(), float(np.sqrt(np.mean(np.sum(resid**2, axis=1))))


def regular_sample_times(t_s: np.ndarray, gap_factor: float = 1.5) -> np.ndarray:
    """Sample times of a fixed-rate sensor stamped by a jittery clock: per run of samples without
    a gap (an interval over ``gap_factor`` x the median), the least-squares line through
    (index, stamp). Time-stamp jitter otherwise enters every increment as rate x jitter noise."""
    t = np.asarray(t_s, dtype=float)
    if len(t) < 3:
        return t.copy()
    dt = np.diff(t)
    breaks = np.flatnonzero(dt > gap_factor * np.median(dt)) + 1
    out = np.empty_like(t)
    for seg in np.split(np.arange(len(t)), breaks):
        if len(seg) < 3:
            out[seg] = t[seg]
            continue
        slope, offset = np.polyfit(seg - seg[0], t[seg], 1)
        out[seg] = offset + slope * (seg - seg[0])
    return out


def no_slip_offset_m(t_s: np.ndarray, course_rad: np.ndarray, speed_mps: np.ndarray,
                     yaw_rate_radps: np.ndarray, use: np.ndarray) -> tuple[float, float]:
    """Distance d (m) of the sensor ahead of the vehicle's no-slip point (rear-axle centre),
    and its 1-sigma, from a reference course and a yaw rate at the same epochs.

    A point d ahead of a non-slipping axle moves sideways at d w: its course is the heading
    plus the slip beta = d w / v, so course rate - yaw rate = d (w' / v - w v' / v^2) (the
    kinematic bicycle model, Rajamani 2012 section 2.2). Least squares with a constant (a
    residual gyro bias) over the epochs ``use`` (well above zero speed, reference good); the
    derivatives are taken over the whole series. The yaw rate must be time-aligned with the
    course and centred (a lag of dt biases d by v dt).
    """
    rate = np.gradient(np.unwrap(course_rad), t_s)[use]
    w = yaw_rate_radps[use]
    dw = np.gradient(yaw_rate_radps, t_s)[use]
    v = speed_mps[use]
    dv = np.gradient(speed_mps, t_s)[use]
    x = np.column_stack([np.ones_like(v), dw / v - w * dv / v**2])
    y = rate - w
    coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    resid = y - x @ coef
    cov = np.linalg.inv(x.T @ x) * resid.var(ddof=2)
    return float(coef[1]), float(math.sqrt(cov[1, 1]))
