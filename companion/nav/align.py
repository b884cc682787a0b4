"""Initial alignment: static levelling plus a heading source, or an in-flight start from GNSS.

MEMS gyros (Table 1: drift sigma 360 deg/h) cannot gyrocompass against the 15 deg/h Earth
rate, so heading always comes from outside: configuration, GNSS course once moving, or an
optical (map-matching) heading.
"""

from __future__ import annotations

import math

import numpy as np

from companion.nav.aiding import valid_variance
from companion.nav.filter import NavFilter, initial_covariance
from companion.nav.rotations import euler_to_quat
from companion.types import GnssFix

MIN_COURSE_SPEED_MPS = 3.0  # below this GNSS course is dominated by velocity noise


def level_from_accel(accel_body_mps2: np.ndarray) -> tuple[float, float]:
    """Roll and pitch (rad) from the mean specific force of a stationary IMU, Groves eq. 5.101.

    ``accel_body_mps2``: one mean vector (3,) or samples (N, 3), averaged here.
    """
    a = np.asarray(accel_body_mps2, dtype=float)
    f = a.mean(axis=0) if a.ndim == 2 else a
    if f.shape != (3,) or not np.isfinite(f).all():
        raise ValueError("level_from_accel: needs finite (3,) or (N, 3) specific force")
    norm = float(np.linalg.norm(f))
    if not 5.0 < norm < 15.0:
        raise ValueError(f"level_from_accel: |f| = {norm:.2f} m/s^2 is not ~1 g: not stationary")
    roll = math.atan2(-f[1], -f[2])
    pitch = math.atan2(f[0], math.hypot(f[1], f[2]))
    return roll, pitch


def heading_from_course(vel_ned_mps: np.ndarray, min_speed_mps: float = MIN_COURSE_SPEED_MPS
                        ) -> float | None:
    """GNSS course over ground (rad) as a heading, or None when too slow to be meaningful.

    Valid for fixed-wing and forward flight with small sideslip/crab; state so in P0.
    """
    v = np.asarray(vel_ned_mps, dtype=float)
    if v.shape != (3,) or not np.isfinite(v).all() or math.hypot(v[0], v[1]) < min_speed_mps:
        return None
    return math.atan2(v[1], v[0])


def align_static(f: NavFilter, t_s: float, lat_rad: float, lon_rad: float, height_m: float,
                 accel_body_mps2: np.ndarray, heading_rad: float,
                 pos_from_gnss: bool = False) -> None:
    """Static coarse alignment: level from averaged accelerometers, heading given;
    ``pos_from_gnss``: the position is a GNSS fix's (see ``NavFilter.initialize``)."""
    roll, pitch = level_from_accel(accel_body_mps2)
    f.initialize(t_s, lat_rad, lon_rad, height_m, np.zeros(3),
                 euler_to_quat(roll, pitch, heading_rad), pos_from_gnss=pos_from_gnss)


def align_from_gnss(f: NavFilter, fix: GnssFix, heading_rad: float | None = None,
                    roll_rad: float = 0.0, pitch_rad: float = 0.0) -> bool:
    """In-flight start: position and velocity from a fix, heading from course (or given).

    P0 is params' with the fix's position sigmas where finite. False if no heading is
    available yet (too slow and none given) or the fix is unusable.
    """
    vel = np.asarray(fix.vel_ned_mps, dtype=float)
    if not np.isfinite(vel).all() or fix.fix_type < 3:
        return False
    if heading_rad is None:
        heading_rad = heading_from_course(vel)
        if heading_rad is None:
            return False
    p0 = initial_covariance(f.params)
    if valid_variance(fix.sigma_h_m):
        p0[0, 0] = p0[1, 1] = fix.sigma_h_m**2
    if valid_variance(fix.sigma_v_m):
        p0[2, 2] = fix.sigma_v_m**2
    f.initialize(fix.t_s, math.radians(fix.lat_deg), math.radians(fix.lon_deg), fix.height_m,
                 vel, euler_to_quat(roll_rad, pitch_rad, heading_rad), p0=p0,
                 pos_from_gnss=True)
    return True
