"""A simulated autopilot: a MAVLink peer on UDP speaking like ArduPilot or PX4.

It is what ``companion sim`` and the MAVLink tests talk to instead of SITL. A *source* supplies
the vehicle's sensors (the sim trajectory with sensor errors, or ``StationarySource``); a
*clock* lets it run ``speedup`` times faster than real time, the messages paced accordingly.
Received VISION_POSITION_ESTIMATEs are decoded back to lat/lon through the EKF origin with
ArduPilot's convention and recorded with their receive time for scoring against truth.

Dialects (see /work/shared/notes/autopilot-interfaces.md):

* ``ardupilot``: RAW_IMU in mG / mrad/s (also SCALED_IMU, HIGHRES_IMU) on request;
* ``px4``: refuses RAW_IMU (COMMAND_ACK FAILED), offers HIGHRES_IMU (SI) and SCALED_IMU,
  sends TIMESYNC requests at 10 Hz, GPS_RAW_INT with ``time_usec`` 0 (PX4 sends the
  receiver's UTC time there, which its SIH simulator leaves 0) and refuses the COMMAND_INT
  MAV_CMD_DO_SET_GLOBAL_ORIGIN (result COMMAND_UNSUPPORTED_MAV_FRAME) but takes the
  SET_GPS_GLOBAL_ORIGIN message: both checked on PX4 SITL SIH. It has no EKF source sets
  (MAV_CMD_SET_EKF_SOURCE_SET → UNSUPPORTED) and takes PARAM_SET, INT32 parameters in its
  bytewise encoding, echoed as PARAM_VALUE (how companion switches EKF2_GPS_CTRL).
"""

from __future__ import annotations

import math
import socket
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from companion.mavlink import apgeo
from companion.mavlink._pymavlink import (
    MAV_RESULT_COMMAND_UNSUPPORTED_MAV_FRAME,
    mavlink,
    mavutil,
)
from companion.mavlink.connection import setup_signing
from companion.mavlink.decode import ISA_EXPONENT, ISA_P0_HPA, ISA_T0_OVER_L_M, GlobalOrigin
from companion.mavlink.output import ardupilot_errors, param_float_as_int32
from companion.nav import earth
from companion.nav.earth import G0_MPS2, offset_geodetic
from companion.types import GnssFix

DIALECTS = ("ardupilot", "px4")
DEFAULT_INTERVAL_S = {  # used when SET_MESSAGE_INTERVAL asks for the default (0)
    mavlink.MAVLINK_MSG_ID_RAW_IMU: 0.02,
    mavlink.MAVLINK_MSG_ID_SCALED_IMU: 0.02,
    mavlink.MAVLINK_MSG_ID_HIGHRES_IMU: 0.02,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 0.2,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 0.1,
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    mavlink.MAVLINK_MSG_ID_SCALED_PRESSURE: 0.2,
}
IMU_IDS = (
    mavlink.MAVLINK_MSG_ID_RAW_IMU,
    mavlink.MAVLINK_MSG_ID_SCALED_IMU,
    mavlink.MAVLINK_MSG_ID_HIGHRES_IMU,
)


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago (for a loopback link)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class SimClock(Protocol):
    """Simulation time in seconds and how long to wait (wall seconds) to reach a sim time."""

    def now(self) -> float: ...
    def wall_delay_s(self, t_s: float) -> float: ...


class ScaledClock:
    """Sim time runs ``speedup`` × the monotonic wall clock; callable, to serve as a link clock."""

    def __init__(self, speedup: float = 1.0, start_s: float = 0.0) -> None:
        if not speedup > 0:
            raise ValueError("speedup must be positive")
        self.speedup = speedup
        self.start_s = start_s
        self._wall0 = time.monotonic()

    def now(self) -> float:
        return self.start_s + self.speedup * (time.monotonic() - self._wall0)

    __call__ = now

    def wall_delay_s(self, t_s: float) -> float:
        return max(t_s - self.now(), 0.0) / self.speedup


class AutopilotSource(Protocol):
    """The vehicle's sensors on the source's own time axis (s from the source's start)."""

    def next_imu(self) -> tuple[float, np.ndarray, np.ndarray] | None:
        """(t_s, specific force body FRD m/s², angular rate body rad/s), None when finished."""
        ...

    def gnss_at(self, t_s: float) -> GnssFix | None: ...
    def attitude_at(self, t_s: float) -> np.ndarray | None:
        """[roll, pitch, yaw] rad of the autopilot's own estimate."""
        ...

    def baro_at(self, t_s: float) -> float | None:
        """The barometer's altitude (m, standard atmosphere), None without one."""
        ...


class StationarySource:
    """A vehicle at rest, level, heading ``yaw_rad``, with white sensor noise.

    Noise levels are the paper's Table 1 read as PSDs (companion.nav.params): per-sample
    σ = sqrt(psd × rate); GNSS position σ (5, 6, 10) m, velocity σ 0.05 m/s.
    """

    def __init__(
        self, lat_deg: float = 47.0, lon_deg: float = 8.0, height_m: float = 500.0,
        yaw_rad: float = 0.0, imu_rate_hz: float = 400.0, seed: int = 1,
        accel_psd: float = 9e-6, gyro_psd: float = 6e-8, duration_s: float = math.inf,
    ) -> None:
        self.lat_deg, self.lon_deg, self.height_m = lat_deg, lon_deg, height_m
        self.yaw_rad = yaw_rad
        self.dt_s = 1.0 / imu_rate_hz
        self.duration_s = duration_s
        self._rng = np.random.default_rng(seed)
        self._baro_rng = np.random.default_rng(seed + 1)  # the IMU and GNSS draws stay as they were
        self._k = 0
        lat = math.radians(lat_deg)
        c_bn = np.array([[math.cos(yaw_rad), math.sin(yaw_rad), 0.0],
                         [-math.sin(yaw_rad), math.cos(yaw_rad), 0.0], [0.0, 0.0, 1.0]])
        self._f_body = c_bn @ -earth.gravity_ned_mps2(lat, height_m)
        self._w_body = c_bn @ earth.earth_rate_ned_radps(lat)
        self._sigma_f = math.sqrt(accel_psd * imu_rate_hz)
        self._sigma_w = math.sqrt(gyro_psd * imu_rate_hz)

    def next_imu(self) -> tuple[float, np.ndarray, np.ndarray] | None:
        t_s = self._k * self.dt_s
        if t_s > self.duration_s:
            return None
        self._k += 1
        return (t_s, self._f_body + self._rng.normal(0.0, self._sigma_f, 3),
                self._w_body + self._rng.normal(0.0, self._sigma_w, 3))

    def gnss_at(self, t_s: float) -> GnssFix | None:
        lat, lon, h = offset_geodetic(math.radians(self.lat_deg), math.radians(self.lon_deg),
                                      self.height_m, self._rng.normal(0.0, (5.0, 6.0, 10.0)))
        return GnssFix(t_s, math.degrees(lat), math.degrees(lon), h,
                       self._rng.normal(0.0, 0.05, 3), 5.0, 10.0, 0.05, 3, 12)

    def attitude_at(self, t_s: float) -> np.ndarray | None:
        return np.array([0.0, 0.0, self.yaw_rad])

    def baro_at(self, t_s: float) -> float | None:
        return self.height_m + self._baro_rng.normal(0.0, 0.5)


def _mm(value_m: float) -> int:
    """m → mm for GPS_RAW_INT accuracies; 0 means unknown there."""
    return round(value_m * 1000.0) if math.isfinite(value_m) else 0


@dataclass(frozen=True, slots=True)
class ReceivedVpe:
    """A VISION_POSITION_ESTIMATE as the autopilot saw it, decoded through its origin."""

    recv_t_s: float  # sim clock at reception
    time_boot_s: float
    usec: int
    ned_m: np.ndarray
    lat_deg: float
    lon_deg: float
    height_m: float
    euler_rad: np.ndarray
    pos_err_m: float  # ArduPilot's reading of the covariance
    ang_err_rad: float
    reset_counter: int


@dataclass
class _Schedule:
    interval_s: float
    next_s: float = 0.0


@dataclass
class SimAutopilotState:
    """What the simulated autopilot saw; read it after (or while) the link runs."""

    vpe: list[ReceivedVpe] = field(default_factory=list)
    received: Counter[str] = field(default_factory=Counter)
    sent: Counter[str] = field(default_factory=Counter)
    commands: list[tuple[int, tuple[float, ...]]] = field(default_factory=list)
    companion_status: list[tuple[float, int, int]] = field(default_factory=list)  # t, comp, state
    interval_requests: list[tuple[float, int, float]] = field(default_factory=list)
    timesync_replies: int = 0
    params: dict[str, float] = field(default_factory=dict)  # PARAM_SET (px4: INT32 decoded)
    messages: list[object] = field(default_factory=list)  # every other message received


class SimAutopilot:
    """A MAVLink autopilot on UDP driven by ``source`` and paced by ``clock``."""

    def __init__(
        self, source: AutopilotSource, dialect: str = "ardupilot",
        connect: str = "udpout:127.0.0.1:14550", clock: SimClock | None = None,
        system_id: int = 1, component_id: int = 1, origin_from_gnss: bool = True,
        geoid_undulation_m: float = 0.0, signing_key: bytes | None = None,
    ) -> None:
        if dialect not in DIALECTS:
            raise ValueError(f"dialect {dialect!r} is not one of {DIALECTS}")
        self.source = source
        self.dialect = dialect
        self.clock: SimClock = clock or ScaledClock()
        self.origin_from_gnss = origin_from_gnss
        self.geoid_undulation_m = geoid_undulation_m
        self.state = SimAutopilotState()
        self.origin: GlobalOrigin | None = None
        self.conn = mavutil.mavlink_connection(
            connect, source_system=system_id, source_component=component_id
        )
        if signing_key is not None:
            setup_signing(self.conn, signing_key)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0_s = self.clock.now()  # sim clock at source time 0
        self._boot_src_s = 0.0  # source time of the last boot
        self._streams: dict[int, _Schedule] = {}
        self._hb = _Schedule(1.0)
        self._sync = _Schedule(0.1)
        self._pending: tuple[float, np.ndarray, np.ndarray] | None = None
        self._last_fix: GnssFix | None = None

    # ----- control ----------------------------------------------------------------------
    def start(self) -> SimAutopilot:
        self._thread = threading.Thread(target=self._run, name="sim-autopilot", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        self.conn.close()

    def reboot(self) -> None:
        """Restart time since boot; stream intervals and the EKF origin are forgotten."""
        with self._lock:
            self._boot_src_s = self._source_now()
            self._streams.clear()
            self.origin = None
            self._hb.next_s = self._sync.next_s = 0.0

    def time_boot_s(self) -> float:
        return self._source_now() - self._boot_src_s

    def _source_now(self) -> float:
        return self.clock.now() - self._t0_s

    # ----- loop -------------------------------------------------------------------------
    def _send(self, msg: object) -> None:
        self.state.sent[msg.get_type()] += 1
        self.conn.mav.send(msg)

    def _run(self) -> None:
        while not self._stop.is_set():
            while (msg := self.conn.recv_msg()) is not None:
                self._receive(msg)
            with self._lock:
                wait_s = self._transmit()
            if wait_s is None:
                break
            self.conn.select(min(max(self.clock.wall_delay_s(self._t0_s + wait_s), 0.0), 0.01))

    def _transmit(self) -> float | None:
        """Send everything due; return the source time of the next event (None: finished)."""
        src_now = self._source_now()
        boot_s = src_now - self._boot_src_s
        if boot_s >= self._hb.next_s:
            self._hb.next_s = boot_s + self._hb.interval_s
            kind = (mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA if self.dialect == "ardupilot"
                    else mavlink.MAV_AUTOPILOT_PX4)
            self._send(mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_QUADROTOR, kind, 0, 0, mavlink.MAV_STATE_STANDBY, 3))
        if self.dialect == "px4" and boot_s >= self._sync.next_s:
            self._sync.next_s = boot_s + self._sync.interval_s
            self._send(mavlink.MAVLink_timesync_message(0, round(boot_s * 1e9)))
        while True:
            if self._pending is None:
                self._pending = self.source.next_imu()
                if self._pending is None:
                    return None
            t_src, accel, gyro = self._pending
            if t_src > src_now:
                break
            self._pending = None
            self._imu(t_src - self._boot_src_s, accel, gyro)
        for msg_id in (mavlink.MAVLINK_MSG_ID_GPS_RAW_INT, mavlink.MAVLINK_MSG_ID_ATTITUDE,
                       mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, mavlink.MAVLINK_MSG_ID_SCALED_PRESSURE):
            sched = self._streams.get(msg_id)
            if sched is not None and boot_s >= sched.next_s:
                sched.next_s = max(sched.next_s + sched.interval_s, boot_s)
                self._periodic(msg_id, src_now, boot_s)
        if self.origin is None and self.origin_from_gnss and self._last_fix is None:
            self._last_fix = self.source.gnss_at(src_now)
            if self._last_fix is not None:
                self._set_origin(GlobalOrigin(self._last_fix.lat_deg, self._last_fix.lon_deg,
                                              self._last_fix.height_m))
        return min(self._pending[0] if self._pending else src_now + 0.01,
                   self._boot_src_s + self._hb.next_s)

    def _imu(self, boot_s: float, accel: np.ndarray, gyro: np.ndarray) -> None:
        for msg_id in IMU_IDS:
            sched = self._streams.get(msg_id)
            if sched is None or boot_s < sched.next_s - 1e-9:
                continue
            sched.next_s = max(sched.next_s + sched.interval_s, boot_s)
            if msg_id == mavlink.MAVLINK_MSG_ID_HIGHRES_IMU:
                self._send(mavlink.MAVLink_highres_imu_message(
                    round(boot_s * 1e6), *accel, *gyro, 0.0, 0.0, 0.0, 1013.25, 0.0, 0.0, 25.0,
                    0b111111))
                continue
            acc_mg = np.clip(np.round(accel * 1000.0 / G0_MPS2), -32768, 32767).astype(int)
            gyr_mrad = np.clip(np.round(gyro * 1000.0), -32768, 32767).astype(int)
            if msg_id == mavlink.MAVLINK_MSG_ID_RAW_IMU:
                self._send(mavlink.MAVLink_raw_imu_message(
                    round(boot_s * 1e6), *acc_mg.tolist(), *gyr_mrad.tolist(), 0, 0, 0))
            else:
                self._send(mavlink.MAVLink_scaled_imu_message(
                    round(boot_s * 1e3), *acc_mg.tolist(), *gyr_mrad.tolist(), 0, 0, 0))

    def _periodic(self, msg_id: int, src_now: float, boot_s: float) -> None:
        if msg_id == mavlink.MAVLINK_MSG_ID_SYSTEM_TIME:
            self._send(mavlink.MAVLink_system_time_message(
                round((time.time()) * 1e6), round(boot_s * 1e3) & 0xFFFFFFFF))
        elif msg_id == mavlink.MAVLINK_MSG_ID_SCALED_PRESSURE:
            alt_m = self.source.baro_at(src_now)
            if alt_m is not None:  # the standard atmosphere (decode.decode_scaled_pressure)
                p_hpa = ISA_P0_HPA * (1.0 - alt_m / ISA_T0_OVER_L_M) ** (1.0 / ISA_EXPONENT)
                self._send(mavlink.MAVLink_scaled_pressure_message(
                    round(boot_s * 1e3) & 0xFFFFFFFF, p_hpa, 0.0, 2000))
        elif msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            euler = self.source.attitude_at(src_now)
            if euler is not None:
                self._send(mavlink.MAVLink_attitude_message(
                    round(boot_s * 1e3), *(float(a) for a in euler), 0.0, 0.0, 0.0))
        else:
            fix = self.source.gnss_at(src_now)
            if fix is not None:
                self._send(self._gps_raw_int(fix, boot_s))

    def _gps_raw_int(self, fix: GnssFix, boot_s: float) -> object:
        vn, ve = float(fix.vel_ned_mps[0]), float(fix.vel_ned_mps[1])
        if math.isfinite(vn) and math.isfinite(ve):
            vel = round(math.hypot(vn, ve) * 100.0)
            cog = round(math.degrees(math.atan2(ve, vn)) * 100.0) % 36000
        else:
            vel = cog = 65535
        time_usec = 0 if self.dialect == "px4" else round(boot_s * 1e6)
        return mavlink.MAVLink_gps_raw_int_message(
            time_usec, fix.fix_type, round(fix.lat_deg * 1e7), round(fix.lon_deg * 1e7),
            round((fix.height_m - self.geoid_undulation_m) * 1000.0), 120, 180, vel, cog,
            fix.satellites, 0, _mm(fix.sigma_h_m), _mm(fix.sigma_v_m), _mm(fix.sigma_vel_mps))

    def _set_origin(self, origin: GlobalOrigin) -> None:
        """Stored as sent (degE7, mm), as ArduPilot's integer Location holds it."""
        n = self.geoid_undulation_m
        self.origin = GlobalOrigin(round(origin.lat_deg * 1e7) * 1e-7,
                                   round(origin.lon_deg * 1e7) * 1e-7,
                                   round((origin.height_m - n) * 1000.0) * 1e-3 + n)
        self._send_origin()

    def _send_origin(self) -> None:
        o = self.origin
        self._send(mavlink.MAVLink_gps_global_origin_message(
            round(o.lat_deg * 1e7), round(o.lon_deg * 1e7),
            round((o.height_m - self.geoid_undulation_m) * 1000.0),
            round(self.time_boot_s() * 1e6)))

    # ----- reception --------------------------------------------------------------------
    def _ack(self, command: int, result: int) -> None:
        self._send(mavlink.MAVLink_command_ack_message(command, result))

    def _receive(self, msg: object) -> None:
        name = msg.get_type()
        self.state.received[name] += 1
        with self._lock:
            if name == "HEARTBEAT":
                self.state.companion_status.append(
                    (self.clock.now(), msg.get_srcComponent(), msg.system_status))
            elif name == "TIMESYNC":
                if msg.tc1 == 0:
                    self._send(mavlink.MAVLink_timesync_message(
                        round(self.time_boot_s() * 1e9), msg.ts1))
                else:
                    self.state.timesync_replies += 1
            elif name == "COMMAND_LONG":
                self._command(msg.command, (msg.param1, msg.param2, msg.param3, msg.param4,
                                            msg.param5, msg.param6, msg.param7))
            elif name == "COMMAND_INT" and self.dialect == "px4" \
                    and msg.command == mavlink.MAV_CMD_DO_SET_GLOBAL_ORIGIN:
                self.state.commands.append((msg.command, ()))  # refused as the real PX4 does
                self._ack(msg.command, MAV_RESULT_COMMAND_UNSUPPORTED_MAV_FRAME)
            elif name == "COMMAND_INT":
                self._command(msg.command, (msg.param1, msg.param2, msg.param3, msg.param4,
                                            msg.x, msg.y, msg.z))
            elif name == "SET_GPS_GLOBAL_ORIGIN":
                if self.origin is None:
                    self._set_origin(GlobalOrigin(msg.latitude * 1e-7, msg.longitude * 1e-7,
                                                  msg.altitude * 1e-3 + self.geoid_undulation_m))
            elif name == "VISION_POSITION_ESTIMATE":
                self._record_vpe(msg)
            elif name == "PARAM_SET" and self.dialect == "px4":
                self._param_set(msg)
            elif name != "BAD_DATA":
                self.state.messages.append(msg)

    def _param_set(self, msg: object) -> None:
        """Store and echo, as PX4 does; an INT32 arrives as its bytes in the float field."""
        value = msg.param_value
        if msg.param_type == mavlink.MAV_PARAM_TYPE_INT32:
            value = param_float_as_int32(value)
        self.state.params[msg.param_id] = value
        self._send(mavlink.MAVLink_param_value_message(msg.param_id.encode(), msg.param_value,
                                                       msg.param_type, 0, 0))

    def _command(self, command: int, params: tuple[float, ...]) -> None:
        self.state.commands.append((command, params))
        if command == mavlink.MAV_CMD_SET_EKF_SOURCE_SET and self.dialect == "px4":
            self._ack(command, mavlink.MAV_RESULT_UNSUPPORTED)  # as the real PX4 answers
        elif command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = int(params[0]), params[1]
            self.state.interval_requests.append((self.clock.now(), msg_id, interval_us))
            supported = set(DEFAULT_INTERVAL_S)
            if self.dialect == "px4":
                supported.discard(mavlink.MAVLINK_MSG_ID_RAW_IMU)
            if msg_id not in supported:
                self._ack(command, mavlink.MAV_RESULT_FAILED)
                return
            interval_s = DEFAULT_INTERVAL_S[msg_id] if interval_us == 0 else interval_us * 1e-6
            self._ack(command, mavlink.MAV_RESULT_ACCEPTED)
            if interval_us < 0:
                self._streams.pop(msg_id, None)
            else:
                self._streams[msg_id] = _Schedule(interval_s, self.time_boot_s())
        elif command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            if int(params[0]) == mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN and self.origin:
                self._ack(command, mavlink.MAV_RESULT_ACCEPTED)
                self._send_origin()
            else:
                self._ack(command, mavlink.MAV_RESULT_FAILED)
        elif command == mavlink.MAV_CMD_DO_SET_GLOBAL_ORIGIN:
            if self.origin is not None:
                self._ack(command, mavlink.MAV_RESULT_DENIED)
                return
            self._ack(command, mavlink.MAV_RESULT_ACCEPTED)
            self._set_origin(GlobalOrigin(params[4] * 1e-7, params[5] * 1e-7,
                                          params[6] + self.geoid_undulation_m))
        else:
            self._ack(command, mavlink.MAV_RESULT_ACCEPTED)

    def _record_vpe(self, msg: object) -> None:
        ned = np.array([msg.x, msg.y, msg.z])
        pos_err, ang_err = ardupilot_errors(msg.covariance)
        lat = lon = height = math.nan
        if self.origin is not None:
            o = self.origin
            lat, lon, height = apgeo.geodetic_from_ned(o.lat_deg, o.lon_deg, o.height_m, ned)
        self.state.vpe.append(ReceivedVpe(
            self.clock.now(), self.time_boot_s(), msg.usec, ned, lat, lon, height,
            np.array([msg.roll, msg.pitch, msg.yaw]), pos_err, ang_err, msg.reset_counter))
