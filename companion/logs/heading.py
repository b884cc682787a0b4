"""The heading offset of an autopilot that flew without a compass, measured from GNSS.

Without a magnetometer (the Erle PXF logs of 2014 log MAG with every field zero) the
autopilot's yaw starts at whatever it was set to and is steered only slowly by GNSS course: it
is not a heading (60-90 deg off on those logs), and a filter started on it with a compass-grade
sigma accelerates the wrong way at the first manoeuvre and calls the healthy receiver a spoofer.
The offset is observable from motion: over a window, the GNSS velocity change equals the
specific force rotated by the true attitude and integrated (gravity has no horizontal part), so
with the autopilot's roll and pitch trusted, the horizontal change predicted with its yaw is the
measured one turned by the offset (the 2-D Wahba problem: the angle of the sum of
conj(predicted) * measured, as complex numbers, over windows with enough acceleration).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.nav.rotations import euler_to_dcm

WINDOW_S = 2.0
STEP_S = 1.0
MIN_DV_MPS = 1.0  # a window's horizontal velocity change below this is noise, not excitation
MIN_WINDOWS = 5
FIRST_S = 30.0  # measured over the first seconds of motion: the start is what it corrects
MIN_AGREEMENT = 0.5  # |sum of unit votes| / n: the windows must agree on one offset


@dataclass(frozen=True, slots=True)
class HeadingOffset:
    """True heading minus the autopilot's yaw (rad, in (-pi, pi]), from ``windows`` over
    ``t0_s``-``t1_s``."""

    offset_rad: float
    windows: int
    agreement: float
    t0_s: float
    t1_s: float


def measure_heading_offset(imu_t_s: np.ndarray, accel_body_mps2: np.ndarray,
                           att_t_s: np.ndarray, euler_rad: np.ndarray, gnss_t_s: np.ndarray,
                           gnss_vel_ned_mps: np.ndarray) -> HeadingOffset | None:
    """The offset (module docstring), or None without enough motion or agreement."""
    if len(imu_t_s) < 2 or len(att_t_s) < 2 or len(gnss_t_s) < 2:
        return None
    unwrapped = np.unwrap(np.asarray(euler_rad, dtype=float), axis=0)
    euler = np.stack([np.interp(imu_t_s, att_t_s, unwrapped[:, i]) for i in range(3)], axis=1)
    f_n = np.einsum("kij,kj->ki", np.array([euler_to_dcm(*e) for e in euler]),
                    np.asarray(accel_body_mps2, dtype=float))
    dt = np.diff(imu_t_s, prepend=imu_t_s[0])
    cum = np.cumsum(f_n[:, :2] * dt[:, None], axis=0)  # integral of the predicted accel, N E
    votes: list[complex] = []
    times: list[float] = []
    for t0 in np.arange(gnss_t_s[0], gnss_t_s[-1] - WINDOW_S, STEP_S):
        i0, i1 = np.searchsorted(gnss_t_s, [t0, t0 + WINDOW_S])
        if i1 >= len(gnss_t_s) or not np.isfinite(gnss_vel_ned_mps[[i0, i1], :2]).all():
            continue
        dv = gnss_vel_ned_mps[i1, :2] - gnss_vel_ned_mps[i0, :2]
        k0, k1 = np.searchsorted(imu_t_s, [gnss_t_s[i0], gnss_t_s[i1]])
        if np.hypot(*dv) < MIN_DV_MPS or k1 <= k0 or k1 >= len(imu_t_s):
            continue
        predicted = cum[k1] - cum[k0]
        if times and gnss_t_s[i0] - times[0] > FIRST_S:
            break
        votes.append(complex(*dv) * complex(*predicted).conjugate())
        times.append(float(gnss_t_s[i0]))
    if len(votes) < MIN_WINDOWS:
        return None
    unit = np.array(votes) / np.abs(votes)
    agreement = float(abs(unit.mean()))
    if agreement < MIN_AGREEMENT:
        return None
    # complex (N, E): the angle from predicted to measured is the heading correction
    return HeadingOffset(float(np.angle(np.sum(votes))), len(votes), agreement, times[0],
                         times[-1] + WINDOW_S)
