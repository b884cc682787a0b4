"""The mission as ArduPlane flies it: an AUTO mission uploaded before arming.

A fixed wing cannot climb on the spot or hover: it takes off along the runway (NAV_TAKEOFF),
climbs in circles over home (NAV_LOITER_TO_ALT), flies the legs as waypoints, circles over the
last one (NAV_LOITER_UNLIM) until the attack is over, and then lands (MAV_CMD_DO_LAND_START):
it circles down south of home, turns onto a straight final approach and lands on the planned
point (NAV_LAND, whose aim point ArduPlane moves short by the flare's length).
"""

from __future__ import annotations

import time
from collections.abc import Callable

from companion.loopback.gcs import Gcs, MissionItem, SitlTimeout
from companion.loopback.sitl_mission import Flying, MissionPlan, armed
from companion.mavlink._pymavlink import mavlink

PLANE_AUTO = 10
TAKEOFF_AGL_M = 50.0  # then the climb in circles over home
TAKEOFF_PITCH_DEG = 15.0
# a 1 km x 800 m rectangle centred on home, back to home: 3.9 km, 180 s at 22 m/s
PLANE_MISSION = MissionPlan(agl_m=400.0, legs_ne_m=((500.0, -400.0), (500.0, 400.0),
                                                    (-500.0, 400.0), (-500.0, -400.0),
                                                    (0.0, 0.0)))
# the landing: down in circles to the approach height, final approach from the south
DESCENT_NE_M = (-1100.0, 0.0)
APPROACH_NE_M = (-600.0, 0.0)
APPROACH_AGL_M = 40.0
FIRST_LEG_SEQ = 3  # home, takeoff, climb, then the legs
STOPPED_MPS = 1.0
# where ArduPlane puts the touchdown (libraries/AP_Landing/AP_Landing_Slope.cpp): the glide
# slope aims at a point LAND_FLARE_SEC x the slope's sink rate above the ground, short of the
# NAV_LAND point by the distance the flare is expected to take: that height over a mean flare
# sink rate, LAND_FLARE_AIM % of the way from the slope's to TECS_LAND_SINK (0.25 m/s). This
# SITL airframe barely slows its descent in the flare (1.12 m/s on the slope, 0.8-1.1 m/s at
# touchdown), so with plane.parm's 3 s and the default 50 % ArduPlane planned an 83 m flare,
# flew 38 m of it and touched down 45-51 m short. LAND_FLARE_AIM 0: the flare keeps the slope's
# sink rate (50 m planned; 10.5 m short in a landing alone); LAND_FLARE_SEC 1.5 (ArduPilot's
# default is 2): a 24 m flare from 1.6 m, 0.4 m short; LAND_FLARE_ALT 1 (default 3), below that
# aim height, so the flare starts by LAND_FLARE_SEC as ArduPilot's documentation prefers
# (measured with tools/plane_landing.py, docs/sitl.md)
LANDING_PARAMS = {"LAND_FLARE_AIM": 0, "LAND_FLARE_SEC": 1.5, "LAND_FLARE_ALT": 1.0}
SIM_TOUCHDOWN = "SIM Hit ground"  # ArduPilot SITL's text when the airframe meets the ground


def mission_items(plan: MissionPlan) -> list[MissionItem]:
    """The whole flight as ArduPlane's mission (item 0 home; heights above home)."""
    cmd = mavlink
    home = (plan.home_lat_deg, plan.home_lon_deg)
    legs = [MissionItem(cmd.MAV_CMD_NAV_WAYPOINT, *plan.point(ne_m), plan.agl_m)
            for ne_m in plan.legs_ne_m]
    return [
        *takeoff_items(plan),
        MissionItem(cmd.MAV_CMD_NAV_LOITER_TO_ALT, *home, plan.agl_m),
        *legs,
        MissionItem(cmd.MAV_CMD_NAV_LOITER_UNLIM, *plan.point(plan.legs_ne_m[-1]), plan.agl_m),
        *landing_items(plan),
    ]


def takeoff_items(plan: MissionPlan) -> list[MissionItem]:
    """Home (item 0) and the takeoff along the runway to ``TAKEOFF_AGL_M``."""
    home = (plan.home_lat_deg, plan.home_lon_deg)
    return [MissionItem(mavlink.MAV_CMD_NAV_WAYPOINT, *home, 0.0),
            MissionItem(mavlink.MAV_CMD_NAV_TAKEOFF, *home, TAKEOFF_AGL_M,
                        (TAKEOFF_PITCH_DEG, 0.0, 0.0, 0.0))]


def landing_items(plan: MissionPlan) -> list[MissionItem]:
    """The landing from DO_LAND_START: down in circles south of home, the final approach,
    NAV_LAND on the planned point (the last leg's end)."""
    cmd = mavlink
    landing_point = plan.point(plan.legs_ne_m[-1])
    return [
        MissionItem(cmd.MAV_CMD_DO_LAND_START, *landing_point, 0.0),
        MissionItem(cmd.MAV_CMD_NAV_LOITER_TO_ALT, *plan.point(DESCENT_NE_M), APPROACH_AGL_M),
        MissionItem(cmd.MAV_CMD_NAV_WAYPOINT, *plan.point(APPROACH_NE_M), APPROACH_AGL_M),
        MissionItem(cmd.MAV_CMD_NAV_LAND, *landing_point, 0.0),
    ]


def fly_plane(f: Flying) -> None:
    """ArduPlane in AUTO: upload, arm, take off and climb; the legs under attack; circle until
    it ends; land, roll to a stop and disarm. The landing point is truth when the simulator
    says the wheels touched; where it came to rest is logged too."""
    gcs, plan, log = f.gcs, f.plan, f.log
    items = mission_items(plan)
    gcs.upload_mission(items)
    f.arm()
    gcs.set_mode(PLANE_AUTO)
    climb_s = plan.agl_m / 2.0 + 120.0
    while _seq(f) < FIRST_LEG_SEQ:
        f.tick()
        if time.monotonic() - log.armed_s > climb_s:
            raise SitlTimeout(f"not {plan.agl_m:g} m up in {climb_s:g} s: {gcs.last_texts(5)}")
    log.first_leg_s = time.monotonic()
    loiter_seq = FIRST_LEG_SEQ + len(plan.legs_ne_m)
    while not (f.attack.done(f.tick()) and _seq(f) >= loiter_seq):
        if time.monotonic() - log.first_leg_s > 900.0:
            raise SitlTimeout(f"legs not flown in 900 s: {gcs.last_texts(5)}")
    f.attack.clear(time.monotonic())
    if gcs.command(mavlink.MAV_CMD_DO_LAND_START) != mavlink.MAV_RESULT_ACCEPTED:
        raise SitlTimeout(f"DO_LAND_START refused: {gcs.last_texts(5)}")
    log.land_s = time.monotonic()
    f.until_touchdown(plan.agl_m / 2.0 + 240.0)
    touchdown, log.stop_point = touchdown_and_rest(gcs, log.land_s, f.tick)
    log.landing_point = touchdown or log.landing_point
    if armed(gcs):
        gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0)


def touchdown_and_rest(gcs: Gcs, land_s: float, tick: Callable[[], object]
                       ) -> tuple[tuple[float, float] | None, tuple[float, float]]:
    """Truth (lat, lon deg) where the wheels first touched after ``land_s`` (None if the
    simulator has not said so) and where the plane came to rest, ticking ``tick`` while it
    rolls (60 s at most). The simulator says when the wheels touch: truth then, not when the
    autopilot's height above home (0.8 m off at the flare, seen on 4.7-dev) reads zero."""
    hit_s = gcs.said(SIM_TOUCHDOWN, after_s=land_s)
    touchdown = gcs.track.truth_at(hit_s) if hit_s is not None else None
    stop_s = time.monotonic()
    while gcs.get("VFR_HUD").groundspeed > STOPPED_MPS and time.monotonic() - stop_s < 60.0:
        tick()
    return touchdown, gcs.track.truth


def _seq(f: Flying) -> int:
    current = f.gcs.get("MISSION_CURRENT")
    return -1 if current is None else current.seq
