"""ArduPilot SITL for the tests: a vehicle (``companion.loopback.sitl_flight``'s) started with
the test's parameters, the service on SERIAL1 and a ground station on SERIAL0."""

from __future__ import annotations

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
