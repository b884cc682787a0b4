"""Optical (map-matching) aiding: the matched ground point (or camera position) and heading
(paper v7).

A matcher orthorectifies the frame with its prior attitude and height, so the camera position it
reports moves by ``height x tilt error`` (13 m per degree at 750 m) with the prior. What it
measured is the ground point G on the optical axis: G = camera + line of sight. Where the fix
carries that line of sight (``VisionFix.los_ned_m``, ``los_body``, ``ground_height_m``), G itself
is fused, predicted from the state by intersecting the optical axis with flat ground (the paper's
sensitivity of a fix to position, height and attitude errors, section "Map-matching error
sensitivity"): position, height and attitude columns in H. Otherwise the camera position is fused
with the lever-arm columns only.

The fused heading is the body yaw (the matcher reports the body's).
Heading perturbation for C_true = (I + [phi x]) C_est, yaw = atan2(c10, c00):
d(yaw) = phi_z - c20 (c00 phi_x + c10 phi_y) / (c00^2 + c10^2) (differentiating Groves
eq. 2.23); it reduces to phi_z in level flight.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.nav.aiding import Measurement, Nominal, Rejected, valid_variance
from companion.nav.earth import geodetic_offset_ned_m
from companion.nav.errormodel import ATT, N_STATES, POS
from companion.nav.params import NavParams
from companion.nav.rotations import skew, wrap_pi
from companion.nav.strapdown import Strapdown
from companion.types import VisionFix

MIN_AXIS_DOWN = 0.3  # optical axis within ~72 deg of the vertical: flat-ground geometry holds


@dataclass(frozen=True, slots=True)
class HeadingSample:
    """An absolute body yaw (rad) and its variance at ``t_s`` (the paper's v7)."""

    t_s: float
    heading_rad: float
    var_rad2: float


def heading_row(c_nb: np.ndarray) -> np.ndarray:
    """H row (1x15) of the yaw angle with respect to the error state."""
    c00, c10, c20 = c_nb[0, 0], c_nb[1, 0], c_nb[2, 0]
    d = c00 * c00 + c10 * c10
    h = np.zeros((1, N_STATES))
    h[0, ATT] = [-c20 * c00 / d, -c20 * c10 / d, 1.0]
    return h


def _heading(c_nb: np.ndarray, heading_rad: float) -> tuple[float, np.ndarray]:
    """Innovation and H row of a body yaw (Rejected at a near-vertical body x axis)."""
    if c_nb[0, 0] ** 2 + c_nb[1, 0] ** 2 < 1e-6:
        raise Rejected("heading_singular_pitch")
    return wrap_pi(heading_rad - math.atan2(c_nb[1, 0], c_nb[0, 0])), heading_row(c_nb)


def heading_model(x: Nominal, z: HeadingSample, params: NavParams) -> Measurement:
    if not math.isfinite(z.heading_rad):
        raise Rejected("heading_not_finite")
    if not valid_variance(z.var_rad2):
        raise Rejected("heading_bad_variance")
    innov, row = _heading(x.ins.c_nb(), z.heading_rad)
    return Measurement("heading", np.array([innov]), row, np.array([[z.var_rad2]]))


def check_fix(fix: VisionFix) -> None:
    """Reject a frame the matcher found no fix in (before the filter looks up its time)."""
    if not fix.ok:
        raise Rejected("vision_no_fix")


def fix_covariance(fix: VisionFix, params: NavParams, n: int = 3) -> np.ndarray:
    """The fix's own covariance (north, east[, heading]), or the configured one where it
    carries none that is finite."""
    r = np.asarray(fix.cov_neh, dtype=float)[:n, :n]
    if np.isfinite(r).all():
        return r
    return np.diag([params.optical_pos_var_m2] * 2 + [params.optical_heading_var_rad2])[:n, :n]


def vision_model(x: Nominal, fix: VisionFix, params: NavParams) -> Measurement:
    """Camera north/east (and heading when finite) with the fix's 3x3 covariance."""
    check_fix(fix)
    if not (math.isfinite(fix.lat_deg) and math.isfinite(fix.lon_deg)):
        raise Rejected("vision_not_finite")
    if abs(fix.lat_deg) > 90.0 or abs(fix.lon_deg) > 180.0:
        raise Rejected("vision_out_of_range")
    cov = np.asarray(fix.cov_neh, dtype=float)
    if cov.shape != (3, 3):
        raise Rejected("vision_bad_covariance")
    ins = x.ins
    c = ins.c_nb()
    lever_ned = c @ np.asarray(params.lever_arm_camera_body_m)
    meas_ned = geodetic_offset_ned_m(
        math.radians(fix.lat_deg), math.radians(fix.lon_deg), ins.h, (ins.lat, ins.lon, ins.h)
    )
    use_heading = math.isfinite(fix.heading_rad)
    n = 3 if use_heading else 2
    r = fix_covariance(fix, params, n)
    r = 0.5 * (r + r.T)
    if np.linalg.eigvalsh(r).min() <= 0.0:
        raise Rejected("vision_bad_covariance")
    h = np.zeros((n, N_STATES))
    h[0:2, POS] = np.eye(3)[0:2]
    h[0:2, ATT] = -skew(lever_ned)[0:2]
    innov = np.empty(n)
    innov[0:2] = (meas_ned - lever_ned)[0:2]
    los = np.asarray(fix.los_ned_m, dtype=float)
    if np.all(np.isfinite(los)) and math.isfinite(fix.ground_height_m):
        g_pred, h_ground = _ground_point(ins, c, fix, lever_ned)
        innov[0:2] = meas_ned[0:2] + los[0:2] - g_pred
        h[0:2] = h_ground
    if use_heading:
        innov[2], h[2:3] = _heading(c, fix.heading_rad)
    return Measurement("vision", innov, h, r)


def _ground_point(ins: Strapdown, c_nb: np.ndarray, fix: VisionFix, lever_ned: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Predicted ground point on the optical axis (north, east from the INS, m) and its 2x15 H.

    G = lever + agl d_h / d_D, with d = C_nb los_body and agl = h - lever_D - h_ground. For the
    error state (true minus estimate): d(agl) = -dp_D - d(lever_D), d(C v) = -[C v x] phi.
    """
    axis_body = np.asarray(fix.los_body, dtype=float)
    if not (np.all(np.isfinite(axis_body)) and abs(np.linalg.norm(axis_body) - 1.0) < 1e-6):
        raise Rejected("vision_bad_line_of_sight")
    d = c_nb @ axis_body
    if d[2] < MIN_AXIS_DOWN:
        raise Rejected("vision_axis_near_horizontal")
    agl = ins.h - lever_ned[2] - fix.ground_height_m
    if agl <= 0.0:
        raise Rejected("vision_camera_below_ground")
    slope = d[0:2] / d[2]
    h = np.zeros((2, N_STATES))
    h[:, POS] = np.eye(3)[0:2]
    h[:, POS.start + 2] = -slope
    d_lever = -skew(lever_ned)
    d_axis = -skew(d)
    h[:, ATT] = (d_lever[0:2] - np.outer(slope, d_lever[2])
                 + agl * (d_axis[0:2] - np.outer(slope, d_axis[2])) / d[2])
    return lever_ned[0:2] + agl * slope, h
