"""The autopilot's own attitude as a measurement: roll and pitch (and yaw when configured).

The autopilot runs its attitude estimator on the full-rate IMU (delta angles at 400 Hz and
more, coning-corrected, vibration-filtered); the companion sees decimated point samples (25-50
Hz in a DataFlash log, a few Hz over telemetry) that cannot hold tilt to a degree on their own.
Fusing the autopilot's roll and pitch keeps the companion's tilt, and so its horizontal
acceleration, where the autopilot's is. Why this is not circular while the autopilot fuses the
companion's positions, and the noise chosen, are in docs/filter.md ("Autopilot attitude").

Angles are ZYX Euler of C_nb (roll = atan2(c21, c22), pitch = -asin(c20), yaw = atan2(c10,
c00), Groves 2013 eq. 2.23). For C_true = (I + [phi x]) C_est the first-order change of C_nb is
dC = [phi x] C, so with its rows
    dc20 = phi_N c10 - phi_E c00,   dc2j = phi_N c1j - phi_E c0j (j = 1, 2),
    d(pitch) = -dc20 / cos(pitch),
    d(roll) = (c22 dc21 - c21 dc22) / (c21^2 + c22^2),
and d(yaw) is the heading row of ``optical``; roll and pitch do not depend on phi_D.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.nav.aiding import Measurement, Nominal, Rejected
from companion.nav.aiding.optical import heading_row
from companion.nav.errormodel import ATT, N_STATES
from companion.nav.params import NavParams
from companion.nav.rotations import dcm_to_euler, euler_to_dcm, wrap_pi

MIN_COS_PITCH = 0.1  # beyond ~84 deg of pitch, roll and yaw are not defined well enough


@dataclass(frozen=True, slots=True)
class AttitudeFix:
    """The autopilot's roll, pitch, yaw (rad, ZYX Euler of C_nb) at ``t_s``."""

    t_s: float
    euler_rad: tuple[float, float, float]


def attitude_rows(c_nb: np.ndarray) -> np.ndarray:
    """H (3x15) of roll, pitch, yaw with respect to the error state (module docstring)."""
    c = c_nb
    cos_pitch = math.sqrt(max(1.0 - c[2, 0] ** 2, 0.0))
    h = np.zeros((3, N_STATES))
    d = c[2, 1] ** 2 + c[2, 2] ** 2
    # dc21 = phi_N c11 - phi_E c01, dc22 = phi_N c12 - phi_E c02
    h[0, ATT.start] = (c[2, 2] * c[1, 1] - c[2, 1] * c[1, 2]) / d
    h[0, ATT.start + 1] = -(c[2, 2] * c[0, 1] - c[2, 1] * c[0, 2]) / d
    h[1, ATT.start] = -c[1, 0] / cos_pitch
    h[1, ATT.start + 1] = c[0, 0] / cos_pitch
    h[2] = heading_row(c)[0]
    return h


def measurement_variances(params: NavParams) -> tuple[float, float]:
    """Per-sample variance of (roll or pitch, yaw) in rad^2.

    The autopilot's attitude error is correlated over ``attitude_error_tau_s``; samples fused
    every ``attitude_interval_s`` get the white variance of the same low-frequency power,
    sigma^2 (1 + phi) / (1 - phi), phi = exp(-T / tau) (the AR(1) white equivalent used for
    GNSS in docs/filter.md), so that a second of samples does not count as a second of
    independent information."""
    phi = math.exp(-params.attitude_interval_s / params.attitude_error_tau_s)
    k = (1.0 + phi) / (1.0 - phi)
    return k * params.attitude_sigma_rad**2, k * params.attitude_yaw_sigma_rad**2


def attitude_model(x: Nominal, z: AttitudeFix, params: NavParams) -> Measurement:
    """Roll and pitch (and yaw with ``attitude_aiding = "roll_pitch_yaw"``) of the autopilot."""
    euler = np.asarray(z.euler_rad, dtype=float)
    if euler.shape != (3,) or not np.isfinite(euler).all():
        raise Rejected("attitude_not_finite")
    if abs(euler[0]) > math.pi + 1e-9 or abs(euler[1]) > math.pi / 2 + 1e-9:
        raise Rejected("attitude_out_of_range")
    if math.cos(euler[1]) < MIN_COS_PITCH:
        raise Rejected("attitude_singular_pitch")
    c = x.ins.c_nb()
    # the IMU-frame attitude the autopilot's vehicle-frame one implies: C_nb = C_nv C_vb,
    # C_vb the trim rotation (a level vehicle frame has the IMU at the trim angles)
    if any(params.attitude_trim_rad):
        c_meas = euler_to_dcm(*euler) @ euler_to_dcm(*params.attitude_trim_rad)
        euler = dcm_to_euler(c_meas)
    if 1.0 - c[2, 0] ** 2 < MIN_COS_PITCH**2 or math.cos(euler[1]) < MIN_COS_PITCH:
        raise Rejected("attitude_singular_pitch")
    predicted = dcm_to_euler(c)
    n = 3 if params.attitude_aiding == "roll_pitch_yaw" else 2
    innov = np.array([wrap_pi(float(euler[i]) - predicted[i]) for i in range(n)])
    var_tilt, var_yaw = measurement_variances(params)
    r = np.diag([var_tilt, var_tilt, var_yaw][:n])
    return Measurement("attitude", innov, attitude_rows(c)[:n], r)
