"""PX4 SITL (SIH quad, no GNSS in EKF2) flies on companion's VISION_POSITION_ESTIMATE.

EKF2_GPS_CTRL=0 takes GNSS out of PX4's estimator and EKF2_EV_CTRL=3 fuses external vision
(horizontal and vertical position): any horizontal position EKF2 has comes from companion,
which runs INS + GNSS on PX4's HIGHRES_IMU and GPS_RAW_INT (config/px4.toml, no camera).
Issue 11: the service used to wait for ATTITUDE forever on this stack.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from pathlib import Path

import pytest

from companion.loopback.gcs import Gcs, error_m, fly_beside
from companion.loopback.sitl import binary, free_px4_instance, px4_tree, started
from companion.mavlink._pymavlink import mavlink
from companion.service.config import load_config
from companion.service.service import Service
from sitl.legs import fly_leg
from sitl.stacks import or_skip

pytestmark = pytest.mark.timeout(180)
REPO = Path(__file__).resolve().parents[2]
PARAMS = {"EKF2_GPS_CTRL": 0, "EKF2_EV_CTRL": 3, "EKF2_EV_DELAY": 0, "COM_RC_IN_MODE": 4}
LEG_NE_M = (25.0, 15.0)


def test_px4_sih_quad_flies_on_companion(tmp_path):
    px4, etc = or_skip(px4_tree, or_skip(binary, "COMPANION_PX4", "px4/bin/px4"), tmp_path)
    instance = or_skip(free_px4_instance)
    env = {"PX4_SIM_MODEL": "sihsim_quadx", "PX4_SIMULATOR": "sihsim",
           "PATH": f"{px4.parent}:/usr/bin:/bin",
           **{f"PX4_PARAM_{k}": str(v) for k, v in PARAMS.items()}}
    cfg = load_config(REPO / "config" / "px4.toml")
    cfg = replace(cfg, link=replace(cfg.link, connect=f"udpin:127.0.0.1:{14540 + instance}"),
                  logging=replace(cfg.logging, status_s=1e9))
    argv = [str(px4), "-d", "-i", str(instance), "-w", str(tmp_path / "w"), str(etc)]
    with started(argv, tmp_path, env) as log_path:
        fly_beside(Service(cfg), lambda: Gcs(f"udpout:127.0.0.1:{18570 + instance}"), fly)
        assert "ERROR [px4] Startup script returned" not in log_path.read_text(errors="replace")


def fly(service: Service, gcs: Gcs) -> None:
    gcs.wait("PX4's HEARTBEAT", lambda: gcs.get("HEARTBEAT") is not None, 30.0)
    for msg_id in (mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION,
                   mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                   mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS):
        gcs.stream(msg_id, 25.0)
    gcs.wait("the service to see PX4", lambda: service.link.connected, 30.0)
    t_link_s = time.monotonic()
    gcs.wait("the service navigating", lambda: service.last_state is not None, 10.0)
    start_s = time.monotonic() - t_link_s
    assert service.link.imu_source == "HIGHRES_IMU"
    # EKF2 has no GNSS: a horizontal position (absolute, with the origin companion set) that
    # matches truth is companion's
    gcs.wait("EKF2 fusing external vision", lambda: _ev_position(gcs), 30.0)
    assert service.output.sent > 0
    gcs.wait("EKF2 settled on the vision position", lambda: error_m(gcs) < 1.5, 20.0)

    def takeoff(home_amsl_m: float) -> None:  # PX4 takes the AMSL altitude
        assert gcs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                           home_amsl_m + 10.0) == mavlink.MAV_RESULT_ACCEPTED

    flight = fly_leg(gcs, takeoff, LEG_NE_M)
    print(f"PX4 SIH: navigating {start_s:.1f} s after the link came up; EKF2 {flight}")
    assert start_s < 10.0
    assert flight.samples > 100
    assert flight.rms_m < 2.0 and flight.p95_m < 3.5 and flight.max_m < 8.0
    assert flight.landing_error_m < 3.0
    assert service.pipeline.reset_counter == 0


def _ev_position(gcs: Gcs) -> bool:
    status = gcs.get("ESTIMATOR_STATUS")
    wanted = mavlink.ESTIMATOR_POS_HORIZ_REL | mavlink.ESTIMATOR_POS_HORIZ_ABS
    return status is not None and status.flags & wanted == wanted and error_m(gcs) < 10.0
