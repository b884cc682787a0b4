"""The real stacks ``companion sim --autopilot`` flies: how each is started (companion on its
companion link, the mission's ground station on another), what it streams as truth, how its
simulated GNSS is jammed and spoofed, and how it says it moved its estimator's source.

ArduPilot SITL (ArduCopter, ArduPlane): ``SIM_GPS1_ENABLE`` jams, ``SIM_GPS1_GLTCH_X/Y``
(degrees of latitude and longitude; ArduPilot 4.7's names) offset what both EKF3 and companion
hear; EKF3 says "is using external nav" / "is using GPS". PX4 SIH: ``SIM_GPS_USED`` below 4 jams
(no fix; MAV_CMD_INJECT_FAILURE for GPS does nothing under SIH), the spoofing relay
(``companion.loopback.sitl_spoofer``) offsets what companion hears; PX4 echoes each
``EKF2_GPS_CTRL`` companion sets as PARAM_VALUE. Checked on the builds of ../shared/sitl
(docs/sitl.md).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Protocol

from companion.loopback.gcs import Gcs, Pose, connect_tcp
from companion.loopback.sitl import (
    ardupilot_argv,
    free_ardupilot_instance,
    free_px4_instance,
    px4_tree,
    started,
)
from companion.loopback.sitl_mission import HOME_AMSL_M, GnssReceiver, MissionPlan
from companion.loopback.sitl_spoofer import SpoofingRelay
from companion.mavlink._pymavlink import mavlink
from companion.service.config import ServiceConfig

# ArduPilot SITL's simulated receiver delivers each fix SIM_GPS1_LAG_MS (100, read back on
# 4.7-dev) after it was taken, and GPS_RAW_INT is stamped on delivery
ARDUPILOT_GNSS_LAG_S = 0.1
PX4_SIH_IMU_RATE_HZ = 250.0  # IMU_INTEG_RATE of the SIH airframes (read back from the ULog)
# EKF2's roll and pitch on SIH's in-flight IMU: 2.76 deg RMS tilt off the truth
# (tools/px4_sih_imu.py; docs/sitl.md), about 2 deg per axis
PX4_SIH_ATTITUDE_SIGMA_RAD = math.radians(2.0)
# SIH's GPS velocity is 0.083 / 0.085 m/s (1-sigma, N / E) off the true track, and its
# GPS_RAW_INT says vel_acc 0.4 m/s (docs/sitl.md)
PX4_SIH_GNSS_VEL_SIGMA_MPS = 0.09
PX4_IMU_MESSAGES = ("SCALED_IMU", "HIGHRES_IMU")
PX4_SATELLITES = 10  # SIM_GPS_USED default: below 4 the simulated receiver has no fix
OnPose = Callable[[Pose], None] | None


class Running(Protocol):
    """A stack started: the mission's ground station on it and its receiver to attack."""

    gcs: Gcs
    receiver: GnssReceiver


class Stack(Protocol):
    """What differs between the stacks in starting and watching them."""

    truth_streams: tuple[int, ...]

    def launched(self, vehicle_model: str, parm_name: str, params: dict[str, float],
                 sitl: Path, work: Path, plan: MissionPlan, service_port: int,
                 on_pose: OnPose) -> contextlib.AbstractContextManager[Running]: ...

    def configure(self, cfg: ServiceConfig) -> ServiceConfig: ...

    def settle(self, gcs: Gcs) -> None: ...

    def moved_s(self, gcs: Gcs, after_s: float, to_vision: bool) -> float | None: ...


class _Running:
    def __init__(self, gcs: Gcs, receiver: GnssReceiver) -> None:
        self.gcs, self.receiver = gcs, receiver


class ArduPilotGnss:
    """ArduPilot SITL's receiver: jammed by SIM_GPS1_ENABLE, offset by SIM_GPS1_GLTCH_X/Y."""

    def __init__(self, gcs: Gcs, plan: MissionPlan) -> None:
        self.gcs, self.plan = gcs, plan

    def jam(self, on: bool) -> None:
        self.gcs.set_param("SIM_GPS1_ENABLE", 0 if on else 1)

    def offset(self, north_m: float, east_m: float) -> None:
        lat, lon = self.plan.point((north_m, east_m))
        self.gcs.set_param("SIM_GPS1_GLTCH_X", lat - self.plan.home_lat_deg)
        self.gcs.set_param("SIM_GPS1_GLTCH_Y", lon - self.plan.home_lon_deg)


class Px4Gnss:
    """PX4 SIH's receiver jammed by SIM_GPS_USED (INT32); the offset is the relay's, on
    companion's link only."""

    def __init__(self, gcs: Gcs, relay: SpoofingRelay) -> None:
        self.gcs, self.relay = gcs, relay

    def jam(self, on: bool) -> None:
        self.gcs.set_param("SIM_GPS_USED", 0 if on else PX4_SATELLITES, int32=True)

    def offset(self, north_m: float, east_m: float) -> None:
        self.relay.offset(north_m, east_m)


class ArduPilotSitl:
    """ArduPilot SITL: companion on SERIAL1 (UDP), the ground station on SERIAL0 (TCP)."""

    truth_streams = (mavlink.MAVLINK_MSG_ID_SIMSTATE, mavlink.MAVLINK_MSG_ID_SIM_STATE)

    @contextlib.contextmanager
    def launched(self, vehicle_model: str, parm_name: str, params: dict[str, float],
                 sitl: Path, work: Path, plan: MissionPlan, service_port: int,
                 on_pose: OnPose) -> Iterator[Running]:
        instance = free_ardupilot_instance()
        home = f"{plan.home_lat_deg},{plan.home_lon_deg},{HOME_AMSL_M},0"
        argv = ardupilot_argv(sitl, vehicle_model, parm_name, params, work, instance, home,
                              f"udpclient:127.0.0.1:{service_port}")
        with started(argv, work):
            gcs = connect_tcp(5760 + 10 * instance, on_pose)
            try:
                yield _Running(gcs, ArduPilotGnss(gcs, plan))
            finally:
                gcs.close()

    def configure(self, cfg: ServiceConfig) -> ServiceConfig:
        return replace(cfg, link=replace(cfg.link, gnss_lag_s=ARDUPILOT_GNSS_LAG_S))

    def settle(self, gcs: Gcs) -> None:
        gcs.wait("EKF3 using GPS", lambda: gcs.said("is using GPS") is not None, 60.0)

    def moved_s(self, gcs: Gcs, after_s: float, to_vision: bool) -> float | None:
        """When EKF3 said it uses external nav (or GPS again)."""
        return gcs.said("is using external nav" if to_vision else "is using GPS", after_s)


class Px4Sih:
    """PX4 SITL with SIH, home set by SIH_LOC_LAT0/LON0/H0; companion on the onboard link
    (PX4 sends to UDP 14540 + i) through the spoofing relay, the ground station on the GCS
    link (18570 + i)."""

    truth_streams = (mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION,)

    @contextlib.contextmanager
    def launched(self, vehicle_model: str, parm_name: str, params: dict[str, float],
                 sitl: Path, work: Path, plan: MissionPlan, service_port: int,
                 on_pose: OnPose) -> Iterator[Running]:
        px4, etc = px4_tree(sitl, work)
        instance = free_px4_instance()
        params = {**params, "SIH_LOC_LAT0": plan.home_lat_deg,
                  "SIH_LOC_LON0": plan.home_lon_deg, "SIH_LOC_H0": HOME_AMSL_M}
        env = {"PX4_SIM_MODEL": vehicle_model, "PX4_SIMULATOR": "sihsim",
               "PATH": f"{px4.parent}:/usr/bin:/bin",
               **{f"PX4_PARAM_{k}": str(v) for k, v in params.items()}}
        argv = [str(px4), "-d", "-i", str(instance), "-w", str(work / "w"), str(etc)]
        relay = SpoofingRelay(14540 + instance, service_port)
        try:
            with started(argv, work, env):
                gcs = Gcs(f"udpout:127.0.0.1:{18570 + instance}", on_pose=on_pose)
                try:
                    yield _Running(gcs, Px4Gnss(gcs, relay))
                finally:
                    gcs.close()
        finally:
            relay.close()

    def configure(self, cfg: ServiceConfig) -> ServiceConfig:
        """The IMU at SIH's IMU_INTEG_RATE: each message is the mean of one vehicle_imu
        interval (4 ms under SIH), so at 100 Hz companion took a 4 ms mean for each 10 ms and
        the other 6 ms of motion and noise were never seen; external vision at 30 Hz (PX4 wants
        30-50 Hz), as config/px4.toml. SCALED_IMU before HIGHRES_IMU: both are vehicle_imu,
        but HIGHRES_IMU has EKF2's accelerometer and gyro bias estimates taken off (PX4's
        HIGHRES_IMU stream), and EKF2 re-estimates them from what it fuses, companion's output
        in the jam: the IMU companion integrates would carry its own errors back. EKF2's
        attitude on this IMU is fused with the error it has here (``nav.attitude_sigma_rad``),
        not the 0.3 deg of an autopilot on a real MEMS IMU: at 0.3 deg companion's tilt took
        EKF2's error on with a tenth of its variance (tilt NEES 8 in the climb). Likewise
        SIH's GNSS velocity at what it is, not the 0.4 m/s its GPS_RAW_INT claims: at that
        weight a spoofer moving the position and not the velocity passed as INS drift for
        28-35 s."""
        return replace(cfg, link=replace(cfg.link, imu_rate_hz=PX4_SIH_IMU_RATE_HZ,
                                         imu_candidates=PX4_IMU_MESSAGES),
                       output=replace(cfg.output, rate_hz=30.0),
                       nav=replace(cfg.nav, attitude_sigma_rad=PX4_SIH_ATTITUDE_SIGMA_RAD,
                                   gnss_receiver_vel_sigma=False,
                                   gnss_vel_var_m2ps2=PX4_SIH_GNSS_VEL_SIGMA_MPS**2))

    def settle(self, gcs: Gcs) -> None:
        """Nothing to wait for beyond the estimate agreeing with truth."""

    def moved_s(self, gcs: Gcs, after_s: float, to_vision: bool) -> float | None:
        """When PX4 echoed EKF2_GPS_CTRL at 0 (or back on): EKF2 reads it on its next
        parameter update."""
        return gcs.param_said("EKF2_GPS_CTRL", after_s,
                              (lambda v: v == 0) if to_vision else (lambda v: v != 0))


STACKS: dict[str, Stack] = {"ardupilot": ArduPilotSitl(), "px4": Px4Sih()}
