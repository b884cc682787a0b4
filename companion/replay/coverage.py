"""Whether a replay's estimates cover the log: a filter that stops (a huge IMU gap, no GNSS
after it to start again) must not pass for a complete replay.

Each IMU sample after the filter started should have an estimate at most ``tolerance_s`` before
it; the stretches where none is are the holes, reported with the IMU gaps that explain them.
"""

from __future__ import annotations

import numpy as np

MIN_TOLERANCE_S = 1.0  # an estimate may be this late (or 3 output periods, whichever is longer)
MIN_GAP_S = 1.0  # IMU gaps this long are named in the report


def imu_gaps(imu_t_s: np.ndarray, min_gap_s: float = MIN_GAP_S) -> list[tuple[float, float]]:
    """(start t_s, length s) of each pause of at least ``min_gap_s`` between IMU samples."""
    dt = np.diff(imu_t_s)
    return [(float(imu_t_s[i]), float(dt[i])) for i in np.flatnonzero(dt >= min_gap_s)]


def holes(imu_t_s: np.ndarray, est_t_s: np.ndarray, tolerance_s: float
          ) -> list[tuple[float, float]]:
    """(first, last) IMU time of each run of samples after the first estimate with no estimate
    within ``tolerance_s`` before them, counting from the end of an IMU gap (the filter needs a
    moment to start again after one)."""
    if len(est_t_s) == 0:
        return []
    imu = imu_t_s[imu_t_s >= est_t_s[0]]
    prev = est_t_s[np.searchsorted(est_t_s, imu, side="right") - 1]
    resumed = np.where(np.diff(imu, prepend=imu[0]) > tolerance_s, imu, -np.inf)
    bare = imu - np.maximum(prev, np.maximum.accumulate(resumed)) > tolerance_s
    out: list[tuple[float, float]] = []
    edges = np.flatnonzero(np.diff(np.concatenate([[0], bare.astype(np.int8), [0]])))
    for first, stop in zip(edges[::2], edges[1::2], strict=True):
        out.append((float(imu[first]), float(imu[stop - 1])))
    return out


def coverage_problem(imu_t_s: np.ndarray, est_t_s: np.ndarray, every_s: float,
                     status: str) -> str | None:
    """Why the estimates do not cover the log after the filter started (where, and the IMU
    gaps near it), or None when they do."""
    found = holes(imu_t_s, est_t_s, max(3.0 * every_s, MIN_TOLERANCE_S))
    if not found:
        return None
    first, last = found[0]
    missing_s = sum(b - a for a, b in found)
    text = (f"no estimates from t={first:.3f} to t={last:.3f} s"
            + (f" (and {len(found) - 1} more stretch(es), {missing_s:.1f} s in all)"
               if len(found) > 1 else ""))
    gaps = imu_gaps(imu_t_s)
    if gaps:
        t_s, gap_s = max(gaps, key=lambda g: g[1])
        text += f"; longest IMU gap {gap_s:.3g} s at t={t_s:.3f} s ({len(gaps)} of >= " \
                f"{MIN_GAP_S:g} s)"
    if last >= imu_t_s[-1]:
        text += f"; the filter did not start again before the log ended (status: {status})"
    return text
