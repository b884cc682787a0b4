"""The estimates table a replay produces, and its CSV form (documented in docs/replay.md).

Columns: ``t_s, lat_deg, lon_deg, alt_m, vn_mps, ve_mps, vd_mps, roll_deg, pitch_deg, yaw_deg``
and a 1-sigma column for each (``sigma_<name>``; position sigmas in metres north/east/down,
attitude sigmas in degrees). ``alt_m`` is the ellipsoidal height (docs/conventions.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.logs.model import Reference
from companion.nav.rotations import euler_to_dcm
from companion.types import NavState

VALUE_COLUMNS = ("lat_deg", "lon_deg", "alt_m", "vn_mps", "ve_mps", "vd_mps",
                 "roll_deg", "pitch_deg", "yaw_deg")
SIGMA_COLUMNS = ("sigma_north_m", "sigma_east_m", "sigma_down_m", "sigma_vn_mps",
                 "sigma_ve_mps", "sigma_vd_mps", "sigma_roll_deg", "sigma_pitch_deg",
                 "sigma_yaw_deg")
COLUMNS = ("t_s", *VALUE_COLUMNS, *SIGMA_COLUMNS)


def euler_sigma_rad(euler_rad: np.ndarray, cov_att_ned: np.ndarray) -> np.ndarray:
    """1-sigma of roll, pitch, yaw from the covariance of the NED attitude error vector.

    A small rotation phi of the navigation frame changes the ZYX angles by E^-1 C_bn phi
    (Groves 2013, eq. 2.58 rate relation applied to an angle increment).
    """
    roll, pitch, _ = (float(v) for v in euler_rad)
    cp = math.cos(pitch)
    if abs(cp) < 1e-6:
        return np.full(3, np.nan)
    sr, cr, tp = math.sin(roll), math.cos(roll), math.tan(pitch)
    e_inv = np.array([[1.0, sr * tp, cr * tp], [0.0, cr, -sr], [0.0, sr / cp, cr / cp]])
    c_bn = euler_to_dcm(*(float(v) for v in euler_rad)).T
    j = e_inv @ c_bn
    return np.sqrt(np.clip(np.diag(j @ cov_att_ned @ j.T), 0.0, None))


def state_row(nav: NavState) -> np.ndarray:
    """One table row (COLUMNS order) from a filter state."""
    cov = nav.cov
    pos_sd = np.sqrt(np.clip(np.diag(cov)[0:3], 0.0, None))
    vel_sd = np.sqrt(np.clip(np.diag(cov)[3:6], 0.0, None))
    att_sd = np.degrees(euler_sigma_rad(nav.euler_rad, cov[6:9, 6:9]))
    euler = np.degrees(nav.euler_rad)
    euler[2] %= 360.0
    return np.concatenate(([nav.t_s, nav.lat_deg, nav.lon_deg, nav.height_m],
                           nav.vel_ned_mps, euler, pos_sd, vel_sd, att_sd))


@dataclass(slots=True)
class Estimates:
    """The replay output: an (n, len(COLUMNS)) array with named access."""

    table: np.ndarray

    @classmethod
    def from_states(cls, states: list[NavState]) -> Estimates:
        if not states:
            return cls(np.empty((0, len(COLUMNS))))
        return cls(np.vstack([state_row(s) for s in states]))

    def __len__(self) -> int:
        return len(self.table)

    def col(self, name: str) -> np.ndarray:
        return self.table[:, COLUMNS.index(name)]

    def to_reference(self, source: str) -> Reference:
        """The same trajectory as a Reference (to compare two replays)."""
        return Reference(source, self.col("t_s"), self.col("lat_deg"), self.col("lon_deg"),
                         self.col("alt_m"), self.table[:, 4:7], self.table[:, 7:10])

    def write_csv(self, path: str | Path) -> None:
        fmt = ["%.6f", "%.9f", "%.9f", "%.4f", *["%.4f"] * 3, *["%.4f"] * 3, *["%.5g"] * 9]
        np.savetxt(path, self.table, delimiter=",", header=",".join(COLUMNS), comments="",
                   fmt=fmt)

    @classmethod
    def read_csv(cls, path: str | Path) -> Estimates:
        with open(path) as fh:
            header = fh.readline().strip().split(",")
        missing = [c for c in COLUMNS[:10] if c not in header]
        if missing:
            raise ValueError(f"{path}: not an estimates CSV (missing {', '.join(missing)})")
        raw = np.atleast_2d(np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2))
        table = np.full((len(raw), len(COLUMNS)), np.nan)
        for j, name in enumerate(COLUMNS):
            if name in header:
                table[:, j] = raw[:, header.index(name)]
        return cls(table)
