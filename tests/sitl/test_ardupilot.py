"""ArduPilot SITL copter flies on companion's VISION_POSITION_ESTIMATE (EKF3 horizontal
position from ExternalNav), companion running INS + GNSS on ArduPilot's RAW_IMU and
GPS_RAW_INT (no camera), as issue 11's user set it up.

EK3_SRC1_POSXY=6 makes ExternalNav EKF3's only horizontal position source (GNSS still sets
the origin and gives velocity), so the autopilot's position following truth is companion's.
"""

from __future__ import annotations

import pytest

from companion.loopback.gcs import Gcs, error_m
from companion.loopback.sitl_copter import COPTER_GUIDED
from companion.loopback.sitl_flight import ARDUCOPTER, EKF3_SOURCE_SETS
from companion.mavlink._pymavlink import mavlink
from companion.service.config import ServiceConfig
from companion.service.service import Service
from sitl.ardupilot import SWITCHING, jam_on_the_ground, run_ardupilot, sending
from sitl.legs import fly_leg

pytestmark = pytest.mark.timeout(180)
PARAMS = {"VISO_TYPE": 1, "VISO_DELAY_MS": 10, "EK3_SRC1_POSXY": 6, "EK3_SRC1_VELXY": 0,
          "EK3_SRC1_POSZ": 1, "EK3_SRC1_YAW": 1}
LEG_NE_M = (30.0, 20.0)


def test_arducopter_flies_on_companion(tmp_path):
    run_ardupilot(tmp_path, ARDUCOPTER, PARAMS, ServiceConfig(), fly)


def test_arducopter_source_set_follows_the_gnss_verdict(tmp_path):
    """EK3_SRC1 GPS, EK3_SRC2 ExternalNav: GNSS jammed on the ground (SIM_GPS1_ENABLE=0; 4.7
    renamed SIM_GPS_DISABLE), the service's verdict switches EKF3 to companion within 5 s, and
    back once GNSS is good again."""
    run_ardupilot(tmp_path, ARDUCOPTER, EKF3_SOURCE_SETS, SWITCHING, jam_on_the_ground)


def fly(service: Service, gcs: Gcs) -> None:
    sending(service, gcs)
    gcs.wait("EKF3 using external nav", lambda: gcs.said("is using external nav") is not None,
             60.0)
    gcs.wait("EKF3 settled on the vision position", lambda: error_m(gcs) < 1.5, 30.0)
    gcs.set_mode(COPTER_GUIDED)

    def takeoff(home_amsl_m: float) -> None:  # ArduCopter in GUIDED takes it above home
        assert gcs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0,
                           10.0) == mavlink.MAV_RESULT_ACCEPTED

    flight = fly_leg(gcs, takeoff, LEG_NE_M)
    print(f"ArduCopter: EKF3 {flight}")
    assert service.link.imu_source == "RAW_IMU"
    assert flight.samples > 100
    assert flight.rms_m < 2.0 and flight.p95_m < 3.5 and flight.max_m < 8.0
    assert flight.landing_error_m < 3.0
    assert service.pipeline.reset_counter == 0
