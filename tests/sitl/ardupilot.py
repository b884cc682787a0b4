"""ArduPilot SITL for the tests: a vehicle (``companion.loopback.sitl_flight``'s) started with
the test's parameters, the service on SERIAL1 and a ground station on SERIAL0."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from companion.loopback.autopilot import free_udp_port
from companion.loopback.gcs import Gcs, connect_tcp, fly_beside
from companion.loopback.sitl import ardupilot_argv, binary, free_ardupilot_instance, started
from companion.loopback.sitl_flight import Vehicle
from companion.mavlink._pymavlink import mavlink
from companion.service.config import ServiceConfig
from companion.service.service import Service
from sitl.stacks import or_skip

HOME = "-35.363261,149.165230,584,0"  # ArduPilot's own test site (CMAC)
# the service switching EKF3's source set on its GNSS verdict, back after 5 s of good GNSS
SWITCHING = replace(ServiceConfig(), health=replace(ServiceConfig().health,
                                                    ekf_source_switch=True, ekf_switch_back_s=5.0))


def run_ardupilot(tmp_path: Path, vehicle: Vehicle, params: dict[str, float],
                  cfg: ServiceConfig, fly: Callable[[Service, Gcs], None]) -> None:
    """``vehicle``'s SITL (its autotest parameters plus ``params``; skipped where the binary is
    absent), ``fly(service, gcs)``."""
    sitl = or_skip(binary, vehicle.env_var, vehicle.shared_relpath)
    instance, port = or_skip(free_ardupilot_instance), free_udp_port()
    argv = ardupilot_argv(sitl, vehicle.model, vehicle.parm_name, params, tmp_path, instance,
                          HOME, f"udpclient:127.0.0.1:{port}")
    cfg = replace(cfg, link=replace(cfg.link, connect=f"udpin:127.0.0.1:{port}"),
                  logging=replace(cfg.logging, status_s=1e9))
    with started(argv, tmp_path):
        fly_beside(Service(cfg), lambda: connect_tcp(5760 + 10 * instance), fly)


def sending(service: Service, gcs: Gcs) -> None:
    """Truth and the autopilot's estimate streaming, the service sending."""
    gcs.wait("ArduPilot's HEARTBEAT", lambda: gcs.get("HEARTBEAT") is not None, 30.0)
    for msg_id in (mavlink.MAVLINK_MSG_ID_SIMSTATE, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):
        gcs.stream(msg_id, 25.0)
    gcs.wait("the service to see ArduPilot", lambda: service.link.connected, 30.0)
    gcs.wait("the service sending", lambda: service.output.sent > 0, 60.0)


def jam_on_the_ground(service: Service, gcs: Gcs) -> None:
    """EK3_SRC1 GPS, EK3_SRC2 ExternalNav: GNSS jammed (SIM_GPS1_ENABLE=0), the service's verdict
    moves EKF3 to companion within 5 s ("is using external nav"), and back once GNSS is good."""
    sending(service, gcs)
    gcs.wait("GNSS judged good", lambda: service.health.current.gnss == "good", 30.0)
    assert service.health.source_set == 1
    assert gcs.said("is using external nav") is None
    gcs.set_param("SIM_GPS1_ENABLE", 0)
    t_jam_s = time.monotonic()
    gcs.wait("GNSS judged lost", lambda: service.health.current.gnss == "lost", 30.0)
    t_verdict_s = time.monotonic()
    gcs.wait("EKF3 on external nav", lambda: gcs.said("is using external nav") is not None,
             20.0)
    switch_s = time.monotonic() - t_verdict_s
    assert service.health.source_set == 2
    gcs.set_param("SIM_GPS1_ENABLE", 1)
    t_unjam_s = time.monotonic()
    gcs.wait("the switch back to GNSS", lambda: service.health.source_set == 1, 60.0)
    print(f"MAV_TYPE {gcs.get('HEARTBEAT').type}: GNSS judged lost {t_verdict_s - t_jam_s:.1f} s "
          f"after the jam, EKF3 on companion {switch_s:.1f} s after that verdict, back on GNSS "
          f"{time.monotonic() - t_unjam_s:.1f} s after GNSS returned")
    assert switch_s < 5.0
