"""A small ground station beside a real autopilot SITL: commands with acknowledgement,
parameters, and the autopilot's estimate against the simulator's truth; and companion's
``Service`` run on its own event loop beside it, as ``companion run`` runs it.

Truth: ArduPilot's SIMSTATE (lat/lng degE7) and SIM_STATE (attitude, altitude: the camera's
pose), PX4 SIH's HIL_STATE_QUATERNION (its ground-truth topics). The autopilot's estimate:
GLOBAL_POSITION_INT. Errors are horizontal, in metres, on the monotonic clock the service uses.

Truth carries no time of its own (SIMSTATE, SIM_STATE), and this station shares its interpreter
with the service and the matcher: on a loaded machine it may read a message a good part of a
second after it came. So truth is stamped with the autopilot's boot time of the message read
just before it, mapped to the monotonic clock by the least delayed of the last
``BOOT_WINDOW`` arrivals (``ArrivalSync``, as the service's link does before TIMESYNC; a short
window follows an autopilot clock that runs slower than the wall under load).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from companion.loopback.sitl import SitlUnavailable
from companion.mavlink._pymavlink import MAV_RESULT_COMMAND_UNSUPPORTED_MAV_FRAME, mavlink, mavutil
from companion.mavlink.output import int32_as_param_float, param_float_as_int32
from companion.mavlink.timesync import ArrivalSync
from companion.nav.earth import horizontal_distance_m
from companion.service.service import Service

TRUTH = {"SIMSTATE": ("lat", "lng"), "HIL_STATE_QUATERNION": ("lat", "lon")}
BOOT_WINDOW = 250  # messages with a boot time: a few seconds of the streams asked for


MISSION_REPLIES = ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK")


class SitlTimeout(RuntimeError):
    """What was awaited from the autopilot did not come (its last texts in the message)."""


@dataclass(frozen=True)
class Pose:
    """The simulator's true pose at ``t_s`` (monotonic): what a camera on the vehicle sees."""

    t_s: float
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float


def truth_pose(msg: Any, t_s: float) -> Pose | None:
    """The pose in SIM_STATE (ArduPilot) or HIL_STATE_QUATERNION (PX4 SIH); None otherwise."""
    name = msg.get_type()
    if name == "SIM_STATE":
        lat = msg.lat_int * 1e-7 if msg.lat_int else msg.lat
        lon = msg.lon_int * 1e-7 if msg.lon_int else msg.lon
        return Pose(t_s, lat, lon, msg.alt, msg.roll, msg.pitch, msg.yaw)
    if name == "HIL_STATE_QUATERNION":
        w, x, y, z = msg.attitude_quaternion
        roll, pitch, yaw = Rotation.from_quat([x, y, z, w]).as_euler("xyz")
        # scipy's extrinsic xyz equals the intrinsic z-y-x (yaw, pitch, roll) aerospace order
        return Pose(t_s, msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3, roll, pitch, yaw)
    return None


@dataclass(frozen=True)
class MissionItem:
    """One mission item, its position relative to home's altitude (item 0, home, is ignored)."""

    command: int
    lat_deg: float = 0.0
    lon_deg: float = 0.0
    alt_m: float = 0.0
    params: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)


@dataclass
class Track:
    """Autopilot estimate minus truth, one sample per GLOBAL_POSITION_INT after truth came
    while recording; and every truth position with its arrival time."""

    errors_m: list[float] = field(default_factory=list)
    times_s: list[float] = field(default_factory=list)
    truth: tuple[float, float] | None = None
    estimate: tuple[float, float, float] | None = None  # lat, lon deg, relative alt m
    truth_t_s: list[float] = field(default_factory=list)
    truth_latlon_deg: list[tuple[float, float]] = field(default_factory=list)
    poses: list[Pose] = field(default_factory=list)  # every true pose, in time order

    def rms_m(self) -> float:
        return math.sqrt(sum(e * e for e in self.errors_m) / len(self.errors_m))

    def truth_at(self, t_s: float) -> tuple[float, float] | None:
        """Truth (lat, lon deg) linearly interpolated at monotonic ``t_s``; None outside."""
        i = int(np.searchsorted(self.truth_t_s, t_s))
        if i == 0 or i >= len(self.truth_t_s):
            return None
        t0, t1 = self.truth_t_s[i - 1], self.truth_t_s[i]
        w = (t_s - t0) / (t1 - t0) if t1 > t0 else 0.0
        (a0, o0), (a1, o1) = self.truth_latlon_deg[i - 1], self.truth_latlon_deg[i]
        return a0 + w * (a1 - a0), o0 + w * (o1 - o0)


class Gcs:
    """A pymavlink ground station on its own reader thread (system 255, component 190).

    ``on_pose`` is called on the reader thread with every true pose (the simulated camera).
    """

    def __init__(self, connect: str, on_pose: Callable[[Pose], None] | None = None) -> None:
        self.conn = mavutil.mavlink_connection(connect, source_system=255, source_component=190)
        self.track = Track()
        self.latest: dict[str, Any] = {}
        self.texts: list[tuple[float, str]] = []
        self.acks: list[tuple[int, int]] = []
        self.mission_replies: list[Any] = []  # MISSION_REQUEST(_INT) and MISSION_ACK
        self.params: list[tuple[float, str, float]] = []  # PARAM_VALUE as decoded by param_value
        self.recording = False
        self.on_pose = on_pose
        self.boot = ArrivalSync(BOOT_WINDOW)
        self._boot_s = math.nan  # the latest boot time read
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sitl-gcs", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.conn.close()

    def _run(self) -> None:
        next_hb_s = 0.0
        while not self._stop.is_set():
            if time.monotonic() >= next_hb_s:
                next_hb_s = time.monotonic() + 1.0
                self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                             0, 0, 0)
            msg = self.conn.recv_match(blocking=True, timeout=0.1)
            if msg is None or msg.get_srcComponent() != 1:
                continue
            self._on(msg, time.monotonic())

    def _on(self, msg: Any, arrival_s: float) -> None:
        name = msg.get_type()
        boot_ms = getattr(msg, "time_boot_ms", None)
        if boot_ms is not None:
            self._boot_s = boot_ms * 1e-3
            self.boot.add(self._boot_s, arrival_s)
        offset_s = self.boot.offset_s()
        t_s = arrival_s if offset_s is None else min(self._boot_s - offset_s, arrival_s)
        with self._lock:
            self.latest[name] = msg
            if name == "STATUSTEXT":
                self.texts.append((t_s, msg.text))
            elif name == "COMMAND_ACK":
                self.acks.append((msg.command, msg.result))
            elif name in MISSION_REPLIES:
                self.mission_replies.append(msg)
            elif name == "PARAM_VALUE":
                self.params.append((t_s, msg.param_id, param_value(msg)))
            elif name == "GLOBAL_POSITION_INT":
                est = (msg.lat * 1e-7, msg.lon * 1e-7, msg.relative_alt * 1e-3)
                self.track.estimate = est
                if self.recording and self.track.truth is not None:
                    self.track.errors_m.append(horizontal_distance_m(*self.track.truth, *est[:2]))
                    self.track.times_s.append(t_s)
            if name in TRUTH:
                lat_key, lon_key = TRUTH[name]
                truth = (getattr(msg, lat_key) * 1e-7, getattr(msg, lon_key) * 1e-7)
                self.track.truth = truth
                self.track.truth_t_s.append(t_s)
                self.track.truth_latlon_deg.append(truth)
        pose = truth_pose(msg, t_s)
        if pose is not None:
            self.track.poses.append(pose)
            if self.on_pose is not None:
                self.on_pose(pose)

    def get(self, name: str) -> Any | None:
        with self._lock:
            return self.latest.get(name)

    def said(self, fragment: str, after_s: float = -math.inf) -> float | None:
        """When the autopilot first said a text holding ``fragment`` after ``after_s``."""
        with self._lock:
            return next((t for t, text in self.texts if t > after_s and fragment in text), None)

    def last_texts(self, n: int = 12) -> list[str]:
        with self._lock:
            return [text for _, text in self.texts[-n:]]

    @property
    def target(self) -> int:
        hb = self.get("HEARTBEAT")
        return hb.get_srcSystem() if hb is not None else 1

    def wait(self, what: str, predicate: Callable[[], bool], timeout_s: float) -> None:
        """Wait until ``predicate()``; raise SitlTimeout naming what and the autopilot's texts."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate():
                return
            time.sleep(0.1)
        raise SitlTimeout(f"timed out waiting for {what}; autopilot said {self.last_texts()}")

    def _ack(self, command: int, after: int, timeout_s: float) -> int | None:
        """The result of the first COMMAND_ACK for ``command`` past ``after`` acks, or None."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                for cmd, result in self.acks[after:]:
                    if cmd == command:
                        return result
            time.sleep(0.05)
        return None

    def command(self, command: int, *params: float, timeout_s: float = 5.0,
                retries: int = 3) -> int:
        """COMMAND_LONG until acknowledged; returns the MAV_RESULT."""
        p = [*params, *[0.0] * (7 - len(params))]
        for _ in range(retries):
            n = len(self.acks)
            self.conn.mav.command_long_send(self.target, 1, command, 0, *p)
            result = self._ack(command, n, timeout_s)
            if result is not None:
                return result
        raise SitlTimeout(f"no COMMAND_ACK for {command}; autopilot said {self.last_texts()}")

    def command_int(self, command: int, p1: float, p2: float, p3: float, p4: float,
                    lat_deg: float, lon_deg: float, alt_amsl_m: float) -> int:
        """COMMAND_INT in MAV_FRAME_GLOBAL (AMSL), once; the MAV_RESULT."""
        n = len(self.acks)
        self.conn.mav.command_int_send(self.target, 1, mavlink.MAV_FRAME_GLOBAL, command, 0, 0,
                                       p1, p2, p3, p4, round(lat_deg * 1e7), round(lon_deg * 1e7),
                                       alt_amsl_m)
        result = self._ack(command, n, 5.0)
        if result is None:
            raise SitlTimeout(f"no COMMAND_ACK for {command}; said {self.last_texts()}")
        return result

    def set_mode(self, custom_mode: int) -> None:
        """MAV_CMD_DO_SET_MODE to the autopilot's ``custom_mode`` (its own mode numbers)."""
        result = self.command(mavlink.MAV_CMD_DO_SET_MODE,
                              mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            raise SitlTimeout(f"mode {custom_mode} refused ({result}): {self.last_texts(5)}")

    def upload_mission(self, items: list[MissionItem], timeout_s: float = 20.0) -> None:
        """The mission protocol: MISSION_COUNT, then each item the autopilot asks for, until
        it acknowledges the whole mission (item 0 is home, as ArduPilot numbers them)."""
        n = len(self.mission_replies)
        self.conn.mav.mission_count_send(self.target, 1, len(items))
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                replies, n = self.mission_replies[n:], len(self.mission_replies)
            for msg in replies:
                if msg.get_type() == "MISSION_ACK":
                    if msg.type != mavlink.MAV_MISSION_ACCEPTED:
                        raise SitlTimeout(f"mission refused ({msg.type}): {self.last_texts(5)}")
                    return
                item = items[msg.seq]
                frame = (mavlink.MAV_FRAME_GLOBAL if msg.seq == 0
                         else mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
                self.conn.mav.mission_item_int_send(
                    self.target, 1, msg.seq, frame, item.command, 0, 1, *item.params,
                    round(item.lat_deg * 1e7), round(item.lon_deg * 1e7), item.alt_m)
            time.sleep(0.02)
        raise SitlTimeout(f"mission upload not acknowledged: {self.last_texts(5)}")

    def set_param(self, name: str, value: float, int32: bool = False) -> None:
        """PARAM_SET, not awaited: as a float (ArduPilot stores every parameter as one), or
        ``int32`` in PX4's bytewise encoding (the int's bytes in the float field)."""
        kind = mavlink.MAV_PARAM_TYPE_INT32 if int32 else mavlink.MAV_PARAM_TYPE_REAL32
        if int32:
            value = int32_as_param_float(round(value))
        self.conn.mav.param_set_send(self.target, 1, name.encode(), value, kind)

    def param_said(self, name: str, after_s: float, wanted: Callable[[float], bool]
                   ) -> float | None:
        """When the autopilot first reported ``name`` with a ``wanted`` value after
        ``after_s``."""
        with self._lock:
            return next((t for t, n, v in self.params if t > after_s and n == name
                         and wanted(v)), None)

    def arm(self, timeout_s: float = 60.0) -> None:
        """Arm, retrying while the autopilot's pre-arm checks refuse."""
        deadline = time.monotonic() + timeout_s
        while self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) != mavlink.MAV_RESULT_ACCEPTED:
            if time.monotonic() > deadline:
                raise SitlTimeout(f"the autopilot refused to arm: {self.last_texts(8)}")
            time.sleep(1.0)

    def goto(self, lat_deg: float, lon_deg: float, alt_amsl_m: float) -> None:
        """MAV_CMD_DO_REPOSITION there at the default speed (ArduPilot takes it as COMMAND_INT,
        PX4 answers that with result 9 and takes it as COMMAND_LONG)."""
        reposition = (mavlink.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.nan)
        result = self.command_int(*reposition, lat_deg, lon_deg, alt_amsl_m)
        if result == MAV_RESULT_COMMAND_UNSUPPORTED_MAV_FRAME:
            result = self.command(*reposition, lat_deg, lon_deg, alt_amsl_m)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            raise SitlTimeout(f"DO_REPOSITION refused ({result}): {self.last_texts(5)}")

    def land(self) -> None:
        """MAV_CMD_NAV_LAND where the vehicle is."""
        nan = math.nan
        result = self.command(mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, nan, nan, nan, nan)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            raise SitlTimeout(f"NAV_LAND refused ({result}): {self.last_texts(5)}")

    def stream(self, msg_id: int, rate_hz: float) -> None:
        result = self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / rate_hz)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            raise SitlTimeout(f"message {msg_id} at {rate_hz:g} Hz refused ({result})")


def connect_tcp(port: int, on_pose: Callable[[Pose], None] | None = None,
                timeout_s: float = 20.0) -> Gcs:
    """A ground station on ArduPilot SITL's SERIAL0, which listens only once the SITL has
    started: the connection is retried (pymavlink prints its retries: to stderr, so stdout
    keeps only a summary)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with contextlib.redirect_stdout(sys.stderr):
                return Gcs(f"tcp:127.0.0.1:{port}", on_pose=on_pose)
        except OSError:
            if time.monotonic() > deadline:
                raise SitlUnavailable(f"ArduPilot SITL never listened on TCP {port}") from None
            time.sleep(0.5)


def param_value(msg: Any) -> float:
    """PARAM_VALUE's value: an INT32 (PX4 sends it bytewise) decoded, else the float."""
    if msg.param_type == mavlink.MAV_PARAM_TYPE_INT32:
        return float(param_float_as_int32(msg.param_value))
    return float(msg.param_value)


def error_m(gcs: Gcs) -> float:
    """Autopilot estimate vs truth now (inf before both arrived)."""
    t, e = gcs.track.truth, gcs.track.estimate
    return math.inf if t is None or e is None else horizontal_distance_m(*t, *e[:2])


def fly_beside(service: Service, gcs: Callable[[], Gcs],
               fly: Callable[[Service, Gcs], None]) -> None:
    """``fly(service, gcs)`` with the service running on its own loop; both stopped after."""
    runner = ServiceThread(service)
    station = None
    try:
        station = gcs()
        fly(service, station)
    finally:
        if station is not None:
            station.close()
        runner.stop()


class ServiceThread:
    """``Service`` on its own event loop in a thread, as ``companion run`` runs it."""

    def __init__(self, service: Service) -> None:
        self.service = service
        self.error: BaseException | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._main, name="service", daemon=True)
        self._thread.start()
        self._ready.wait(10.0)

    def _main(self) -> None:
        async def run() -> None:
            self._loop = asyncio.get_running_loop()
            self._ready.set()
            await self.service.run()

        try:
            asyncio.run(run())
        except BaseException as exc:  # reported by stop()
            self.error = exc

    def stop(self) -> None:
        """Stop the service; re-raise what ended its loop, if anything did."""
        if self._loop is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self.service.request_stop)
        self._thread.join(15.0)
        if self.error is not None:
            raise self.error
