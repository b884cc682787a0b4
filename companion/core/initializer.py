"""When and how the filter starts: in flight from GNSS, or by static coarse alignment.

The initializer watches IMU, GNSS and the autopilot's ATTITUDE and starts the filter (through
``companion.nav.align``) once it has what a start needs; until then ``status`` says, in words an
operator understands, what it is waiting for (a bad GNSS fix at start never starts the filter).
GPS_RAW_INT carries no vertical velocity: a start takes it as 0 (level flight), and the filter's
P0 velocity sigma covers a climb of a few m/s.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from companion.config import option
from companion.nav.align import align_from_gnss, align_static, heading_from_course
from companion.nav.earth import gravity_mps2
from companion.nav.filter import NavFilter
from companion.types import GnssFix, ImuSample

ATTITUDE_MAX_AGE_S = 1.0  # an ATTITUDE older than this is not used to start
REST_GYRO_RADPS = 0.02  # mean |gyro| below this (and accel steady): at rest
REST_ACCEL_STD_MPS2 = 0.2
REST_MAX_SPEED_MPS = 0.5


@dataclass(frozen=True)
class InitConfig:
    mode: str = option(
        "auto",
        "filter start: gnss = in flight from a good GNSS fix (attitude from the autopilot's "
        "ATTITUDE, else level with heading from course); static = coarse alignment at rest; "
        "auto = static if the vehicle is at rest, else gnss",
        choices=("auto", "gnss", "static"),
    )
    static_s: float = option(2.0, "averaging time of the static alignment", gt=0)
    heading_deg: float = option(float("nan"),
                                "heading for static alignment when nothing better is known "
                                "(nan = use the autopilot's ATTITUDE yaw)")
    max_sigma_h_m: float = option(10.0, "a fix worse than this (horizontal 1-sigma) cannot start "
                                        "the filter; the service waits, saying why", gt=0)
    min_fix_type: int = option(3, "GPS fix type needed to start (3 = 3D)", min=2, max=6)
    min_speed_mps: float = option(3.0, "ground speed above which GNSS course gives heading", gt=0)


class Initializer:
    """Collects what a filter start needs; ``gnss()`` returns a StartPoint when it can start."""

    def __init__(self, cfg: InitConfig) -> None:
        self.cfg = cfg
        self.status = "waiting for GNSS"
        self._imu: deque[ImuSample] = deque()
        self._attitude: tuple[float, np.ndarray] | None = None

    def imu(self, sample: ImuSample) -> None:
        """Keep the last ``static_s`` of IMU samples for levelling and the rest test."""
        self._imu.append(sample)
        while self._imu and self._imu[0].t_s < sample.t_s - self.cfg.static_s:
            self._imu.popleft()

    def attitude(self, t_s: float, euler_rad: np.ndarray) -> None:
        """The autopilot's own attitude estimate (roll, pitch, yaw), used only to start."""
        if np.all(np.isfinite(euler_rad)):
            self._attitude = (t_s, np.asarray(euler_rad, dtype=float))

    def _recent_attitude(self, t_s: float) -> np.ndarray | None:
        if self._attitude is None or abs(t_s - self._attitude[0]) > ATTITUDE_MAX_AGE_S:
            return None
        return self._attitude[1]

    def _at_rest(self, fix: GnssFix) -> np.ndarray | None:
        """Mean specific force if the IMU window shows the vehicle at rest, else None."""
        if len(self._imu) < 10 or self._imu[-1].t_s - self._imu[0].t_s < 0.9 * self.cfg.static_s:
            return None
        accel = np.array([s.accel_mps2 for s in self._imu])
        gyro = np.array([s.gyro_radps for s in self._imu])
        g = gravity_mps2(math.radians(fix.lat_deg), fix.height_m)
        mean_accel = accel.mean(axis=0)
        speed = float(np.hypot(*fix.vel_ned_mps[:2])) if np.all(np.isfinite(fix.vel_ned_mps[:2])) \
            else 0.0
        steady = (float(np.linalg.norm(gyro.mean(axis=0))) < REST_GYRO_RADPS
                  and float(accel.std(axis=0).max()) < REST_ACCEL_STD_MPS2
                  and abs(float(np.linalg.norm(mean_accel)) - g) < 3 * REST_ACCEL_STD_MPS2
                  and speed < REST_MAX_SPEED_MPS)
        return mean_accel if steady else None

    def _fix_problem(self, fix: GnssFix) -> str:
        if fix.fix_type < self.cfg.min_fix_type:
            return f"GNSS fix type {fix.fix_type} < {self.cfg.min_fix_type}"
        if not (math.isfinite(fix.lat_deg) and math.isfinite(fix.lon_deg)
                and math.isfinite(fix.height_m)):
            return "GNSS position not finite"
        if math.isfinite(fix.sigma_h_m) and fix.sigma_h_m > self.cfg.max_sigma_h_m:
            return f"GNSS sigma {fix.sigma_h_m:.1f} m > {self.cfg.max_sigma_h_m:g} m"
        return ""

    def try_start(self, nav: NavFilter, fix: GnssFix) -> str | None:
        """Start ``nav`` at this fix if possible; return how (for the log), else None and
        ``status`` says why."""
        problem = self._fix_problem(fix)
        if problem:
            self.status = f"waiting: {problem}"
            return None
        lat, lon = math.radians(fix.lat_deg), math.radians(fix.lon_deg)
        mode = self.cfg.mode
        rest_accel = self._at_rest(fix) if mode in ("auto", "static") else None
        if mode == "static" and rest_accel is None:
            self.status = f"waiting: static alignment needs {self.cfg.static_s:g} s at rest"
            return None
        att = self._recent_attitude(fix.t_s)
        if rest_accel is not None:
            if math.isfinite(self.cfg.heading_deg):
                yaw = math.radians(self.cfg.heading_deg)
            elif att is not None:
                yaw = float(att[2])
            else:
                self.status = "waiting: static alignment needs init.heading_deg or ATTITUDE"
                return None
            align_static(nav, fix.t_s, lat, lon, fix.height_m, rest_accel, yaw,
                         pos_from_gnss=True)
            return "static"
        vel = np.asarray(fix.vel_ned_mps, dtype=float).copy()
        if not np.all(np.isfinite(vel[:2])):
            self.status = "waiting: GNSS velocity unknown"
            return None
        if not math.isfinite(vel[2]):
            vel[2] = 0.0
        fix = replace(fix, vel_ned_mps=vel)
        if att is not None:
            align_from_gnss(nav, fix, float(att[2]), float(att[0]), float(att[1]))
            return "gnss+attitude"
        heading = heading_from_course(vel, self.cfg.min_speed_mps)
        if heading is None:
            self.status = "waiting: no ATTITUDE and GNSS speed too low for a heading"
            return None
        align_from_gnss(nav, fix, heading)
        return "gnss+course"
