"""Differences between a replay's estimates and a reference, and their summary statistics.

The estimates (higher rate) are interpolated linearly to each reference epoch inside their
common span; an epoch further than ``max_gap_s`` from any estimate is left out. Position
differences are local north/east/down metres (radii of curvature at the reference point,
Groves 2013 eqs. 2.105-2.106 - exact to < 1 mm for differences of metres); angle differences
are wrapped to +-180 deg. Everything is estimate minus reference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.logs.model import Reference
from companion.nav.earth import radii_m
from companion.replay.estimates import Estimates


@dataclass(slots=True)
class Comparison:
    source: str
    t_s: np.ndarray
    d_ned_m: np.ndarray  # (n, 3)
    d_vel_ned_mps: np.ndarray  # (n, 3)
    d_euler_deg: np.ndarray  # (n, 3)
    sigma: np.ndarray  # (n, 9): north, east, down m; vn, ve, vd m/s; roll, pitch, yaw deg

    def __len__(self) -> int:
        return len(self.t_s)


def _interp(t_new: np.ndarray, t: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.column_stack([np.interp(t_new, t, y[:, j]) for j in range(y.shape[1])])


def _interp_angles_deg(t_new: np.ndarray, t: np.ndarray, a_deg: np.ndarray) -> np.ndarray:
    """Interpolate angles through their unwrapped form so 359 -> 1 deg does not sweep back."""
    un = np.degrees(np.unwrap(np.radians(a_deg), axis=0))
    return _interp(t_new, t, un)


def wrap_deg(a: np.ndarray) -> np.ndarray:
    return (a + 180.0) % 360.0 - 180.0


def compare(est: Estimates, ref: Reference, max_gap_s: float = 0.5) -> Comparison:
    """Estimate minus reference at the reference epochs covered by the estimates."""
    t_e = est.col("t_s")
    empty = Comparison(ref.source, np.empty(0), *(np.empty((0, 3)),) * 3, np.empty((0, 9)))
    if len(t_e) < 2 or len(ref) == 0:
        return empty
    inside = (ref.t_s >= t_e[0]) & (ref.t_s <= t_e[-1])
    idx = np.clip(np.searchsorted(t_e, ref.t_s), 1, len(t_e) - 1)
    gap = np.minimum(np.abs(ref.t_s - t_e[idx - 1]), np.abs(t_e[idx] - ref.t_s))
    sel = inside & (gap <= max_gap_s)
    if not np.any(sel):
        return empty
    t = ref.t_s[sel]
    table = est.table
    vals = _interp(t, t_e, table[:, 1:7])
    euler = _interp_angles_deg(t, t_e, table[:, 7:10])
    sigma = _interp(t, t_e, table[:, 10:19])
    lat_r, lon_r, h_r = ref.lat_deg[sel], ref.lon_deg[sel], ref.height_m[sel]
    d_ned = np.full((len(t), 3), np.nan)
    for i in range(len(t)):
        if not math.isfinite(lat_r[i]):
            continue
        r_n, r_e = radii_m(math.radians(lat_r[i]))
        h = h_r[i] if math.isfinite(h_r[i]) else 0.0
        d_ned[i, 0] = math.radians(vals[i, 0] - lat_r[i]) * (r_n + h)
        d_ned[i, 1] = math.radians(vals[i, 1] - lon_r[i]) * (r_e + h) * math.cos(
            math.radians(lat_r[i]))
        d_ned[i, 2] = -(vals[i, 2] - h_r[i])
    d_vel = vals[:, 3:6] - ref.vel_ned_mps[sel]
    d_euler = wrap_deg(euler - ref.euler_deg[sel])
    return Comparison(ref.source, t, d_ned, d_vel, d_euler, sigma)


def _rms(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x**2))) if len(x) else math.nan


def _max_abs(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(np.max(np.abs(x))) if len(x) else math.nan


def summarize(c: Comparison, mask: np.ndarray | None = None) -> dict[str, float]:
    """RMS / max of the differences and the share of epochs inside +-3 sigma, per quantity."""
    if mask is None:
        mask = np.ones(len(c), dtype=bool)
    d_ned, d_vel, d_att, sig = c.d_ned_m[mask], c.d_vel_ned_mps[mask], c.d_euler_deg[mask], \
        c.sigma[mask]
    h = np.hypot(d_ned[:, 0], d_ned[:, 1])
    vel_norm = np.linalg.norm(d_vel, axis=1)
    out: dict[str, float] = {
        "epochs": int(mask.sum()),
        "h_rms_m": _rms(h), "h_max_m": _max_abs(h),
        "v_rms_m": _rms(d_ned[:, 2]), "v_max_m": _max_abs(d_ned[:, 2]),
        "vel_rms_mps": _rms(vel_norm), "vel_h_rms_mps": _rms(np.hypot(d_vel[:, 0], d_vel[:, 1])),
        "roll_rms_deg": _rms(d_att[:, 0]), "pitch_rms_deg": _rms(d_att[:, 1]),
        "yaw_rms_deg": _rms(d_att[:, 2]),
    }
    diffs = np.column_stack([d_ned, d_vel, d_att])
    finite = np.isfinite(diffs) & np.isfinite(sig)
    inside = (np.abs(diffs) <= 3.0 * sig) & finite
    n = finite.sum(axis=0)
    names = ("north", "east", "down", "vn", "ve", "vd", "roll", "pitch", "yaw")
    for j, name in enumerate(names):
        out[f"within_3sigma_{name}"] = float(inside[:, j].sum() / n[j]) if n[j] else math.nan
    return out
