"""The asyncio-facing MAVLink link to the autopilot.

One I/O thread owns the connection: it reads and decodes messages, answers TIMESYNC, sends the
1 Hz HEARTBEAT, TIMESYNC requests and stream requests, and watches for link loss and autopilot
reboots. Decoded items reach the event loop through ``loop.call_soon_threadsafe`` into a
bounded ``asyncio.Queue`` (oldest dropped and counted when full), so the loop never blocks on
the socket. Items are ``ImuSample``, ``GnssFix``, ``AutopilotAttitude``, ``GlobalOrigin`` and
``LinkEvent``.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import math
import threading
import time
from collections import Counter
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import ClassVar

from companion.mavlink import connection
from companion.mavlink._pymavlink import mavlink, result_name
from companion.mavlink.decode import (
    IMU_MESSAGES,
    AutopilotAttitude,
    GlobalOrigin,
    GnssOptions,
    Rejected,
    decode_attitude,
    decode_global_origin,
    decode_gps_raw_int,
    decode_imu,
    decode_scaled_pressure,
    gps_time_boot_s,
)
from companion.mavlink.options import LinkOptions
from companion.mavlink.origin import OriginGate, OriginRules
from companion.mavlink.reboot import RebootDetector, RebootRules
from companion.mavlink.streams import StreamPlan
from companion.mavlink.timesync import TimeMapper
from companion.mavlink.udpin import PeerLock, UdpinConnection
from companion.types import BaroSample, GnssFix, ImuSample

log = logging.getLogger(__name__)

ACK_WAIT_S = 10.0  # a COMMAND_ACK later than this after our command is not taken as its answer
WARN_EVERY_S = 10.0  # a kind of suspicious frame is logged at most this often (all are counted)
SIGNATURE_REJECTED = "Invalid signature"  # pymavlink's BAD_DATA reason: unsigned or bad signature
SUSPICIOUS = ("origin_null_island", "origin_bad_position", "origin_implausible",
              "origin_change_unconfirmed", "boot_time_", "reboot_held_off", "ignored_address",
              "signature_rejected", "gnss_time_")

AUTOPILOT_KINDS = {
    mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot",
    mavlink.MAV_AUTOPILOT_PX4: "px4",
}


@dataclass(frozen=True, slots=True)
class LinkEvent:
    """Something the service must react to.

    kinds: ``vehicle`` (first autopilot HEARTBEAT), ``peer_locked`` (udpin: replies now go to
    this address), ``link_lost``, ``link_restored``, ``reboot`` (time since boot went back,
    proven by ``companion.mavlink.reboot``; streams are re-requested), ``imu_source`` (the IMU
    message now used), ``stream_refused``, ``streams_stalled`` (no IMU although the autopilot is
    there: asked again), ``imu_gap``, ``command_ack``, ``connection_error``.
    """

    t_s: float
    kind: str
    detail: str = ""


LinkItem = ImuSample | GnssFix | AutopilotAttitude | BaroSample | GlobalOrigin | LinkEvent
_CLOSED = object()  # queued by close() to end iteration


class LinkClosed(Exception):
    """``MavlinkLink.get`` after ``close()``."""


class MavlinkLink:
    """Async link to one autopilot. ``await start()``, then ``async for item in link``."""

    def __init__(self, options: LinkOptions, clock: Callable[[], float] = time.monotonic) -> None:
        self.options = options
        self.clock = clock
        self.geoid_undulation_m = options.geoid_undulation_m
        self.counters: Counter[str] = Counter()
        self.origin: GlobalOrigin | None = None
        self.imu_source: str | None = None
        self.health = mavlink.MAV_STATE_BOOT
        self.mapper = TimeMapper(options.reboot_threshold_s)
        self.reboots = RebootDetector(RebootRules(
            options.reboot_threshold_s, options.reboot_samples, options.reboot_confirm_s,
            options.reboot_holdoff_s,
        ))
        self.origin_gate = OriginGate(OriginRules(options.origin_max_distance_m,
                                                  options.origin_confirmations))
        self.peer = PeerLock(options.timeout_s, options.peer_relock_heartbeats)
        self._next_warn_s: dict[str, float] = {}
        self.plan = StreamPlan(
            options.imu_rate_hz, options.gnss_rate_hz, options.attitude_rate_hz,
            options.system_time_rate_hz, options.imu_candidates, options.baro_rate_hz,
        )
        self._gnss_options = GnssOptions(options.geoid_undulation_m, options.uere_m)
        self._sysid = options.system_id
        self._compid = 1
        self._autopilot = mavlink.MAV_AUTOPILOT_INVALID
        self._vehicle_seen = False
        self._lost = False
        self._last_hb_s = 0.0
        self._next_hb_s = 0.0
        self._next_sync_s = 0.0
        self._next_origin_req_s = 0.0
        self._last_origin_req_s = -math.inf
        self._next_stall_check_s = 0.0
        self._stall_wait_s = options.stall_s
        self._pending_sync_ns: dict[int, None] = {}
        self._awaiting_ack: dict[int, float] = {}  # command -> when we last sent it
        self._last_imu_boot_s: float | None = None
        self._last_imu_arrival_s = 0.0
        self._last_gps_key: object = None
        self._unix_minus_boot_us: int | None = None
        self._gps_stamped = False  # a fix of this boot carried a usable time
        self._conn = None
        self._conn_failing = False
        self._tcpin = self.options.connect.startswith("tcpin:")
        self._tcpin_peer = False
        self._send_lock = threading.Lock()
        # pymavlink's TCP connections swap their socket out in write() (a broken pipe) and in
        # recv(): a send racing a receive crashed tcpin at each disconnect (AttributeError), so
        # there they take turns; UDP and serial reads and writes share no state
        stream = self.options.connect.partition(":")[0] in ("tcp", "tcpin")
        self._recv_lock = self._send_lock if stream else contextlib.nullcontext()
        self._outbox_lock = threading.Lock()
        self._outbox: list[LinkItem] = []
        self._flush_scheduled = False
        self._stop = threading.Event()
        self._restart_requested = threading.Event()
        # raw-bytes tap (the flight recorder): called as raw_tap(bytes, t_s, rx) with every
        # message received (I/O thread, before decoding) and sent (caller's thread)
        self.raw_tap: Callable[[bytes, float, bool], None] | None = None
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._queue: asyncio.Queue[LinkItem] | None = None
        self._signing_key = (
            connection.read_signing_key(options.signing_key_file)
            if options.signing_key_file else None
        )

    # ----- public API -------------------------------------------------------------------
    async def start(self) -> None:
        """Start the I/O thread; items then arrive through ``get``/``async for``."""
        self._loop = asyncio.get_running_loop()
        self._queue = asyncio.Queue(self.options.queue_size)
        await asyncio.to_thread(self._open)  # bound/connected on return; else the thread retries
        self._thread = threading.Thread(target=self._run, name="mavlink-io", daemon=True)
        self._thread.start()

    async def get(self) -> LinkItem:
        """The next item; raises ``LinkClosed`` once ``close()`` was called."""
        assert self._queue is not None, "call start() first"
        if self._stop.is_set():
            raise LinkClosed("the link was closed")
        item = await self._queue.get()
        if item is _CLOSED:
            raise LinkClosed("the link was closed")
        return item

    def __aiter__(self) -> AsyncIterator[LinkItem]:
        return self._iterate()

    async def _iterate(self) -> AsyncIterator[LinkItem]:
        """Items until ``close()``."""
        while True:
            try:
                yield await self.get()
            except LinkClosed:
                return

    async def close(self) -> None:
        """Stop the I/O thread, close the connection and end any ``async for``."""
        self._stop.set()
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, 5.0)
        self._close_conn()
        if self._queue is not None:
            if self._queue.full():
                self._queue.get_nowait()
            self._queue.put_nowait(_CLOSED)

    def set_health(self, mav_state: int) -> None:
        """HEARTBEAT system_status (a MAV_STATE) from now on; the service's ``Health`` picks it."""
        self.health = int(mav_state)

    def request_streams(self) -> None:
        """Ask for every stream again (also done automatically on reboot / link restored)."""
        self._restart_requested.set()  # the I/O thread owns the plan

    def request_origin(self) -> None:
        """Ask the autopilot for GPS_GLOBAL_ORIGIN now (MAV_CMD_REQUEST_MESSAGE)."""
        self.send(self._command_long(mavlink.MAV_CMD_REQUEST_MESSAGE,
                                     mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN))

    def set_position_hint(self, lat_deg: float, lon_deg: float) -> None:
        """Where the vehicle is (our solution): a reported EKF origin is judged against it."""
        self.origin_gate.position = (lat_deg, lon_deg)

    def target(self) -> tuple[int, int]:
        """(system id, component id) of the autopilot."""
        return self._sysid or 1, self._compid

    def autopilot_kind(self) -> str:
        """``ardupilot``, ``px4`` or ``unknown`` from the autopilot's HEARTBEAT."""
        return AUTOPILOT_KINDS.get(self._autopilot, "unknown")

    @property
    def connected(self) -> bool:
        return self._vehicle_seen and not self._lost

    @property
    def time_synced(self) -> bool:
        return self.mapper.synced

    def send(self, msg: object) -> None:
        """Pack and send one pymavlink message (thread-safe); dropped, counted, if no link."""
        with self._send_lock:
            conn = self._conn
            if conn is None:
                self.counters["send_no_connection"] += 1
                return
            if msg.get_type() in ("COMMAND_LONG", "COMMAND_INT"):
                # before sending: the I/O thread may read the answer before send() returns
                self._awaiting_ack[msg.command] = self.clock()
            try:
                conn.mav.send(msg)
            except OSError as exc:
                self.counters["send_error"] += 1
                log.debug("send failed: %s", exc)
                return
            if self.raw_tap is not None:
                self.raw_tap(msg.get_msgbuf(), self.clock(), False)

    # ----- I/O thread -------------------------------------------------------------------
    def _emit(self, item: LinkItem) -> None:
        """Queue for the loop; one wake-up per batch (each call_soon_threadsafe is a syscall)."""
        with self._outbox_lock:
            self._outbox.append(item)
            if self._flush_scheduled:
                return
            self._flush_scheduled = True
        if self._loop is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self._flush)

    def _flush(self) -> None:
        assert self._queue is not None
        with self._outbox_lock:
            items, self._outbox = self._outbox, []
            self._flush_scheduled = False
        for item in items:
            if self._queue.full():
                self._queue.get_nowait()
                self.counters["queue_drops"] += 1
            self._queue.put_nowait(item)

    def _event(self, kind: str, detail: str = "", level: int = logging.INFO) -> None:
        log.log(level, "mavlink %s %s", kind, detail)
        self._emit(LinkEvent(self.clock(), kind, detail))

    def _open(self) -> bool:
        try:
            conn = connection.open_connection(
                self.options.connect, self.options.baud, self._sysid or 1,
                self.options.component_id,
            )
            if self._signing_key is not None:
                connection.setup_signing(conn, self._signing_key)
            if isinstance(conn, UdpinConnection):
                conn.peer = self.peer.address
        except (OSError, ValueError) as exc:
            self.counters["connection_errors"] += 1
            if not self._conn_failing:  # one event per outage, every attempt counted
                in_use = isinstance(exc, OSError) and exc.errno == errno.EADDRINUSE
                self._event("connection_error",
                            f"{self.options.connect}: address already in use (another program "
                            f"holds it): {exc}" if in_use else str(exc),
                            logging.ERROR if in_use else logging.INFO)
            self._conn_failing = True
            return False
        with self._send_lock:
            self._conn = conn
        self._conn_failing = False
        return True

    def _close_conn(self) -> None:
        with self._send_lock:
            conn, self._conn = self._conn, None
        if conn is not None:
            try:
                conn.close()
            except (OSError, AttributeError):  # pymavlink's TCP close after a failed reconnect
                pass

    def _run(self) -> None:
        while not self._stop.is_set():
            if self._conn is None and not self._open():
                self._stop.wait(self.options.reconnect_s)
                continue
            try:
                self._step()
            except OSError as exc:
                self.counters["connection_errors"] += 1
                self._event("connection_error", str(exc))
                self._close_conn()
            except Exception:  # never let the I/O thread die on one bad message
                self.counters["io_errors"] += 1
                log.exception("mavlink I/O error")

    def _step(self) -> None:
        conn = self._conn
        with self._recv_lock:
            msg = conn.recv_msg()
        now = self.clock()
        if self._tcpin:
            self._watch_tcpin_peer(conn)
        if msg is not None:
            self._handle(msg, now)
        self._housekeeping(now)
        if msg is None and self._conn is not None:
            conn.select(0.01)

    def _watch_tcpin_peer(self, conn: object) -> None:
        """One info line when a ``tcpin:`` client comes or goes (pymavlink swaps the socket in
        and out and says nothing)."""
        connected = getattr(conn, "port", None) is not None
        if connected != self._tcpin_peer:
            self._tcpin_peer = connected
            self._event("peer_connected" if connected else "peer_disconnected",
                        self.options.connect)

    def _command_long(self, command: int, p1: float = 0, p2: float = 0) -> object:
        sysid, compid = self.target()
        return mavlink.MAVLink_command_long_message(sysid, compid, command, 0, p1, p2,
                                                    0, 0, 0, 0, 0)

    def _housekeeping(self, now: float) -> None:
        if now >= self._next_hb_s:
            self._next_hb_s = now + 1.0
            self.send(mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                self.health, 3))
        if not self._vehicle_seen:
            return
        if not self._lost and now - self._last_hb_s > self.options.timeout_s:
            self._lost = True
            self.counters["link_lost"] += 1
            self._event("link_lost", f"no HEARTBEAT for {now - self._last_hb_s:.1f} s")
            if not connection.is_datagram(self.options.connect):
                self._close_conn()  # TCP / serial: reopened by the I/O loop
                return
        if self._lost:
            return
        if now >= self._next_sync_s:
            self._next_sync_s = now + self.options.timesync_period_s
            ts1 = round(now * 1e9)
            self._remember_sync(ts1)
            self.send(mavlink.MAVLink_timesync_message(0, ts1))
        if self._restart_requested.is_set():
            self._restart_requested.clear()
            self.plan.restart()
        due = self.plan.due(now)
        if due is not None:
            self.send(self._command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, *due))
        if now >= self._next_stall_check_s:
            stalled = now - self._last_imu_arrival_s > self.options.stall_s and self.plan.idle
            # back off while the autopilot keeps ignoring us: 2, 4, 8 ... ≤ 30 s
            self._stall_wait_s = min(2.0 * self._stall_wait_s, 30.0) if stalled \
                else self.options.stall_s
            self._next_stall_check_s = now + self._stall_wait_s
            if stalled:
                self.counters["stream_stalls"] += 1
                self._event("streams_stalled", "no IMU message: streams requested again")
                self.plan.restart()
        if (self.origin is None or self.origin_gate.changing) and now >= self._next_origin_req_s:
            self._next_origin_req_s = now + 2.0
            self._last_origin_req_s = now
            self.request_origin()

    def _remember_sync(self, ts1_ns: int) -> None:
        """Our TIMESYNC request ``ts1``: only replies to the last 8 requests are believed."""
        self._pending_sync_ns[ts1_ns] = None
        while len(self._pending_sync_ns) > 8:
            self._pending_sync_ns.pop(next(iter(self._pending_sync_ns)))

    def _handle(self, msg: object, now: float) -> None:
        name = msg.get_type()
        if name == "BAD_DATA":
            if msg.reason == SIGNATURE_REJECTED:
                self._suspicious("signature_rejected", "unsigned or badly signed frame", now)
                return
            self._tap(msg, now)
            self.counters["bad_data"] += 1
            return
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        if not self._from_peer(msg, sysid, compid, now):
            return
        self._tap(msg, now)
        if name == "HEARTBEAT":
            self._on_heartbeat(msg, sysid, compid, now)
            return
        if not self._vehicle_seen or sysid != self._sysid or compid != self._compid:
            self.counters["ignored_source"] += 1
            return
        self.counters[f"rx_{name}"] += 1
        try:
            handler = self._HANDLERS.get(name)
            if handler is not None:
                handler(self, msg, now)
        except Rejected as exc:
            if exc.reason.startswith(SUSPICIOUS):
                self._suspicious(exc.reason, str(exc), now)
            else:
                self.counters[exc.reason] += 1

    def _tap(self, msg: object, now: float) -> None:
        """The recorder gets what the link heard: not unsigned frames on a signed link nor
        frames from another address, which a replay (no key, no addresses) would take."""
        if self.raw_tap is not None:
            self.raw_tap(msg.get_msgbuf(), now, True)

    def _suspicious(self, reason: str, detail: str, now: float) -> None:
        """Count a frame that may be forged; log it at most every WARN_EVERY_S per reason."""
        self.counters[reason] += 1
        if now >= self._next_warn_s.get(reason, -math.inf):
            self._next_warn_s[reason] = now + WARN_EVERY_S
            log.warning("mavlink rejected %s (%d so far; logged at most every %.0f s)",
                        detail, self.counters[reason], WARN_EVERY_S)

    def _is_autopilot_heartbeat(self, msg: object, sysid: int, compid: int) -> bool:
        """Not a ground station, another companion or a gimbal; the locked vehicle's id."""
        return (msg.get_type() == "HEARTBEAT" and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID
                and msg.type != mavlink.MAV_TYPE_GCS
                and compid == self.options.autopilot_component
                and (not self._sysid or sysid == self._sysid))

    def _from_peer(self, msg: object, sysid: int, compid: int, now: float) -> bool:
        """udpin: only the locked autopilot address is heard (and answered); see ``PeerLock``."""
        conn = self._conn
        if not isinstance(conn, UdpinConnection):
            return True
        address = conn.rx_address
        locked = self.peer.address
        if not self.peer.accepts(address, self._is_autopilot_heartbeat(msg, sysid, compid), now):
            if locked is None:  # e.g. the autopilot's streams before its first HEARTBEAT
                self.counters["before_peer_lock"] += 1
                return False
            self._suspicious("ignored_address", f"frame from {address[0]}:{address[1]}, "
                             "not the autopilot's address", now)
            return False
        if self.peer.address != locked:
            with self._send_lock:
                conn.peer = self.peer.address
            self._event("peer_locked", f"{address[0]}:{address[1]}")
        return True

    def _on_heartbeat(self, msg: object, sysid: int, compid: int, now: float) -> None:
        if not self._is_autopilot_heartbeat(msg, sysid, compid):
            if self._sysid and sysid != self._sysid:
                self.counters["ignored_source"] += 1
            return  # a ground station, another companion, a gimbal: not the autopilot
        self._last_hb_s = now
        self.reboots.heartbeat(now)
        if not self._vehicle_seen:
            self._vehicle_seen = True
            self._sysid, self._compid, self._autopilot = sysid, compid, msg.autopilot
            with self._send_lock:
                if self._conn is not None:
                    self._conn.mav.srcSystem = sysid
            self._event("vehicle", f"system {sysid} component {compid} {self.autopilot_kind()}")
        elif self._lost:
            self._lost = False
            self._event("link_restored")
            self._restart_after("link restored")

    def _restart_after(self, why: str) -> None:
        self.plan.restart()
        self._next_sync_s = 0.0
        self._last_imu_boot_s = None
        self._last_gps_key = None
        log.info("streams re-requested: %s", why)

    def _observe_boot(self, time_boot_s: float, now: float) -> None:
        """A current boot-time stamp; ``Rejected`` (the message dropped) if off the timeline."""
        if self.reboots.observe(time_boot_s, now):
            self.mapper.reset()  # (a TIMESYNC reboot resets it itself, keeping its new sample)
            self._on_reboot(f"time since boot went back to {time_boot_s:.3f} s")
        self.mapper.observe(time_boot_s, now)

    def _reboot_allowed(self, now: float) -> bool:
        """TIMESYNC's reboot evidence, subject to the same hold-off (counted when held off)."""
        if self.reboots.may_reboot(now):
            return True
        self._suspicious("reboot_held_off", "TIMESYNC offset fell back within the hold-off", now)
        return False

    def _on_reboot(self, why: str) -> None:
        self.counters["reboots"] += 1
        self.origin_gate.forget()
        self.origin = None
        self._unix_minus_boot_us = None
        self._gps_stamped = False
        self._restart_after("autopilot reboot")
        self._event("reboot", why)

    def _on_imu(self, msg: object, now: float) -> None:
        reading = decode_imu(msg, self.options.imu_limits)
        self._observe_boot(reading.time_boot_s, now)
        if reading.source != self.imu_source:
            requested = self.plan.imu_requested
            silent = now - self._last_imu_arrival_s > self.options.imu_switch_s
            if self.imu_source is not None and not silent and reading.source != requested:
                self.counters["imu_other_message"] += 1
                return
            self.imu_source = reading.source
            self._last_imu_boot_s = None
            self._event("imu_source", reading.source)
        last = self._last_imu_boot_s
        if last is not None and reading.time_boot_s <= last:
            same = reading.time_boot_s == last
            self.counters["imu_duplicate" if same else "imu_out_of_order"] += 1
            return
        dt_s = 0.0 if last is None else reading.time_boot_s - last
        if dt_s > self.options.imu_gap_s:
            self.counters["imu_gaps"] += 1
            self._event("imu_gap", f"{dt_s:.3f} s")
        self._last_imu_boot_s = reading.time_boot_s
        self._last_imu_arrival_s = now
        t_s = self.mapper.to_companion(reading.time_boot_s, now)
        self._emit(ImuSample(t_s, reading.accel_body_mps2, reading.gyro_radps, dt_s))

    def _on_gps(self, msg: object, now: float) -> None:
        # a fix without a time (time_usec 0: PX4 SIH) is told from a repeat by its contents
        key = msg.time_usec or (msg.lat, msg.lon, msg.alt, msg.vel, msg.cog, msg.eph)
        if key == self._last_gps_key:
            self.counters["gnss_repeated"] += 1
            return
        self._last_gps_key = key
        fix = decode_gps_raw_int(msg, self._gnss_options)
        fix.t_s = self._gps_time(msg.time_usec, now) - self.options.gnss_lag_s
        if self.origin is None and self.origin_gate.position is None:
            self._next_origin_req_s = now  # an origin refused as unverified can be judged now
        self.origin_gate.position = (fix.lat_deg, fix.lon_deg)
        self._emit(fix)

    def _gps_time(self, time_usec: int, now: float) -> float:
        """Companion time of a fix, or ``Rejected`` when its stamp cannot be the autopilot's:
        mapped ahead of its arrival by more than ``reboot_threshold_s`` (the transport and
        mapping slack), or missing once this boot's fixes carried one. A forged fix with a
        random stamp was taken "now" before (``tools/fuzz.py``: 7 000 a second, a spoofing
        suspicion per burst). A fix without a time (PX4 SIH) is stamped on arrival."""
        boot_s = gps_time_boot_s(time_usec, self._unix_minus_boot_us)
        if boot_s is None:
            if self._gps_stamped:
                raise Rejected("gnss_time_missing", f"time_usec={time_usec} after stamped fixes")
            return now
        offset_s = self.mapper.offset_s(now)
        if offset_s is not None and boot_s - offset_s - now > self.options.reboot_threshold_s:
            raise Rejected("gnss_time_ahead", f"fix stamped {boot_s - offset_s - now:.3g} s "
                           "after its arrival")
        self._gps_stamped = True
        return self.mapper.to_companion(boot_s, now)

    def _on_attitude(self, msg: object, now: float) -> None:
        boot_s, euler = decode_attitude(msg)
        self._observe_boot(boot_s, now)
        self._emit(AutopilotAttitude(self.mapper.to_companion(boot_s, now), euler))

    def _on_pressure(self, msg: object, now: float) -> None:
        boot_s, alt_m = decode_scaled_pressure(msg)
        self._observe_boot(boot_s, now)
        self._emit(BaroSample(self.mapper.to_companion(boot_s, now), alt_m))

    def _on_system_time(self, msg: object, now: float) -> None:
        self._observe_boot(msg.time_boot_ms * 1e-3, now)
        if msg.time_unix_usec:
            self._unix_minus_boot_us = msg.time_unix_usec - msg.time_boot_ms * 1000

    def _on_timesync(self, msg: object, now: float) -> None:
        if msg.tc1 == 0:  # the autopilot's request (PX4, 10 Hz): answer on our clock
            self.send(mavlink.MAVLink_timesync_message(round(now * 1e9), msg.ts1))
            self._observe_boot(msg.ts1 * 1e-9, now)
            return
        if msg.ts1 in self._pending_sync_ns:
            del self._pending_sync_ns[msg.ts1]
            rejected = self.mapper.timesync.rejected
            if self.mapper.observe_sync(msg.ts1 * 1e-9, msg.tc1 * 1e-9, now,
                                        lambda: self._reboot_allowed(now)):
                self.reboots.rebooted(now)
                self._on_reboot(f"TIMESYNC offset fell back, uptime {msg.tc1 * 1e-9:.3f} s")
            self.counters["timesync_rejected"] += self.mapper.timesync.rejected - rejected

    def _on_origin(self, msg: object, now: float) -> None:
        origin = decode_global_origin(msg, self.geoid_undulation_m)
        was_changing = self.origin_gate.changing
        try:
            taken = self.origin_gate.take(origin, self.origin, now)
        finally:
            if self.origin_gate.changing and not was_changing:  # ask the autopilot now (at
                # most every 0.5 s however a forger alternates), then every 2 s while pending
                self._next_origin_req_s = min(self._next_origin_req_s,
                                              self._last_origin_req_s + 0.5)
        if taken:
            if self.origin is not None:
                log.warning("EKF origin changed from %s to %s", self.origin, origin)
            self.origin = origin
            self._emit(origin)

    def _on_ack(self, msg: object, now: float) -> None:
        result = result_name(msg.result)
        if msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            refused = self.plan.on_ack(msg.result)
            if refused is not None:
                self._event("stream_refused", f"{refused} {result}")
            return
        if msg.command == mavlink.MAV_CMD_REQUEST_MESSAGE:  # our origin polling: count only
            self.counters[f"request_message_{result}"] += 1
            return
        if msg.command == mavlink.MAV_CMD_DO_SET_GLOBAL_ORIGIN:
            self._next_origin_req_s = 0.0  # whoever set it: ask for the new origin
        sent_s = self._awaiting_ack.get(msg.command)
        if sent_s is None or now - sent_s > ACK_WAIT_S:
            # another sender's command (a GCS's, seen through a router) or a forgery: counted,
            # never one log line each (the fuzz bench forged 7 000)
            self.counters["ack_not_ours"] += 1
            return
        if msg.result != mavlink.MAV_RESULT_IN_PROGRESS:
            del self._awaiting_ack[msg.command]
        cmd = mavlink.enums["MAV_CMD"].get(msg.command)
        self._event("command_ack", f"{cmd.name if cmd else msg.command} {result}")

    _HANDLERS: ClassVar[dict[str, Callable[[MavlinkLink, object, float], None]]] = {
        **dict.fromkeys(IMU_MESSAGES, _on_imu),
        "GPS_RAW_INT": _on_gps,
        "ATTITUDE": _on_attitude,
        "SCALED_PRESSURE": _on_pressure,
        "SYSTEM_TIME": _on_system_time,
        "TIMESYNC": _on_timesync,
        "GPS_GLOBAL_ORIGIN": _on_origin,
        "COMMAND_ACK": _on_ack,
    }
