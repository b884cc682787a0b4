"""Differences between a replay's estimates and a reference, and their summary statistics.

Each reference epoch is compared with the first estimate at or after it (see ``compare``); an
epoch with no estimate within ``max_gap_s`` after it is left out. Position
differences are local north/east/down metres (radii of curvature at the reference point,
Groves 2013 eqs. 2.105-2.106 - exact to < 1 mm for differences of metres); angle differences
are wrapped to +-180 deg. Everything is estimate minus reference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.logs.model import Reference
from companion.nav.earth import offset_ne_m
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


def wrap_deg(a: np.ndarray) -> np.ndarray:
    return (a + 180.0) % 360.0 - 180.0


def compare(est: Estimates, ref: Reference, max_gap_s: float = 0.5) -> Comparison:
    """Estimate minus reference at the reference epochs covered by the estimates.

    Each epoch takes the first estimate at or after it, moved back by its own velocity: that
    estimate has used every measurement up to the epoch (a fix stamped at the epoch included),
    and nothing is interpolated across the jump an update makes. Back-extrapolating 50 ms at
    2 m/s^2 errs by 2.5 mm.
    """
    t_e = est.col("t_s")
    empty = Comparison(ref.source, np.empty(0), *(np.empty((0, 3)),) * 3, np.empty((0, 9)))
    if len(t_e) == 0 or len(ref) == 0:
        return empty
    idx = np.searchsorted(t_e, ref.t_s - 1e-9)
    has = idx < len(t_e)
    lag = np.full(len(ref), np.inf)
    lag[has] = t_e[idx[has]] - ref.t_s[has]
    sel = has & (lag <= max_gap_s)
    if not np.any(sel):
        return empty
    t, k, dt = ref.t_s[sel], idx[sel], lag[sel]
    table = est.table[k]
    vel = table[:, 4:7]
    lat_r, lon_r, h_r = ref.lat_deg[sel], ref.lon_deg[sel], ref.height_m[sel]
    d_ned = np.full((len(t), 3), np.nan)
    for i in range(len(t)):
        if not math.isfinite(lat_r[i]):
            continue
        h = h_r[i] if math.isfinite(h_r[i]) else 0.0
        back = vel[i] * dt[i] if np.all(np.isfinite(vel[i])) else np.zeros(3)
        d_ned[i, :2] = offset_ne_m(table[i, 1], table[i, 2], lat_r[i], lon_r[i], h) - back[:2]
        d_ned[i, 2] = -(table[i, 3] - h_r[i]) - back[2]
    d_vel = vel - ref.vel_ned_mps[sel]
    d_euler = wrap_deg(table[:, 7:10] - ref.euler_deg[sel])
    return Comparison(ref.source, t, d_ned, d_vel, d_euler, table[:, 10:19].copy())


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
        "vd_rms_mps": _rms(d_vel[:, 2]),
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
