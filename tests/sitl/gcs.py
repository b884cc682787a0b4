"""A small ground station for the SITL tests: commands with acknowledgement, the autopilot's
estimate against the simulator's truth, and companion's ``Service`` run beside it.

Truth: ArduPilot's SIMSTATE (lat/lon degE7), PX4 SIH's HIL_STATE_QUATERNION (its ground-truth
topics). The autopilot's estimate: GLOBAL_POSITION_INT. Errors are horizontal, in metres.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from companion.mavlink._pymavlink import MAV_RESULT_COMMAND_UNSUPPORTED_MAV_FRAME, mavlink, mavutil
from companion.nav.earth import offset_geodetic, offset_ne_m
from companion.service.service import Service

TRUTH = {"SIMSTATE": ("lat", "lng"), "HIL_STATE_QUATERNION": ("lat", "lon")}


def horizontal_m(lat1_deg: float, lon1_deg: float, lat2_deg: float, lon2_deg: float) -> float:
    return float(np.hypot(*offset_ne_m(lat2_deg, lon2_deg, lat1_deg, lon1_deg, 0.0)))


@dataclass
class Track:
    """Autopilot estimate minus truth, one sample per GLOBAL_POSITION_INT after truth came."""

    errors_m: list[float] = field(default_factory=list)
    truth: tuple[float, float] | None = None
    estimate: tuple[float, float, float] | None = None  # lat, lon deg, relative alt m

    def rms_m(self) -> float:
        return math.sqrt(sum(e * e for e in self.errors_m) / len(self.errors_m))


class Gcs:
    """A pymavlink ground station on its own reader thread (system 255, component 190)."""

    def __init__(self, connect: str) -> None:
        self.conn = mavutil.mavlink_connection(connect, source_system=255, source_component=190)
        self.track = Track()
        self.latest: dict[str, object] = {}
        self.texts: list[str] = []
        self.acks: list[tuple[int, int]] = []
        self.recording = False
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
            self._on(msg)

    def _on(self, msg: object) -> None:
        name = msg.get_type()
        with self._lock:
            self.latest[name] = msg
            if name == "STATUSTEXT":
                self.texts.append(msg.text)
            elif name == "COMMAND_ACK":
                self.acks.append((msg.command, msg.result))
            elif name in TRUTH:
                lat_key, lon_key = TRUTH[name]
                self.track.truth = (getattr(msg, lat_key) * 1e-7, getattr(msg, lon_key) * 1e-7)
            elif name == "GLOBAL_POSITION_INT":
                est = (msg.lat * 1e-7, msg.lon * 1e-7, msg.relative_alt * 1e-3)
                self.track.estimate = est
                if self.recording and self.track.truth is not None:
                    self.track.errors_m.append(horizontal_m(*self.track.truth, *est[:2]))

    def get(self, name: str) -> object | None:
        with self._lock:
            return self.latest.get(name)

    @property
    def target(self) -> int:
        hb = self.get("HEARTBEAT")
        return hb.get_srcSystem() if hb is not None else 1

    def wait(self, what: str, predicate: Callable[[], bool], timeout_s: float) -> None:
        """Wait until ``predicate()``; fail with what was awaited and the autopilot's texts."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate():
                return
            time.sleep(0.1)
        raise AssertionError(f"timed out waiting for {what}; autopilot said {self.texts[-12:]}")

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
        """COMMAND_LONG until acknowledged; returns the MAV_RESULT (asserting one came)."""
        p = [*params, *[0.0] * (7 - len(params))]
        for _ in range(retries):
            n = len(self.acks)
            self.conn.mav.command_long_send(self.target, 1, command, 0, *p)
            result = self._ack(command, n, timeout_s)
            if result is not None:
                return result
        raise AssertionError(f"no COMMAND_ACK for {command}; autopilot said {self.texts[-12:]}")

    def command_int(self, command: int, p1: float, p2: float, p3: float, p4: float,
                    lat_deg: float, lon_deg: float, alt_amsl_m: float) -> int:
        """COMMAND_INT in MAV_FRAME_GLOBAL (AMSL), once; the MAV_RESULT."""
        n = len(self.acks)
        self.conn.mav.command_int_send(self.target, 1, mavlink.MAV_FRAME_GLOBAL, command, 0, 0,
                                       p1, p2, p3, p4, round(lat_deg * 1e7), round(lon_deg * 1e7),
                                       alt_amsl_m)
        result = self._ack(command, n, 5.0)
        assert result is not None, f"no COMMAND_ACK for {command}; said {self.texts[-12:]}"
        return result

    def set_param(self, name: str, value: float) -> None:
        """PARAM_SET as a float (ArduPilot stores every parameter as one); not awaited."""
        self.conn.mav.param_set_send(self.target, 1, name.encode(), value,
                                     mavlink.MAV_PARAM_TYPE_REAL32)

    def stream(self, msg_id: int, rate_hz: float) -> None:
        assert self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id,
                            1e6 / rate_hz) == mavlink.MAV_RESULT_ACCEPTED


def error_m(gcs: Gcs) -> float:
    """Autopilot estimate vs truth now (inf before both arrived)."""
    t, e = gcs.track.truth, gcs.track.estimate
    return math.inf if t is None or e is None else horizontal_m(*t, *e[:2])


@dataclass
class Flight:
    """What ``fly_leg`` measured."""

    rms_m: float
    p95_m: float  # the latest truth and estimate pair up to one stream period apart
    max_m: float
    samples: int
    landing_error_m: float  # truth at touchdown from the planned landing point

    def __str__(self) -> str:
        return (f"estimate vs truth {self.rms_m:.2f} m RMS, 95 % {self.p95_m:.2f} m, max "
                f"{self.max_m:.2f} m over {self.samples} samples; landed "
                f"{self.landing_error_m:.2f} m from the planned point")


def fly_leg(gcs: Gcs, takeoff: Callable[[float], None], leg_ne_m: tuple[float, float],
            alt_m: float = 10.0) -> Flight:
    """Arm, ``takeoff(home_amsl_m)`` to ``alt_m``, fly ``leg_ne_m`` from launch, land there;
    the autopilot's error against truth is recorded from arming to touchdown."""
    lat0, lon0 = gcs.track.truth
    gcs.recording = True
    deadline = time.monotonic() + 60.0
    while gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) != mavlink.MAV_RESULT_ACCEPTED:
        assert time.monotonic() < deadline, f"the autopilot refused to arm: {gcs.texts[-8:]}"
        time.sleep(1.0)
    home_amsl_m = gcs.get("GLOBAL_POSITION_INT").alt * 1e-3
    takeoff(home_amsl_m)
    gcs.wait(f"{alt_m:g} m up", lambda: gcs.track.estimate[2] > alt_m - 1.5, 40.0)
    lat, lon, _ = offset_geodetic(math.radians(lat0), math.radians(lon0), 0.0, (*leg_ne_m, 0.0))
    target = (math.degrees(lat), math.degrees(lon))
    reposition = (mavlink.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.nan)
    result = gcs.command_int(*reposition, *target, home_amsl_m + alt_m)
    if result == MAV_RESULT_COMMAND_UNSUPPORTED_MAV_FRAME:  # PX4: send it as COMMAND_LONG
        result = gcs.command(*reposition, *target, home_amsl_m + alt_m)
    assert result == mavlink.MAV_RESULT_ACCEPTED, f"DO_REPOSITION: {result} {gcs.texts[-5:]}"
    gcs.wait("the end of the leg", lambda: horizontal_m(*gcs.track.truth, *target) < 2.0, 40.0)
    assert gcs.command(mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan,
                       math.nan) == mavlink.MAV_RESULT_ACCEPTED
    gcs.wait("touchdown", lambda: gcs.track.estimate[2] < 0.5, 40.0)
    gcs.recording = False
    errors = gcs.track.errors_m
    assert errors, "no estimate against truth was recorded"
    return Flight(gcs.track.rms_m(), float(np.percentile(errors, 95)), max(errors), len(errors),
                  horizontal_m(*gcs.track.truth, *target))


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
        if self._loop is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self.service.request_stop)
        self._thread.join(15.0)
        assert self.error is None, self.error
