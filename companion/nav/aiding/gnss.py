"""GNSS position and velocity aiding (paper v1-v6) with the antenna lever arm.

Position of the antenna: p_ant = p + C_nb l, so H_pos = [I, 0, -[(C l) x], 0, 0]
(Groves eq. 14.110 with true-minus-estimate errors). Velocity of the antenna:
v_ant = v + C_nb (w_ib x l) (transport/Earth-rate lever terms neglected, < 1e-4 m/s), so
H_vel = [0, I, -[(C (w x l)) x], 0, C [l x]] (Groves eq. 14.111).
"""

from __future__ import annotations

import math

import numpy as np

from companion.nav.aiding import Measurement, Nominal, Rejected, valid_variance
from companion.nav.earth import geodetic_offset_ned_m
from companion.nav.errormodel import ATT, BG, N_STATES, POS, VEL
from companion.nav.params import NavParams
from companion.nav.rotations import skew
from companion.types import GnssFix


def check_fix(fix: GnssFix) -> None:
    """Reject a fix that cannot be used at all (before the filter looks up its time)."""
    if fix.fix_type < 3:
        raise Rejected("gnss_no_3d_fix")
    if not (math.isfinite(fix.lat_deg) and math.isfinite(fix.lon_deg)
            and math.isfinite(fix.height_m)):
        raise Rejected("gnss_not_finite")
    if abs(fix.lat_deg) > 90.0 or abs(fix.lon_deg) > 180.0 or abs(fix.height_m) > 1e5:
        raise Rejected("gnss_out_of_range")


def position_model(x: Nominal, fix: GnssFix, params: NavParams) -> Measurement:
    """Antenna position innovation (NED m); receiver sigmas override Table 1 when finite."""
    ins = x.ins
    c = ins.c_nb()
    lever_ned = c @ np.asarray(params.lever_arm_gnss_body_m)
    meas_ned = geodetic_offset_ned_m(
        math.radians(fix.lat_deg), math.radians(fix.lon_deg), fix.height_m,
        (ins.lat, ins.lon, ins.h),
    )
    h = np.zeros((3, N_STATES))
    h[:, POS] = np.eye(3)
    h[:, ATT] = -skew(lever_ned)
    var = list(params.gnss_pos_var_ned_m2)
    if valid_variance(fix.sigma_h_m):
        var[0] = var[1] = fix.sigma_h_m**2
    if valid_variance(fix.sigma_v_m):
        var[2] = fix.sigma_v_m**2
    return Measurement("gnss_pos", meas_ned - lever_ned, h, np.diag(var))


def velocity_model(x: Nominal, fix: GnssFix, params: NavParams) -> Measurement:
    """Antenna velocity innovation (NED m/s) of the finite components (a receiver reporting
    only ground speed and course, e.g. MAVLink GPS_RAW_INT, gives north and east); Rejected
    when the fix has no usable velocity (the filter then fuses the position alone)."""
    vel = np.asarray(fix.vel_ned_mps, dtype=float)
    if vel.shape != (3,):
        raise Rejected("gnss_vel_unusable")
    rows = np.flatnonzero(np.isfinite(vel))
    if len(rows) < 2 or np.abs(vel[rows]).max() > 1e3 or (len(rows) == 2 and 2 in rows):
        # fuse N+E or N+E+D; a lone or vertical-only pair is not a receiver output
        raise Rejected("gnss_vel_unusable")
    ins = x.ins
    c = ins.c_nb()
    lever = np.asarray(params.lever_arm_gnss_body_m)
    v_lever_ned = c @ (skew(np.asarray(ins.w_body)) @ lever)  # C (w x l); np.cross is slow
    h = np.zeros((3, N_STATES))
    h[:, VEL] = np.eye(3)
    h[:, ATT] = -skew(v_lever_ned)
    h[:, BG] = c @ skew(lever)
    var = fix.sigma_vel_mps**2 if valid_variance(fix.sigma_vel_mps) else params.gnss_vel_var_m2ps2
    innov = vel - ins.vel_ned() - v_lever_ned
    return Measurement("gnss_vel", innov[rows], h[rows], np.eye(len(rows)) * var)
