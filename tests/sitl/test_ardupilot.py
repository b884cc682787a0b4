"""ArduPilot SITL copter flies on companion's VISION_POSITION_ESTIMATE (EKF3 horizontal
position from ExternalNav), companion running INS + GNSS on ArduPilot's RAW_IMU and
GPS_RAW_INT (no camera), as issue 11's user set it up.

EK3_SRC1_POSXY=6 makes ExternalNav EKF3's only horizontal position source (GNSS still sets
the origin and gives velocity), so the autopilot's position following truth is companion's.
"""

from __future__ import annotations

import socket
import time
from dataclasses import replace

import pytest

from companion.loopback.autopilot import free_udp_port
from companion.mavlink._pymavlink import mavlink
from companion.service.config import ServiceConfig
from companion.service.service import Service
from sitl.gcs import Gcs, error_m, fly_beside, fly_leg
from sitl.stacks import binary, started

pytestmark = pytest.mark.timeout(180)
HOME = "-35.363261,149.165230,584,0"  # ArduPilot's own test site (CMAC)
PARAMS = {"VISO_TYPE": 1, "VISO_DELAY_MS": 10, "EK3_SRC1_POSXY": 6, "EK3_SRC1_VELXY": 0,
          "EK3_SRC1_POSZ": 1, "EK3_SRC1_YAW": 1}
LEG_NE_M = (30.0, 20.0)
COPTER_GUIDED = 4


def free_instance() -> int:
    """An ArduPilot instance ``-I i`` whose SERIAL0 TCP port (5760 + 10 i) is free."""
    for i in range(1, 10):
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", 5760 + 10 * i))
            except OSError:
                continue
            return i
    pytest.skip("no free ArduPilot SITL instance ports")


def test_arducopter_flies_on_companion(tmp_path):
    copter = binary("COMPANION_ARDUCOPTER", "ardupilot/arducopter")
    parms = copter.parent / "copter.parm"
    extra = tmp_path / "companion.parm"
    extra.write_text("".join(f"{k} {v}\n" for k, v in PARAMS.items()))
    defaults = f"{parms},{extra}" if parms.is_file() else str(extra)
    instance, port = free_instance(), free_udp_port()
    argv = [str(copter), "--model", "+", "--speedup", "1", "--defaults", defaults,
            "-I", str(instance), "--home", HOME, "--serial1", f"udpclient:127.0.0.1:{port}"]
    cfg = ServiceConfig()
    cfg = replace(cfg, link=replace(cfg.link, connect=f"udpin:127.0.0.1:{port}"),
                  logging=replace(cfg.logging, status_s=1e9))
    with started(argv, tmp_path):
        fly_beside(Service(cfg), lambda: _connect(f"tcp:127.0.0.1:{5760 + 10 * instance}"), fly)


def _connect(url: str) -> Gcs:
    """SITL listens on SERIAL0 only once it has started: retry the TCP connection."""
    deadline = time.monotonic() + 20.0
    while True:
        try:
            return Gcs(url)
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def fly(service: Service, gcs: Gcs) -> None:
    gcs.wait("ArduPilot's HEARTBEAT", lambda: gcs.get("HEARTBEAT") is not None, 30.0)
    for msg_id in (mavlink.MAVLINK_MSG_ID_SIMSTATE, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):
        gcs.stream(msg_id, 25.0)
    gcs.wait("the service to see ArduPilot", lambda: service.link.connected, 30.0)
    gcs.wait("the service sending", lambda: service.output.sent > 0, 60.0)
    gcs.wait("EKF3 using external nav", lambda: any(
        "is using external nav" in t for t in gcs.texts), 60.0)
    gcs.wait("EKF3 settled on the vision position", lambda: error_m(gcs) < 1.5, 30.0)
    assert gcs.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                       COPTER_GUIDED) == mavlink.MAV_RESULT_ACCEPTED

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
