"""Adapter: the camera's line of sight to the ground as a lever arm, so a vision fix's error
from an attitude error reaches the filter.

The matcher orthorectifies a frame with the INS attitude, so for an attitude error ``phi`` the
fix of a camera ``agl`` metres above flat ground is off by ``-skew(C_nb @ [0, 0, agl]) phi``
(13 m per degree of tilt at 750 m). ``companion.nav.aiding.optical.vision_model`` has no such
attitude columns, only a camera lever arm's ``-skew(C_nb @ lever)``. Making the lever arm
``lever + [0, 0, agl]`` (body FRD, down) gives exactly the missing columns; the model also
subtracts the rotated lever from the measurement, so the fix handed to the filter is moved by the
horizontal part of ``C_nb @ [0, 0, agl]`` to cancel that. The attitude used is the filter's,
taken back to the frame's capture time with the latest body rate (first order), because the
filter evaluates the lever at the fix's own epoch.

This relies on the filter reading ``params.lever_arm_camera_body_m`` at each vision update; it
stays only until nav's optical model takes the height above ground itself (see docs/service.md).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from companion.nav import earth
from companion.nav.filter import NavFilter
from companion.nav.params import NavParams
from companion.nav.rotations import quat_mult, quat_to_dcm, rotvec_to_quat
from companion.types import VisionFix

REFRESH_FRACTION = 0.02  # re-set the lever arm when the height above ground changed by 2 %


def prepare_vision_fix(nav: NavFilter, base: NavParams, fix: VisionFix, ground_height_m: float,
                       gyro_radps: np.ndarray, t_now_s: float) -> VisionFix:
    """The fix to hand to ``nav.update_vision`` (and ``nav.params`` set to match)."""
    state = nav.state()
    agl_m = state.height_m - ground_height_m
    if not (fix.ok and math.isfinite(agl_m) and agl_m > 0 and np.all(np.isfinite(gyro_radps))):
        return fix
    base_lever = np.asarray(base.lever_arm_camera_body_m, dtype=float)
    current = np.asarray(nav.params.lever_arm_camera_body_m, dtype=float) - base_lever
    if abs(current[2] - agl_m) > REFRESH_FRACTION * agl_m or np.any(current[:2] != 0.0):
        nav.params = replace(nav.params, lever_arm_camera_body_m=tuple(
            float(v) for v in base_lever + np.array([0.0, 0.0, agl_m])))
    agl_used = float(nav.params.lever_arm_camera_body_m[2]) - float(base_lever[2])
    # attitude at the capture time: q(t_fix) ~ q(t_now) * exp(-w dt) (body rate, first order)
    dt_s = max(t_now_s - fix.t_s, 0.0)
    q_fix = quat_mult(np.asarray(state.q_nb), rotvec_to_quat(-np.asarray(gyro_radps) * dt_s))
    los_ned = quat_to_dcm(q_fix) @ np.array([0.0, 0.0, agl_used])
    lat = math.radians(fix.lat_deg)
    r_n, r_e = earth.radii_m(lat)
    return replace(
        fix,
        lat_deg=math.degrees(lat + los_ned[0] / (r_n + state.height_m)),
        lon_deg=fix.lon_deg + math.degrees(los_ned[1] / ((r_e + state.height_m) * math.cos(lat))),
    )
