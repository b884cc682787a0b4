"""The mission as ArduCopter flies it: GUIDED takeoff straight up, each leg a DO_REPOSITION
ended when the autopilot thinks it is there, a hover until the attack is over, NAV_LAND."""

from __future__ import annotations

import time

from companion.loopback.gcs import SitlTimeout
from companion.loopback.sitl_mission import Flying, armed
from companion.mavlink._pymavlink import mavlink
from companion.nav.earth import horizontal_distance_m

COPTER_GUIDED = 4
ARRIVED_M = 5.0  # a leg ends when the autopilot thinks it is this close to its end point


def fly_copter(f: Flying) -> None:
    """ArduCopter in GUIDED: arm, take off, the legs under attack (DO_REPOSITION), hover until
    it ends, land on the planned point."""
    gcs, plan, log = f.gcs, f.plan, f.log
    gcs.set_mode(COPTER_GUIDED)
    f.arm()
    home_amsl_m = gcs.get("GLOBAL_POSITION_INT").alt * 1e-3
    if gcs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0,
                   plan.agl_m) != mavlink.MAV_RESULT_ACCEPTED:
        raise SitlTimeout(f"takeoff refused: {gcs.last_texts(5)}")
    climb_s = plan.agl_m / 2.0 + 60.0
    gcs.wait(f"{plan.agl_m:g} m up", lambda: gcs.track.estimate[2] > plan.agl_m - 3.0, climb_s)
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
    if armed(gcs):  # ArduCopter disarms a few seconds after it lands; no need to wait
        gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0)
