"""``companion sim --autopilot ardupilot:PATH``: the loopback flight with a real autopilot
SITL flying it instead of the simulated autopilot.

The service under test is the same ``Service`` as ``companion run`` (on the wall clock: the
SITL runs in real time), on SERIAL1 of ArduPilot SITL (ArduCopter or ArduPlane), with its EKF3
set up as an integrator would (source set 1 GNSS, set 2 ExternalNav, companion switching with
MAV_CMD_SET_EKF_SOURCE_SET on its GNSS verdict). The camera renders frames at the simulator's
true pose over the shipped map's area (SITL home at its centre). The mission and the GNSS
attack are ``companion.loopback.sitl_mission``'s (flown as ``sitl_copter`` or ``sitl_plane``
says), the scoring ``companion.loopback.sitl_score``'s.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, TextIO

from companion.loopback.autopilot import free_udp_port
from companion.loopback.flight import MAP_DIR, SIM_CALIBRATION, SIM_IMAGE_DIR, ServiceLog
from companion.loopback.gcs import Gcs, ServiceThread, connect_tcp, error_m
from companion.loopback.sitl import (
    SitlUnavailable,
    ardupilot_argv,
    binary,
    free_ardupilot_instance,
    started,
)
from companion.loopback.sitl_camera import TruthCamera
from companion.loopback.sitl_copter import fly_copter
from companion.loopback.sitl_mission import HOME_AMSL_M, Flying, MissionPlan, fly_mission
from companion.loopback.sitl_plane import LANDING_PARAMS, PLANE_MISSION, fly_plane
from companion.loopback.sitl_score import score
from companion.mavlink._pymavlink import mavlink
from companion.service.config import ServiceConfig
from companion.service.service import Service

KINDS = ("builtin", "ardupilot", "px4")
# ArduPilot SITL's simulated receiver delivers each fix SIM_GPS1_LAG_MS (100, read back on
# 4.7-dev) after it was taken, and GPS_RAW_INT is stamped on delivery
SITL_GNSS_LAG_S = 0.1
# the integrator's EKF3 setup (docs/sitl.md): set 1 GNSS, set 2 companion
EKF3_SOURCE_SETS = {
    "VISO_TYPE": 1, "VISO_DELAY_MS": 10,
    "EK3_SRC1_POSXY": 3, "EK3_SRC1_VELXY": 3, "EK3_SRC1_POSZ": 1, "EK3_SRC1_YAW": 1,
    "EK3_SRC2_POSXY": 6, "EK3_SRC2_VELXY": 0, "EK3_SRC2_POSZ": 1, "EK3_SRC2_YAW": 1,
}


@dataclass(frozen=True)
class Vehicle:
    """An ArduPilot vehicle the mission is flown on: its SITL and how it flies the mission."""

    name: str
    env_var: str  # the user's own build
    shared_relpath: str  # else ../shared/sitl's
    model: str  # SITL --model
    parm_name: str  # ArduPilot's autotest defaults, beside the binary
    mav_type: int  # what its HEARTBEAT says it is
    params: dict[str, float]
    mission: MissionPlan
    fly: Callable[[Flying], None]


ARDUCOPTER = Vehicle("ArduCopter", "COMPANION_ARDUCOPTER", "ardupilot/arducopter", "+",
                     "copter.parm", mavlink.MAV_TYPE_QUADROTOR,
                     {**EKF3_SOURCE_SETS, "WPNAV_SPEED": 1000, "WPNAV_SPEED_UP": 500,
                      "WPNAV_SPEED_DN": 400}, MissionPlan(), fly_copter)
# a camera looking down sees the ground in the turns: bank at most 35 deg (plane.parm: 65),
# circles of 120 m at 22 m/s (22 deg of bank); a 100 Hz loop sends the IMU at 50 Hz (at
# plane.parm's 50 Hz, 25 Hz: ArduPilot denies a stream as fast as its loop); a mission with a
# landing (DO_LAND_START) arms only with RTL_AUTOLAND set (2: RTL flies the landing); EKF3
# alone (plane.parm also runs EKF2, which would fuse companion's output too); the flare
# set to put the touchdown on the NAV_LAND point (sitl_plane.LANDING_PARAMS)
ARDUPLANE = Vehicle("ArduPlane", "COMPANION_ARDUPLANE", "ardupilot/arduplane", "plane",
                    "plane.parm", mavlink.MAV_TYPE_FIXED_WING,
                    {**EKF3_SOURCE_SETS, "ROLL_LIMIT_DEG": 35, "WP_LOITER_RAD": 120,
                     "SCHED_LOOP_RATE": 100, "RTL_AUTOLAND": 2, "EK2_ENABLE": 0,
                     **LANDING_PARAMS},
                    PLANE_MISSION, fly_plane)


def vehicle_for(path: str) -> Vehicle:
    """ArduPlane for a binary named arduplane*, else ArduCopter (``ardupilot:`` alone too)."""
    return ARDUPLANE if Path(path).name.startswith("arduplane") else ARDUCOPTER


@dataclass(frozen=True)
class AutopilotSpec:
    """``builtin``, ``ardupilot:PATH`` or ``px4:PATH`` (PATH may be empty: the environment's
    COMPANION_ARDUCOPTER / COMPANION_PX4, else ../shared/sitl; a PATH naming arduplane* flies
    ArduPlane)."""

    kind: str
    path: str = ""

    @classmethod
    def parse(cls, spec: str) -> AutopilotSpec:
        kind, _, path = spec.partition(":")
        if kind not in KINDS or (kind == "builtin" and path):
            raise ValueError(f"--autopilot {spec!r}: expected builtin, ardupilot:PATH or "
                             "px4:PATH")
        return cls(kind, path)

    def __str__(self) -> str:
        return f"{self.kind}:{self.path}" if self.path else self.kind


@dataclass(frozen=True)
class SitlPlan:
    autopilot: AutopilotSpec
    camera: bool = True
    camera_fps: float = 2.0
    seed: int = 1
    mission: MissionPlan | None = None  # None: the vehicle's own
    record_dir: str | None = None  # record the service's inputs there (``--record``)


def service_config(plan: SitlPlan, port: int) -> ServiceConfig:
    """``companion run``'s defaults on the SITL's SERIAL1 with its receiver's lag, the camera
    and map of ``companion sim``, the EKF source set switch on, the recorder on with
    ``record_dir`` (what showed why two landings failed, docs/sitl.md)."""
    cfg = ServiceConfig()
    recorder = cfg.recorder if plan.record_dir is None else replace(
        cfg.recorder, enabled=True, directory=plan.record_dir)
    return replace(
        cfg,
        recorder=recorder,
        link=replace(cfg.link, connect=f"udpin:127.0.0.1:{port}", gnss_lag_s=SITL_GNSS_LAG_S),
        camera=replace(cfg.camera, source="sim" if plan.camera else "none",
                       fps=plan.camera_fps, calibration=str(SIM_CALIBRATION)),
        vision=replace(cfg.vision, map=str(MAP_DIR), ground_height_m=HOME_AMSL_M),
        logging=replace(cfg.logging, status_s=1e9),
        health=replace(cfg.health, ekf_source_switch=True),
    )


def run_sitl_flight(plan: SitlPlan, progress: TextIO | None = None) -> dict[str, Any]:
    """Fly the mission on the real stack with the service; the summary (``companion sim``'s
    keys plus the autopilot's). Raises SitlUnavailable when the stack cannot be started and
    SitlTimeout when the flight could not be completed."""
    if plan.autopilot.kind != "ardupilot":
        raise SitlUnavailable(f"--autopilot {plan.autopilot.kind}: only ardupilot (ArduCopter, "
                              "ArduPlane) is flown on a real stack so far")
    vehicle = vehicle_for(plan.autopilot.path)
    sitl = binary(vehicle.env_var, vehicle.shared_relpath, plan.autopilot.path or None)
    # the render process is forked before any thread starts
    camera = (TruthCamera(str(SIM_CALIBRATION), str(SIM_IMAGE_DIR), HOME_AMSL_M,
                          plan.camera_fps, plan.seed) if plan.camera else None)
    try:
        with tempfile.TemporaryDirectory(prefix="companion-sitl-") as work:
            return _fly_ardupilot(plan, vehicle, sitl, Path(work), camera, progress)
    finally:
        if camera is not None:
            camera.close()


def _fly_ardupilot(plan: SitlPlan, vehicle: Vehicle, sitl: Path, work: Path,
                   camera: TruthCamera | None, progress: TextIO | None) -> dict[str, Any]:
    mission = plan.mission or vehicle.mission
    instance, port = free_ardupilot_instance(), free_udp_port()
    home = f"{mission.home_lat_deg},{mission.home_lon_deg},{HOME_AMSL_M},0"
    argv = ardupilot_argv(sitl, vehicle.model, vehicle.parm_name, vehicle.params, work,
                          instance, home, f"udpclient:127.0.0.1:{port}")
    observed = ServiceLog()
    service = Service(service_config(plan, port), frame_source=camera, observer=observed,
                      record=True)
    wall0 = time.monotonic()
    with started(argv, work):
        runner = ServiceThread(service)
        gcs = None
        try:
            gcs = connect_tcp(5760 + 10 * instance, camera.on_pose if camera else None)
            _ready(service, gcs, vehicle, progress)
            _say(progress, f"flying the mission ({vehicle.name})")
            log = fly_mission(gcs, service, mission, vehicle.fly,
                              (lambda text: _say(progress, text)) if progress else None)
        finally:
            if gcs is not None:
                gcs.close()
            runner.stop()
    result = score(str(plan.autopilot), mission, log, gcs.track, gcs.texts, service,
                   observed, time.monotonic() - wall0)
    if service.recorder is not None:
        result["recording"] = str(service.recorder.session_dir or service.recorder.status)
    return result


def _say(progress: TextIO | None, text: str) -> None:
    if progress is not None:
        progress.write(f"companion sim: {text}\n")
        progress.flush()


def _ready(service: Service, gcs: Gcs, vehicle: Vehicle, progress: TextIO | None) -> None:
    """The vehicle expected, truth streaming, the service navigating and sending, EKF3
    agreeing with truth."""
    gcs.wait("ArduPilot's HEARTBEAT", lambda: gcs.get("HEARTBEAT") is not None, 30.0)
    if gcs.get("HEARTBEAT").type != vehicle.mav_type:
        raise SitlUnavailable(f"the SITL is MAV_TYPE {gcs.get('HEARTBEAT').type}, not "
                              f"{vehicle.name} ({vehicle.mav_type}): name an ArduPlane binary "
                              "arduplane*")
    for msg_id in (mavlink.MAVLINK_MSG_ID_SIMSTATE, mavlink.MAVLINK_MSG_ID_SIM_STATE,
                   mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):
        gcs.stream(msg_id, 25.0)
    _say(progress, "waiting for the service to navigate and EKF3 to settle")
    gcs.wait("the service to see ArduPilot", lambda: service.link.connected, 30.0)
    gcs.wait("the service sending", lambda: service.output.sent > 0, 90.0)
    gcs.wait("GNSS judged good", lambda: service.health.current.gnss == "good", 60.0)
    gcs.wait("EKF3 using GPS", lambda: gcs.said("is using GPS") is not None, 60.0)
    gcs.wait("EKF3 settled", lambda: error_m(gcs) < 2.0, 60.0)
