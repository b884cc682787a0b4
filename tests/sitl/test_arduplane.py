"""ArduPlane SITL flies on companion's VISION_POSITION_ESTIMATE: EKF3's only horizontal
position source is ExternalNav (EK3_SRC1_POSXY=6), companion running INS + GNSS on
ArduPlane's RAW_IMU and GPS_RAW_INT (no camera), with the rest of the parameters companion's
mission uses on ArduPlane (docs/sitl.md).

A short AUTO flight (takeoff, one waypoint, a circle there), well under two minutes: the plane's
position following truth through the takeoff, the climb and the turns is companion's.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.loopback.gcs import Gcs, MissionItem
from companion.loopback.sitl_flight import ARDUPLANE
from companion.loopback.sitl_plane import PLANE_AUTO
from companion.mavlink._pymavlink import mavlink
from companion.nav.earth import horizontal_distance_m, offset_geodetic
from companion.service.config import ServiceConfig
from companion.service.service import Service
from sitl.ardupilot import SWITCHING, jam_on_the_ground, run_ardupilot, sending

pytestmark = pytest.mark.timeout(180)
PARAMS = {**ARDUPLANE.params, "EK3_SRC1_POSXY": 6, "EK3_SRC1_VELXY": 0}
WAYPOINT_NE_M = (600.0, 300.0)
ALT_M = 60.0
FLIGHT_S = 45.0  # from arming: the takeoff run, the climb, the leg and the turn onto the circle


def test_arduplane_flies_on_companion(tmp_path):
    run_ardupilot(tmp_path, ARDUPLANE, PARAMS, ServiceConfig(), fly)


def test_arduplane_source_set_follows_the_gnss_verdict(tmp_path):
    """As for the copter: ArduPlane takes MAV_CMD_SET_EKF_SOURCE_SET from the service."""
    run_ardupilot(tmp_path, ARDUPLANE, ARDUPLANE.params, SWITCHING, jam_on_the_ground)


def fly(service: Service, gcs: Gcs) -> None:
    sending(service, gcs)
    gcs.wait("EKF3 using external nav", lambda: gcs.said("is using external nav") is not None,
             60.0)
    assert gcs.said("is using GPS") is None  # GNSS only sets the origin
    lat0, lon0 = gcs.track.truth
    lat, lon, _ = offset_geodetic(math.radians(lat0), math.radians(lon0), 0.0,
                                  (*WAYPOINT_NE_M, 0.0))
    target = (math.degrees(lat), math.degrees(lon))
    cmd = mavlink
    gcs.upload_mission([
        MissionItem(cmd.MAV_CMD_NAV_WAYPOINT, lat0, lon0, 0.0),
        MissionItem(cmd.MAV_CMD_NAV_TAKEOFF, lat0, lon0, ALT_M, (15.0, 0.0, 0.0, 0.0)),
        MissionItem(cmd.MAV_CMD_NAV_WAYPOINT, *target, ALT_M),
        MissionItem(cmd.MAV_CMD_NAV_LOITER_UNLIM, *target, ALT_M),
    ])
    gcs.recording = True
    gcs.arm()
    gcs.set_mode(PLANE_AUTO)
    gcs.wait("the flight", lambda: False if gcs.track.estimate[2] < ALT_M - 5.0 else
             horizontal_distance_m(*gcs.track.truth, *target) < 150.0, FLIGHT_S + 30.0)
    gcs.recording = False
    errors = np.array(gcs.track.errors_m)
    flown_m = horizontal_distance_m(lat0, lon0, *gcs.track.truth)
    rms_m = float(np.sqrt(np.mean(errors ** 2)))
    print(f"ArduPlane: EKF3 on companion's position over {flown_m:.0f} m: {rms_m:.2f} m RMS, "
          f"95 % {np.percentile(errors, 95):.2f} m, max {errors.max():.2f} m over "
          f"{len(errors)} samples; IMU {service.link.imu_source}")
    assert service.link.imu_source == "RAW_IMU"
    assert len(errors) > 200 and flown_m > 400.0
    assert rms_m < 3.0 and errors.max() < 10.0
    assert service.pipeline.reset_counter == 0
