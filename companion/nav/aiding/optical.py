"""Optical (map-matching) aiding: camera horizontal position and heading (paper v7).

The camera is assumed aligned with the body axes, so the fused heading is the body yaw.
Heading perturbation for C_true = (I + [phi x]) C_est, yaw = atan2(c10, c00):
d(yaw) = phi_z - c20 (c00 phi_x + c10 phi_y) / (c00^2 + c10^2) (differentiating Groves
eq. 2.23); it reduces to phi_z in level flight.
"""

from __future__ import annotations

import math

import numpy as np

from companion.nav.aiding import Measurement, geodetic_offset_ned_m, valid_variance
from companion.nav.errormodel import ATT, N_STATES, POS
from companion.nav.params import NavParams
from companion.nav.rotations import skew, wrap_pi
from companion.nav.strapdown import Strapdown
from companion.types import VisionFix


def heading_row(c_nb: np.ndarray) -> np.ndarray:
    """H row (1x15) of the yaw angle with respect to the error state."""
    c00, c10, c20 = c_nb[0, 0], c_nb[1, 0], c_nb[2, 0]
    d = c00 * c00 + c10 * c10
    h = np.zeros((1, N_STATES))
    h[0, ATT] = [-c20 * c00 / d, -c20 * c10 / d, 1.0]
    return h


def heading_model(ins: Strapdown, heading_rad: float, var_rad2: float) -> Measurement | str:
    if not math.isfinite(heading_rad):
        return "heading_not_finite"
    if not valid_variance(var_rad2):
        return "heading_bad_variance"
    c = ins.c_nb()
    if c[0, 0] ** 2 + c[1, 0] ** 2 < 1e-6:
        return "heading_singular_pitch"
    innov = wrap_pi(heading_rad - math.atan2(c[1, 0], c[0, 0]))
    return Measurement("heading", np.array([innov]), heading_row(c), np.array([[var_rad2]]))


def vision_model(ins: Strapdown, fix: VisionFix, params: NavParams) -> Measurement | str:
    """Camera north/east (and heading when finite) with the fix's 3x3 covariance."""
    if not fix.ok:
        return "vision_no_fix"
    if not (math.isfinite(fix.lat_deg) and math.isfinite(fix.lon_deg)):
        return "vision_not_finite"
    if abs(fix.lat_deg) > 90.0 or abs(fix.lon_deg) > 180.0:
        return "vision_out_of_range"
    cov = np.asarray(fix.cov_neh, dtype=float)
    if cov.shape != (3, 3):
        return "vision_bad_covariance"
    c = ins.c_nb()
    lever_ned = c @ np.asarray(params.lever_arm_camera_body_m)
    meas_ned = geodetic_offset_ned_m(
        math.radians(fix.lat_deg), math.radians(fix.lon_deg), ins.h, (ins.lat, ins.lon, ins.h)
    )
    use_heading = math.isfinite(fix.heading_rad)
    n = 3 if use_heading else 2
    r = cov[:n, :n]
    if not np.isfinite(r).all():
        r = np.diag([params.optical_pos_var_m2] * 2 + [params.optical_heading_var_rad2])[:n, :n]
    r = 0.5 * (r + r.T)
    if np.linalg.eigvalsh(r).min() <= 0.0:
        return "vision_bad_covariance"
    h = np.zeros((n, N_STATES))
    h[0:2, POS] = np.eye(3)[0:2]
    h[0:2, ATT] = -skew(lever_ned)[0:2]
    innov = np.empty(n)
    innov[0:2] = (meas_ned - lever_ned)[0:2]
    if use_heading:
        if c[0, 0] ** 2 + c[1, 0] ** 2 < 1e-6:
            return "heading_singular_pitch"
        innov[2] = wrap_pi(fix.heading_rad - math.atan2(c[1, 0], c[0, 0]))
        h[2:3] = heading_row(c)
    return Measurement("vision", innov, h, r)
