"""Simulated sensor data as an autopilot source (companion.loopback.autopilot.AutopilotSource).

Lets ``companion sim`` and loopback tests fly a truth trajectory with Table 1 sensor errors
through the simulated MAVLink autopilot, then score the service's output against the same truth.
"""

from __future__ import annotations

import numpy as np

from companion.sim.run import SensorData
from companion.types import GnssFix


class TrajectorySource:
    """IMU samples, GNSS fixes and the autopilot's attitude from one simulated flight.

    Times are the trajectory's (s from its start). ``gnss_at`` returns the newest fix at or
    before ``t_s``, or None when that fix is older than ``max_fix_age_s`` (an outage).
    ``attitude_at`` is the autopilot's own estimate, taken as truth.
    """

    def __init__(self, data: SensorData, max_fix_age_s: float = 1.0) -> None:
        self.data = data
        self.max_fix_age_s = max_fix_age_s
        self._k = 0
        fixes = data.gnss.fixes if data.gnss is not None else []
        self._fixes: list[GnssFix] = fixes
        self._fix_t = np.array([f.t_s for f in fixes])

    def next_imu(self) -> tuple[float, np.ndarray, np.ndarray] | None:
        k = self._k
        if k >= len(self.data.imu.accel_mps2):
            return None
        self._k += 1
        return (float(self.data.traj.t_s[k + 1]), self.data.imu.accel_mps2[k],
                self.data.imu.gyro_radps[k])

    def gnss_at(self, t_s: float) -> GnssFix | None:
        i = int(np.searchsorted(self._fix_t, t_s + 1e-9, side="right")) - 1
        if i < 0 or t_s - self._fix_t[i] > self.max_fix_age_s:
            return None
        return self._fixes[i]

    def baro_at(self, t_s: float) -> float | None:
        """The newest simulated barometric height at or before ``t_s`` (None without one)."""
        baro = self.data.baro
        if baro is None:
            return None
        i = int(np.searchsorted(baro.t_s, t_s + 1e-9, side="right")) - 1
        return float(baro.height_m[i]) if i >= 0 else None

    def attitude_at(self, t_s: float) -> np.ndarray | None:
        t = self.data.traj.t_s
        k = int(np.clip(np.round((t_s - t[0]) / self.data.traj.dt_s), 0, len(t) - 1))
        return self.data.traj.euler_rad[k].copy()
