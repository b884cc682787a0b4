"""``companion sim --autopilot ardupilot:PATH | px4:PATH``: the loopback flight with a real
autopilot SITL flying it instead of the simulated autopilot.

The service under test is the same ``Service`` as ``companion run`` (on the wall clock: the
SITL runs in real time), on the stack's companion link, with its estimator set up as an
integrator would: ArduPilot's EKF3 with source set 1 GNSS and set 2 ExternalNav (companion
switching with MAV_CMD_SET_EKF_SOURCE_SET on its GNSS verdict), PX4's EKF2 with GNSS and vision
both enabled (companion setting EKF2_GPS_CTRL 0 on its verdict). The camera renders frames at
the simulator's true pose over the shipped map's area (SITL home at its centre). The mission
and the GNSS attack are ``companion.loopback.sitl_mission``'s (flown as ``sitl_copter`` or
``sitl_plane`` says), the stacks ``companion.loopback.sitl_stacks``', the scoring
``companion.loopback.sitl_score``'s.
"""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, astuple, dataclass, replace
from functools import partial
from pathlib import Path
from typing import Any, TextIO

from companion.loopback.autopilot import free_udp_port
from companion.loopback.flight import MAP_DIR, SIM_CALIBRATION, SIM_IMAGE_DIR, ServiceLog
from companion.loopback.gcs import Gcs, ServiceThread, Track, error_m
from companion.loopback.sitl import SitlUnavailable, binary
from companion.loopback.sitl_camera import TruthCamera
from companion.loopback.sitl_copter import fly_copter, px4_takeoff
from companion.loopback.sitl_mission import (
    HOME_AMSL_M,
    Flying,
    MissionLog,
    MissionPlan,
    fly_mission,
)
from companion.loopback.sitl_plane import LANDING_PARAMS, PLANE_MISSION, fly_plane
from companion.loopback.sitl_score import score
from companion.loopback.sitl_stacks import STACKS, Stack
from companion.mavlink._pymavlink import mavlink
from companion.service.config import ServiceConfig
from companion.service.service import Service

KINDS = ("builtin", "ardupilot", "px4")
TRUTH_FILE = "sitl_truth.json"  # beside a --record session
# the integrator's EKF3 setup (docs/sitl.md): set 1 GNSS, set 2 companion
EKF3_SOURCE_SETS = {
    "VISO_TYPE": 1, "VISO_DELAY_MS": 10,
    "EK3_SRC1_POSXY": 3, "EK3_SRC1_VELXY": 3, "EK3_SRC1_POSZ": 1, "EK3_SRC1_YAW": 1,
    "EK3_SRC2_POSXY": 6, "EK3_SRC2_VELXY": 0, "EK3_SRC2_POSZ": 1, "EK3_SRC2_YAW": 1,
}


@dataclass(frozen=True)
class Vehicle:
    """A vehicle the mission is flown on: its stack, its SITL and how it flies the mission."""

    name: str
    stack: str  # a key of sitl_stacks.STACKS
    env_var: str  # the user's own build
    shared_relpath: str  # else ../shared/sitl's
    model: str  # ArduPilot SITL --model, PX4's PX4_SIM_MODEL
    parm_name: str  # ArduPilot's autotest defaults, beside the binary ("" on PX4)
    mav_type: int  # what its HEARTBEAT says it is
    params: dict[str, float]
    mission: MissionPlan
    fly: Callable[[Flying], None]


ARDUCOPTER = Vehicle("ArduCopter", "ardupilot", "COMPANION_ARDUCOPTER",
                     "ardupilot/arducopter", "+", "copter.parm", mavlink.MAV_TYPE_QUADROTOR,
                     {**EKF3_SOURCE_SETS, "WPNAV_SPEED": 1000, "WPNAV_SPEED_UP": 500,
                      "WPNAV_SPEED_DN": 400}, MissionPlan(), fly_copter)
# a camera looking down sees the ground in the turns: bank at most 35 deg (plane.parm: 65),
# circles of 120 m at 22 m/s (22 deg of bank); a 100 Hz loop sends the IMU at 50 Hz (at
# plane.parm's 50 Hz, 25 Hz: ArduPilot denies a stream as fast as its loop); a mission with a
# landing (DO_LAND_START) arms only with RTL_AUTOLAND set (2: RTL flies the landing); EKF3
# alone (plane.parm also runs EKF2, which would fuse companion's output too); the flare
# set to put the touchdown on the NAV_LAND point (sitl_plane.LANDING_PARAMS)
ARDUPLANE = Vehicle("ArduPlane", "ardupilot", "COMPANION_ARDUPLANE", "ardupilot/arduplane",
                    "plane", "plane.parm", mavlink.MAV_TYPE_FIXED_WING,
                    {**EKF3_SOURCE_SETS, "ROLL_LIMIT_DEG": 35, "WP_LOITER_RAD": 120,
                     "SCHED_LOOP_RATE": 100, "RTL_AUTOLAND": 2, "EK2_ENABLE": 0,
                     **LANDING_PARAMS},
                    PLANE_MISSION, fly_plane)


# the integrator's EKF2 setup: GNSS and vision both enabled, companion takes GNSS out
# (EKF2_GPS_CTRL 0) when it judges it bad; height from the barometer; mission speeds. SIH's
# quad has a linear drag of SIH_KDV 1 N/(m/s) on 1 kg: it cruises 10 m/s pitched ~45 deg, the
# down-looking camera then sees the horizon; 0.25 gives a real quad's ~14 deg. Commander's
# position-loss failsafe off (COM_POS_FS_EPH -1; by default it Descends once EKF2's eph
# passes 2.5 x 5 m): the mission measures navigation, and without vision it flies to the end
# on the INS, as on ArduPilot; a vehicle sets it to what its companion's accuracy supports
# EKF2_GPS_CTRL as the service sets it back: lon/lat, altitude, 3D velocity (7)
PX4_GPS_CTRL = ServiceConfig().health.px4_gps_ctrl
PX4_QUAD = Vehicle("PX4 SIH quad", "px4", "COMPANION_PX4", "px4/bin/px4", "sihsim_quadx", "",
                   mavlink.MAV_TYPE_QUADROTOR,
                   {"EKF2_GPS_CTRL": PX4_GPS_CTRL, "EKF2_EV_CTRL": 1, "EKF2_EV_DELAY": 0,
                    "EKF2_HGT_REF": 0, "COM_RC_IN_MODE": 4, "COM_POS_FS_EPH": -1,
                    "SIH_KDV": 0.25,
                    "MPC_XY_CRUISE": 10, "MPC_TKO_SPEED": 5, "MPC_Z_VEL_MAX_UP": 5,
                    "MPC_Z_V_AUTO_UP": 5, "MPC_Z_VEL_MAX_DN": 4, "MPC_Z_V_AUTO_DN": 4},
                   MissionPlan(), partial(fly_copter, takeoff=px4_takeoff))


def vehicle_for(spec: AutopilotSpec) -> Vehicle:
    """PX4's quad for ``px4:``; ArduPlane for a binary named arduplane*, else ArduCopter
    (``ardupilot:`` alone too)."""
    if spec.kind == "px4":
        return PX4_QUAD
    return ARDUPLANE if Path(spec.path).name.startswith("arduplane") else ARDUCOPTER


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
    """``companion run``'s defaults on the stack's companion link (set up as the stack wants
    it: ``sitl_stacks``), the camera and map of ``companion sim``, the EKF source switch on, the
    recorder on with ``record_dir`` (what showed why two landings failed, docs/sitl.md)."""
    cfg = ServiceConfig()
    recorder = cfg.recorder if plan.record_dir is None else replace(
        cfg.recorder, enabled=True, directory=plan.record_dir)
    return STACKS[vehicle_for(plan.autopilot).stack].configure(replace(
        cfg,
        recorder=recorder,
        link=replace(cfg.link, connect=f"udpin:127.0.0.1:{port}"),
        camera=replace(cfg.camera, source="sim" if plan.camera else "none",
                       fps=plan.camera_fps, calibration=str(SIM_CALIBRATION)),
        vision=replace(cfg.vision, map=str(MAP_DIR), ground_height_m=HOME_AMSL_M),
        logging=replace(cfg.logging, status_s=1e9),
        health=replace(cfg.health, ekf_source_switch=True),
    ))


def run_sitl_flight(plan: SitlPlan, progress: TextIO | None = None) -> dict[str, Any]:
    """Fly the mission on the real stack with the service; the summary (``companion sim``'s
    keys plus the autopilot's). Raises SitlUnavailable when the stack cannot be started and
    SitlTimeout when the flight could not be completed."""
    if plan.autopilot.kind not in STACKS:
        raise SitlUnavailable(f"--autopilot {plan.autopilot.kind}: not a real stack")
    vehicle = vehicle_for(plan.autopilot)
    sitl = binary(vehicle.env_var, vehicle.shared_relpath, plan.autopilot.path or None)
    # the render process is forked before any thread starts
    camera = (TruthCamera(str(SIM_CALIBRATION), str(SIM_IMAGE_DIR), HOME_AMSL_M,
                          plan.camera_fps, plan.seed) if plan.camera else None)
    try:
        with tempfile.TemporaryDirectory(prefix="companion-sitl-") as work:
            return _fly(plan, vehicle, sitl, Path(work), camera, progress)
    finally:
        if camera is not None:
            camera.close()


def _fly(plan: SitlPlan, vehicle: Vehicle, sitl: Path, work: Path, camera: TruthCamera | None,
         progress: TextIO | None) -> dict[str, Any]:
    stack = STACKS[vehicle.stack]
    mission = plan.mission or vehicle.mission
    port = free_udp_port()
    observed = ServiceLog()
    service = Service(service_config(plan, port), frame_source=camera, observer=observed,
                      record=True)
    wall0 = time.monotonic()
    runner = None
    with stack.launched(vehicle.model, vehicle.parm_name, vehicle.params, sitl, work, mission,
                        port, camera.on_pose if camera else None) as running:
        gcs = running.gcs
        try:
            runner = ServiceThread(service)
            _ready(service, gcs, vehicle, stack, progress)
            _say(progress, f"flying the mission ({vehicle.name})")
            log = fly_mission(gcs, service, mission, vehicle.fly, running.receiver,
                              (lambda text: _say(progress, text)) if progress else None)
        finally:
            if runner is not None:
                runner.stop()
    result = score(str(plan.autopilot), mission, log, gcs.track,
                   lambda after_s, to_vision: stack.moved_s(gcs, after_s, to_vision), service,
                   observed, time.monotonic() - wall0)
    if service.recorder is not None:
        result["recording"] = str(service.recorder.session_dir or service.recorder.status)
        if service.recorder.session_dir is not None:
            write_truth(Path(service.recorder.session_dir) / TRUTH_FILE, gcs.track, gcs.texts,
                        log)
    return result


def write_truth(path: Path, track: Track, texts: list[tuple[float, str]],
                log: MissionLog) -> None:
    """The simulator's truth beside the recording (positions, poses, the autopilot's error and
    texts, the mission's times; monotonic seconds, as the recording's): what an offline pass
    scores against."""
    path.write_text(json.dumps({"autopilot_texts": texts,
        "truth_t_s": track.truth_t_s, "truth_latlon_deg": track.truth_latlon_deg,
        "poses": [astuple(p) for p in track.poses],
        "autopilot_t_s": track.times_s, "autopilot_err_m": track.errors_m,
        "mission": asdict(log),
    }))


def _say(progress: TextIO | None, text: str) -> None:
    if progress is not None:
        progress.write(f"companion sim: {text}\n")
        progress.flush()


def _ready(service: Service, gcs: Gcs, vehicle: Vehicle, stack: Stack,
           progress: TextIO | None) -> None:
    """The vehicle expected, truth streaming, the service navigating and sending, the
    autopilot's estimator agreeing with truth."""
    gcs.wait("the autopilot's HEARTBEAT", lambda: gcs.get("HEARTBEAT") is not None, 30.0)
    if gcs.get("HEARTBEAT").type != vehicle.mav_type:
        raise SitlUnavailable(f"the SITL is MAV_TYPE {gcs.get('HEARTBEAT').type}, not "
                              f"{vehicle.name} ({vehicle.mav_type}): name an ArduPlane binary "
                              "arduplane*")
    for msg_id in (*stack.truth_streams, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):
        gcs.stream(msg_id, 25.0)
    _say(progress, "waiting for the service to navigate and the autopilot's estimator to "
         "settle")
    gcs.wait("the service to see the autopilot", lambda: service.link.connected, 30.0)
    gcs.wait("the service sending", lambda: service.output.sent > 0, 90.0)
    gcs.wait("GNSS judged good", lambda: service.health.current.gnss == "good", 60.0)
    stack.settle(gcs)
    gcs.wait("the estimator settled", lambda: error_m(gcs) < 2.0, 60.0)
