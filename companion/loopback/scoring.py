"""Truth of a simulated flight at any time, and the errors of an estimate against it."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from companion.nav.earth import offset_ne_m
from companion.nav.rotations import quat_to_dcm
from companion.sim.trajectory import Trajectory
from companion.types import VisionFix


class Truth:
    """Linear interpolation of a trajectory's truth (position, velocity; attitude by slerp)."""

    def __init__(self, traj: Trajectory, end_s: float | None = None) -> None:
        self.traj = traj
        self.t = traj.t_s
        self.end_s = float(traj.t_s[-1] if end_s is None else min(end_s, traj.t_s[-1]))
        # scipy quaternions are scalar-last
        self._rot = Rotation.from_quat(traj.q_nb[:, [1, 2, 3, 0]])

    def _index(self, t_s: float) -> tuple[int, float] | None:
        if not (self.t[0] <= t_s <= self.end_s):
            return None
        k = min(int(np.searchsorted(self.t, t_s, side="right")) - 1, len(self.t) - 2)
        return k, (t_s - self.t[k]) / (self.t[k + 1] - self.t[k])

    def _lerp(self, x: np.ndarray, k: int, w: float) -> np.ndarray:
        return (1.0 - w) * x[k] + w * x[k + 1]

    def position_at(self, t_s: float) -> tuple[float, float, float] | None:
        """(lat rad, lon rad, height m), None outside the flight."""
        kw = self._index(t_s)
        if kw is None:
            return None
        k, w = kw
        return (float(self._lerp(self.traj.lat_rad, k, w)),
                float(self._lerp(self.traj.lon_rad, k, w)),
                float(self._lerp(self.traj.height_m, k, w)))

    def pose_at(self, t_s: float) -> tuple[float, float, float, np.ndarray] | None:
        """(lat deg, lon deg, height m, [roll, pitch, yaw] rad) for rendering a camera."""
        kw = self._index(t_s)
        if kw is None:
            return None
        k, w = kw
        lat, lon, h = self.position_at(t_s)
        euler = self.traj.euler_rad[k] if w < 0.5 else self.traj.euler_rad[k + 1]
        return math.degrees(lat), math.degrees(lon), h, np.asarray(euler, dtype=float)

    def _offset_ne_m(self, t_s: float, lat_deg: float, lon_deg: float) -> np.ndarray | None:
        """(north, east) m of an estimate from truth on the local curvilinear grid."""
        pos = self.position_at(t_s)
        if pos is None or not (math.isfinite(lat_deg) and math.isfinite(lon_deg)):
            return None
        lat, lon, h = pos
        return offset_ne_m(lat_deg, lon_deg, math.degrees(lat), math.degrees(lon), h)

    def ned_error_m(self, t_s: float, lat_deg: float, lon_deg: float, height_m: float
                    ) -> np.ndarray:
        """(north, east, down) m of an estimate from truth; NaN outside the flight."""
        d = self._offset_ne_m(t_s, lat_deg, lon_deg)
        if d is None:
            return np.full(3, np.nan)
        return np.array([d[0], d[1], self.position_at(t_s)[2] - height_m])

    def horizontal_error_m(self, t_s: float, lat_deg: float, lon_deg: float) -> float:
        """Horizontal distance (m, local curvilinear) of an estimate from truth; NaN outside."""
        d = self._offset_ne_m(t_s, lat_deg, lon_deg)
        return math.nan if d is None else float(math.hypot(*d))

    def ground_point_error_m(self, fix: VisionFix, t_s: float) -> float:
        """Horizontal distance of a fix's ground point (camera + its line of sight: what the
        filter fuses) from where the true optical axis meets the fix's flat ground; NaN outside
        the flight or for a fix without a line of sight."""
        d = self._offset_ne_m(t_s, fix.lat_deg, fix.lon_deg)
        los = np.asarray(fix.los_ned_m, dtype=float)
        if d is None or not (np.all(np.isfinite(los)) and math.isfinite(fix.ground_height_m)):
            return math.nan
        true_los = self.line_of_sight_ned_m(t_s, fix.los_body, fix.ground_height_m)
        return float(math.hypot(*(d + los[:2] - true_los[:2])))

    def line_of_sight_ned_m(self, t_s: float, axis_body: np.ndarray, ground_height_m: float
                            ) -> np.ndarray | None:
        """The true camera-to-ground vector (NED m) along ``axis_body`` to flat ground at
        ``ground_height_m``, with the attitude ``pose_at`` uses; None outside the flight."""
        kw = self._index(t_s)
        if kw is None:
            return None
        k, w = kw
        axis = quat_to_dcm(self.traj.q_nb[k if w < 0.5 else k + 1]) @ np.asarray(axis_body)
        return axis * (self.position_at(t_s)[2] - ground_height_m) / axis[2]

    def velocity_error_mps(self, t_s: float, vel_ned_mps: np.ndarray) -> float:
        kw = self._index(t_s)
        if kw is None:
            return math.nan
        return float(np.linalg.norm(np.asarray(vel_ned_mps) - self._lerp(self.traj.vel_ned_mps,
                                                                          *kw)))

    def attitude_error_deg(self, t_s: float, q_nb: np.ndarray) -> float:
        """Angle of the rotation between true and estimated attitude."""
        kw = self._index(t_s)
        if kw is None:
            return math.nan
        k, w = kw
        true = self._rot[k] if w < 0.5 else self._rot[k + 1]
        est = Rotation.from_quat(np.asarray(q_nb)[[1, 2, 3, 0]])
        return math.degrees((true * est.inv()).magnitude())
