"""``companion sim --autopilot ardupilot:PATH``: the loopback flight with a real autopilot
SITL flying it instead of the simulated autopilot.

The service under test is the same ``Service`` as ``companion run`` (on the wall clock: the
SITL runs in real time), on SERIAL1 of ArduPilot SITL, with its EKF3 set up as an integrator
would (source set 1 GNSS, set 2 ExternalNav, companion switching with
MAV_CMD_SET_EKF_SOURCE_SET on its GNSS verdict). The camera renders frames at the simulator's
true pose over the shipped map's area (SITL home at its centre). The mission and the GNSS
attack are ``companion.loopback.sitl_mission``'s, the scoring ``companion.loopback.sitl_score``'s.
"""

from __future__ import annotations

import contextlib
import sys
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, TextIO

from companion.loopback.autopilot import free_udp_port
from companion.loopback.flight import MAP_DIR, SIM_CALIBRATION, SIM_IMAGE_DIR, ServiceLog
from companion.loopback.gcs import Gcs, ServiceThread, error_m
from companion.loopback.sitl import SitlUnavailable, binary, free_ardupilot_instance, started
from companion.loopback.sitl_camera import TruthCamera
from companion.loopback.sitl_mission import HOME_AMSL_M, MissionPlan, fly_copter_mission
from companion.loopback.sitl_score import score
from companion.mavlink._pymavlink import mavlink
from companion.service.config import ServiceConfig
from companion.service.service import Service

KINDS = ("builtin", "ardupilot", "px4")
# the integrator's EKF3 setup (docs/sitl.md): set 1 GNSS, set 2 companion; mission speeds
ARDUCOPTER_PARAMS = {
    "VISO_TYPE": 1, "VISO_DELAY_MS": 10,
    "EK3_SRC1_POSXY": 3, "EK3_SRC1_VELXY": 3, "EK3_SRC1_POSZ": 1, "EK3_SRC1_YAW": 1,
    "EK3_SRC2_POSXY": 6, "EK3_SRC2_VELXY": 0, "EK3_SRC2_POSZ": 1, "EK3_SRC2_YAW": 1,
    "WPNAV_SPEED": 1000, "WPNAV_SPEED_UP": 500, "WPNAV_SPEED_DN": 400,
}


@dataclass(frozen=True)
class AutopilotSpec:
    """``builtin``, ``ardupilot:PATH`` or ``px4:PATH`` (PATH may be empty: the environment's
    COMPANION_ARDUCOPTER / COMPANION_PX4, else ../shared/sitl)."""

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
    mission: MissionPlan = field(default_factory=MissionPlan)


def service_config(plan: SitlPlan, port: int) -> ServiceConfig:
    """``companion run``'s defaults on the SITL's SERIAL1, the camera and map of ``companion
    sim``, the EKF source set switch on."""
    cfg = ServiceConfig()
    return replace(
        cfg,
        link=replace(cfg.link, connect=f"udpin:127.0.0.1:{port}"),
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
        raise SitlUnavailable(f"--autopilot {plan.autopilot.kind}: only ardupilot (copter) is "
                              "flown on a real stack so far")
    copter = binary("COMPANION_ARDUCOPTER", "ardupilot/arducopter", plan.autopilot.path or None)
    # the render process is forked before any thread starts
    camera = (TruthCamera(str(SIM_CALIBRATION), str(SIM_IMAGE_DIR), HOME_AMSL_M,
                          plan.camera_fps, plan.seed) if plan.camera else None)
    try:
        with tempfile.TemporaryDirectory(prefix="companion-sitl-") as work:
            return _fly_arducopter(plan, copter, Path(work), camera, progress)
    finally:
        if camera is not None:
            camera.close()


def _fly_arducopter(plan: SitlPlan, copter: Path, work: Path, camera: TruthCamera | None,
                    progress: TextIO | None) -> dict[str, Any]:
    extra = work / "companion.parm"
    extra.write_text("".join(f"{k} {v}\n" for k, v in ARDUCOPTER_PARAMS.items()))
    parms = copter.parent / "copter.parm"
    defaults = f"{parms},{extra}" if parms.is_file() else str(extra)
    instance, port = free_ardupilot_instance(), free_udp_port()
    home = f"{plan.mission.home_lat_deg},{plan.mission.home_lon_deg},{HOME_AMSL_M},0"
    argv = [str(copter), "--model", "+", "--speedup", "1", "--defaults", defaults,
            "-I", str(instance), "--home", home, "--serial1", f"udpclient:127.0.0.1:{port}"]
    observed = ServiceLog()
    service = Service(service_config(plan, port), frame_source=camera, observer=observed,
                      record=True)
    wall0 = time.monotonic()
    with started(argv, work):
        runner = ServiceThread(service)
        gcs = None
        try:
            gcs = _connect(5760 + 10 * instance, camera)
            _ready(service, gcs, progress)
            _say(progress, "flying the mission")
            log = fly_copter_mission(gcs, service, plan.mission,
                                     (lambda text: _say(progress, text)) if progress else None)
        finally:
            if gcs is not None:
                gcs.close()
            runner.stop()
    return score(str(plan.autopilot), plan.mission, log, gcs.track, gcs.texts, service,
                 observed, time.monotonic() - wall0)


def _say(progress: TextIO | None, text: str) -> None:
    if progress is not None:
        progress.write(f"companion sim: {text}\n")
        progress.flush()


def _connect(port: int, camera: TruthCamera | None) -> Gcs:
    """SITL listens on SERIAL0 only once it has started: retry the TCP connection (pymavlink
    prints its retries: to stderr, so stdout keeps only the summary)."""
    deadline = time.monotonic() + 20.0
    while True:
        try:
            with contextlib.redirect_stdout(sys.stderr):
                return Gcs(f"tcp:127.0.0.1:{port}",
                           on_pose=camera.on_pose if camera is not None else None)
        except OSError:
            if time.monotonic() > deadline:
                raise SitlUnavailable(f"ArduPilot SITL never listened on TCP {port}") from None
            time.sleep(0.5)


def _ready(service: Service, gcs: Gcs, progress: TextIO | None) -> None:
    """Truth streaming, the service navigating and sending, EKF3 agreeing with truth."""
    gcs.wait("ArduPilot's HEARTBEAT", lambda: gcs.get("HEARTBEAT") is not None, 30.0)
    for msg_id in (mavlink.MAVLINK_MSG_ID_SIMSTATE, mavlink.MAVLINK_MSG_ID_SIM_STATE,
                   mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):
        gcs.stream(msg_id, 25.0)
    _say(progress, "waiting for the service to navigate and EKF3 to settle")
    gcs.wait("the service to see ArduPilot", lambda: service.link.connected, 30.0)
    gcs.wait("the service sending", lambda: service.output.sent > 0, 90.0)
    gcs.wait("GNSS judged good", lambda: service.health.current.gnss == "good", 60.0)
    gcs.wait("EKF3 using GPS", lambda: gcs.said("is using GPS") is not None, 60.0)
    gcs.wait("EKF3 settled", lambda: error_m(gcs) < 2.0, 60.0)
