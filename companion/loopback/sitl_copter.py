"""The mission as a multicopter flies it (ArduCopter, PX4's quad): takeoff straight up, each
leg a DO_REPOSITION ended when the autopilot thinks it is there, a hover until the attack is
over, NAV_LAND. Only the takeoff differs between the stacks."""

from __future__ import annotations

import math
import time
from collections.abc import Callable

from companion.loopback.gcs import SitlTimeout
from companion.loopback.sitl_mission import Flying, armed
from companion.mavlink._pymavlink import mavlink
from companion.nav.earth import horizontal_distance_m

COPTER_GUIDED = 4
ARRIVED_M = 5.0  # a leg ends when the autopilot thinks it is this close to its end point
Takeoff = Callable[[Flying], float]  # armed and climbing to the plan's height; home (m AMSL)


def guided_takeoff(f: Flying) -> float:
    """ArduCopter: GUIDED, armed, NAV_TAKEOFF to ``agl_m`` above home."""
    f.gcs.set_mode(COPTER_GUIDED)
    f.arm()
    home_amsl_m = f.gcs.get("GLOBAL_POSITION_INT").alt * 1e-3
    _take_off(f, 0.0, 0.0, 0.0, 0.0, 0.0, f.plan.agl_m)
    return home_amsl_m


def px4_takeoff(f: Flying) -> float:
    """PX4: armed, NAV_TAKEOFF here (yaw, latitude, longitude NaN) to an altitude AMSL."""
    f.arm()
    home_amsl_m = f.gcs.get("GLOBAL_POSITION_INT").alt * 1e-3
    _take_off(f, 0.0, 0.0, math.nan, math.nan, math.nan, home_amsl_m + f.plan.agl_m)
    return home_amsl_m


def _take_off(f: Flying, *params: float) -> None:
    """MAV_CMD_NAV_TAKEOFF with params 2-7 (param 1, the pitch, 0)."""
    if f.gcs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, *params) != mavlink.MAV_RESULT_ACCEPTED:
        raise SitlTimeout(f"takeoff refused: {f.gcs.last_texts(5)}")


def fly_copter(f: Flying, takeoff: Takeoff = guided_takeoff) -> None:
    """Arm, take off, the legs under attack (DO_REPOSITION), hover until it ends, land on the
    planned point; the climb is ticked too (the service may switch sources in it)."""
    gcs, plan, log = f.gcs, f.plan, f.log
    home_amsl_m = takeoff(f)
    climb_s = plan.agl_m / 2.0 + 60.0
    while gcs.track.estimate[2] <= plan.agl_m - 3.0:
        f.tick()
        if time.monotonic() - log.armed_s > climb_s:
            raise SitlTimeout(f"not {plan.agl_m:g} m up in {climb_s:g} s: {gcs.last_texts(5)}")
    log.first_leg_s = time.monotonic()
    for ne_m in plan.legs_ne_m:
        target = plan.point(ne_m)
        gcs.goto(*target, home_amsl_m + plan.agl_m)
        leg_s = time.monotonic()
        while horizontal_distance_m(*gcs.track.estimate[:2], *target) > ARRIVED_M:
            f.tick()
            if time.monotonic() - leg_s > 300.0:
                raise SitlTimeout(f"leg to {ne_m} not flown in 300 s: {gcs.last_texts(5)}")
    while not f.attack.done(f.tick()):
        pass
    f.attack.clear(time.monotonic())
    gcs.land()
    log.land_s = time.monotonic()
    f.until_touchdown(plan.agl_m / 1.0 + 60.0)
    if armed(gcs):  # both stacks disarm a few seconds after they land; no need to wait
        gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0)
