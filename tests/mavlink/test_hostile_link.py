"""Forged frames with the autopilot's ids, stray senders and unsigned frames (issue 13, item 3),
on real UDP sockets on 127.0.0.1: what the link takes, whom it answers, what it counts."""

from __future__ import annotations

import argparse
import asyncio
import socket
import time
from collections.abc import Callable

import numpy as np
import pytest

from companion.cli import config as config_cli
from companion.loopback.autopilot import ScaledClock, SimAutopilot, StationarySource
from companion.mavlink._pymavlink import mavlink
from companion.mavlink.decode import GlobalOrigin, Rejected
from companion.mavlink.link import MavlinkLink
from companion.mavlink.options import LinkOptions
from companion.mavlink.output import AutopilotOutput, VpeEncoder
from companion.nav.rotations import euler_to_quat
from companion.types import GnssFix, ImuSample, NavState
from tests.mavlink.test_link import (
    _heartbeat,
    _raw_imu,
    _raw_peer,
    collect,
    count,
    events,
    linked,
    raw_linked,
    run_async,
)

pytestmark = pytest.mark.timeout(90)
KEY = bytes(range(32))


async def wait_for(cond: Callable[[], bool], what: str, link: MavlinkLink,
                   timeout_s: float = 8.0) -> None:
    """Poll ``cond`` (the link's counters change on its own thread); fail with the counters."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            pytest.fail(f"{what} never happened; counters {dict(link.counters)}")
        await asyncio.sleep(0.02)


def drain(sock: socket.socket) -> list[bytes]:
    """Every datagram waiting on ``sock``."""
    out = []
    sock.setblocking(False)
    while True:
        try:
            out.append(sock.recv(65536))
        except BlockingIOError:
            return out


def parsed(datagrams: list[bytes]) -> list[object]:
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    return [m for d in datagrams for m in parser.parse_buffer(d) or ()]


def stray_socket(port: int) -> socket.socket:
    """A sender on another address than the autopilot's, aiming at the link's port."""
    return _raw_peer(port)


def _origin(lat_deg: float, lon_deg: float) -> object:
    return mavlink.MAVLink_gps_global_origin_message(round(lat_deg * 1e7), round(lon_deg * 1e7),
                                                     500_000, 0)


def _fix(lat_deg: float, lon_deg: float, t_s: float) -> object:
    return mavlink.MAVLink_gps_raw_int_message(round(t_s * 1e6), 3, round(lat_deg * 1e7),
                                               round(lon_deg * 1e7), 500_000, 120, 180, 0, 0,
                                               12, 0, 2000, 3000, 300, 0, 0)


@run_async
async def test_origin_must_be_plausible_and_a_change_needs_consistent_reports(udp_port, encoder):
    # ap plays the autopilot: every frame below has its ids
    async with raw_linked(udp_port, encoder) as (link, ap):
        ap.send(encoder(_origin(47.0, 8.0)))  # no fix, no solution yet: cannot be judged
        await wait_for(lambda: link.counters["origin_unverified"] == 1, "unverified", link)
        ap.send(encoder(_origin(0.0, 0.0)))
        await wait_for(lambda: link.counters["origin_null_island"] == 1, "0,0 refused", link)
        ap.send(encoder(_fix(47.0005, 8.0003, 1.0)))
        await collect(link, lambda it: count(it, GnssFix) == 1)
        ap.send(encoder(_origin(10.0, 10.0)))  # 4 300 km from the fix
        await wait_for(lambda: link.counters["origin_implausible"] == 1, "far refused", link)
        assert link.origin is None
        ap.send(encoder(_origin(47.0, 8.0)))
        items = await collect(link, lambda it: count(it, GlobalOrigin) == 1)
        held = link.origin
        assert held == next(i for i in items if isinstance(i, GlobalOrigin))
        assert (held.lat_deg, held.lon_deg) == pytest.approx((47.0, 8.0))

        # one report of another (plausible, 22 km away) origin: not taken, and the link asks
        # the autopilot itself at once
        drain(ap)
        ap.send(encoder(_origin(47.2, 8.0)))
        await wait_for(lambda: link.counters["origin_change_unconfirmed"] == 1, "held", link)
        assert link.origin == held

        def requests() -> int:
            return sum(m.get_type() == "COMMAND_LONG"
                       and m.command == mavlink.MAV_CMD_REQUEST_MESSAGE
                       and int(m.param1) == mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN
                       for m in parsed(drain(ap)))

        await wait_for(lambda: requests() > 0, "origin request", link, timeout_s=3.0)
        # the real answer interrupts the run; a forger repeating a new origin must start over,
        # and alternating origins do not make us ask at message rate
        for lat in (47.0, 47.2, 47.2, 47.0, 47.2) + (47.0, 47.2) * 20:
            ap.send(encoder(_origin(lat, 8.0)))
        await wait_for(lambda: link.counters["origin_change_unconfirmed"] == 24, "held", link)
        assert link.origin == held
        assert requests() <= 3
        # a consistent run over more than a second is a real change
        for _ in range(3):
            ap.send(encoder(_origin(47.1, 8.0)))
            await asyncio.sleep(0.6)
        items = await collect(link, lambda it: count(it, GlobalOrigin) == 1)
        assert link.origin.lat_deg == pytest.approx(47.1)


def test_output_never_encodes_a_position_impossibly_far_from_the_origin():
    state = NavState(1.0, 47.0, 8.0, 500.0, np.zeros(3), euler_to_quat(0.0, 0.0, 0.0),
                     np.zeros(3), np.zeros(3), np.zeros(3), np.eye(15))
    with pytest.raises(Rejected, match="far_from_origin"):
        VpeEncoder(GlobalOrigin(0.0, 0.0, 0.0)).encode(state)
    with pytest.raises(Rejected, match="far_from_origin"):
        VpeEncoder(GlobalOrigin(47.0, 8.0, 0.0), max_offset_m=1000.0).encode_odometry(
            NavState(1.0, 47.01, 8.0, 500.0, np.zeros(3), euler_to_quat(0.0, 0.0, 0.0),
                     np.zeros(3), np.zeros(3), np.zeros(3), np.eye(15)))
    msg = VpeEncoder(GlobalOrigin(46.9, 8.0, 0.0)).encode(state)  # 11 km: fine
    assert msg.x == pytest.approx(0.1 * 111_318.8, rel=1e-4)


class _Stepper:
    """Boot-time stamps that advance with the wall clock (as a running autopilot's do)."""

    def __init__(self, boot0_s: float) -> None:
        self.boot0_s, self.t0 = boot0_s, time.monotonic()

    def now(self) -> float:
        return self.boot0_s + time.monotonic() - self.t0


async def _stream(ap: socket.socket, encoder, duration_s: float, real: _Stepper | None,
                  forged: _Stepper | None) -> int:
    """RAW_IMU at ≈ 200 Hz on ``real``'s timeline, each followed by a forged one on
    ``forged``'s, a HEARTBEAT every 0.25 s; returns the number of forged frames sent."""
    end = time.monotonic() + duration_s
    next_hb, n_forged = 0.0, 0
    while time.monotonic() < end:
        if time.monotonic() >= next_hb:
            next_hb = time.monotonic() + 0.25
            ap.send(encoder(_heartbeat()))
        if real is not None:
            ap.send(encoder(_raw_imu(real.now())))
        if forged is not None:
            ap.send(encoder(_raw_imu(forged.now())))
            n_forged += 1
        await asyncio.sleep(0.005)
    return n_forged


@run_async
async def test_forged_low_boot_times_cause_no_reboot_storm_a_real_reboot_is_seen_once(
        udp_port, encoder):
    async with raw_linked(udp_port, encoder, reboot_holdoff_s=60.0,
                          imu_gap_s=10.0) as (link, ap):
        real = _Stepper(100.0)
        # forged stamps at message rate, interleaved with the real ones: both a consistent
        # forged timeline (0.5 s onwards) and single stray low stamps
        n_forged = await _stream(ap, encoder, 1.5, real, _Stepper(0.5))
        for t_s in (0.0, 3.0, 50.0):
            ap.send(encoder(_raw_imu(t_s)))
            ap.send(encoder(_raw_imu(real.now())))
        await wait_for(lambda: link.counters["boot_time_low"] >= n_forged + 3, "rejections",
                       link)
        assert link.counters["reboots"] == 0
        # a forged stamp ahead of the timeline would make every real one look low: refused
        ap.send(encoder(_raw_imu(real.now() + 1000.0)))
        await _stream(ap, encoder, 0.3, real, None)
        await wait_for(lambda: link.counters["boot_time_jump"] == 1, "jump refused", link)
        assert link.counters["reboots"] == 0

        # the autopilot really reboots: its old timeline stops, a new one starts low
        await _stream(ap, encoder, 2.0, _Stepper(0.2), None)
        await wait_for(lambda: link.counters["reboots"] == 1, "reboot", link)
        items = await collect(link, lambda it: count(it, ImuSample) >= 20)
        assert len(events(items, "reboot")) <= 1
        # and once more at once: held off (a real boot takes seconds), not a second reset
        await _stream(ap, encoder, 1.5, _Stepper(0.1), None)
        await wait_for(lambda: link.counters["reboot_held_off"] >= 1, "hold-off", link)
        assert link.counters["reboots"] == 1


@run_async
async def test_forged_fixes_stamped_ahead_or_unstamped_are_refused_real_ones_pass(
        udp_port, encoder):
    """Fixes far from the vehicle with a random stamp (``tools/fuzz.py``'s forgeries) were taken
    as "now" and set off a spoofing suspicion per burst; real fixes keep coming through."""
    async with raw_linked(udp_port, encoder, imu_gap_s=10.0) as (link, ap):
        real = _Stepper(100.0)
        await _stream(ap, encoder, 0.3, real, None)  # the boot timeline, mapped on arrival
        fixes: list[GnssFix] = []
        for k in range(10):
            ap.send(encoder(_fix(47.2, 8.5, real.now() - 0.1)))
            ap.send(encoder(_fix(47.3, 8.6, real.now() + 1000.0 * (k + 1))))
            ap.send(encoder(_fix(47.3, 8.6, 0.0)))
            fixes += [it for it in await collect(link, lambda it: count(it, GnssFix) >= 1,
                                                 timeout_s=2.0) if isinstance(it, GnssFix)]
            await _stream(ap, encoder, 0.05, real, None)
        await wait_for(lambda: link.counters["gnss_time_missing"] == 10, "unstamped", link)
        assert link.counters["gnss_time_ahead"] == 10
        assert len(fixes) == 10
        assert all(abs(f.lat_deg - 47.2) < 1e-6 for f in fixes)  # not one forgery


@run_async
async def test_an_ack_for_a_command_we_never_sent_is_counted_not_logged(udp_port, encoder):
    """The fuzz bench's forged COMMAND_ACKs each made an info log line and an event (7 442)."""
    async with raw_linked(udp_port, encoder) as (link, ap):
        for _ in range(50):
            ap.send(encoder(mavlink.MAVLink_command_ack_message(
                mavlink.MAV_CMD_SET_EKF_SOURCE_SET, mavlink.MAV_RESULT_ACCEPTED)))
        await wait_for(lambda: link.counters["ack_not_ours"] == 50, "counted", link)
        link.send(link._command_long(mavlink.MAV_CMD_SET_EKF_SOURCE_SET, 2))
        ap.send(encoder(mavlink.MAVLink_command_ack_message(
            mavlink.MAV_CMD_SET_EKF_SOURCE_SET, mavlink.MAV_RESULT_ACCEPTED)))
        items = await collect(link, lambda it: bool(events(it, "command_ack")))
        assert [e.detail for e in events(items, "command_ack")] == \
            ["MAV_CMD_SET_EKF_SOURCE_SET MAV_RESULT_ACCEPTED"]


def _vpe_state(link: MavlinkLink, t_s: float) -> NavState:
    o = link.origin
    return NavState(t_s, o.lat_deg + 1e-5, o.lon_deg, o.height_m, np.zeros(3),
                    euler_to_quat(0.0, 0.0, 0.0), np.zeros(3), np.zeros(3), np.zeros(3),
                    np.eye(15))


async def _stray_attack(link: MavlinkLink, ap: SimAutopilot, stray: socket.socket,
                        stray_encoder, n_outputs: int) -> list[bytes]:
    """While the stray sender floods the port with frames carrying the autopilot's ids, send
    ``n_outputs`` positions; returns what the stray socket received."""
    out = AutopilotOutput(link)
    t_s = link.clock()
    for k in range(n_outputs):
        for msg in (_heartbeat(), _raw_imu(0.001 * k), _origin(0.0, 0.0)):
            stray.send(stray_encoder(msg))
        assert out.send(_vpe_state(link, t_s + 0.02 * k))
        await asyncio.sleep(0.01)
    await wait_for(lambda: len(ap.state.vpe) >= n_outputs, "positions at the autopilot", link)
    await asyncio.sleep(0.3)
    return drain(stray)


@run_async
async def test_udpin_answers_only_the_autopilot_address_never_a_stray_sender(udp_port, encoder):
    async with linked(udp_port, seed=2) as (link, ap):
        await collect(link, lambda it: count(it, GlobalOrigin) == 1
                      and count(it, ImuSample) >= 20)
        held = link.origin
        recorded: list[bytes] = []
        link.raw_tap = lambda data, t_s, rx: rx and recorded.append(bytes(data))
        stray = stray_socket(udp_port)
        try:
            got = await _stray_attack(link, ap, stray, encoder, 100)
            assert got == []  # not a datagram: no position, heartbeat or TIMESYNC
            assert len(ap.state.vpe) == 100
            assert link.counters["ignored_address"] >= 300
            assert link.origin == held and link.counters["reboots"] == 0
            # the recorder got the autopilot's frames only: a replay cannot take the stray's
            origins = [m for m in parsed(recorded) if m.get_type() == "GPS_GLOBAL_ORIGIN"]
            assert recorded and all(m.latitude != 0 for m in origins)
        finally:
            stray.close()


@run_async
async def test_udpin_relocks_only_when_the_autopilot_address_falls_silent(udp_port, encoder):
    link = MavlinkLink(LinkOptions(connect=f"udpin:127.0.0.1:{udp_port}", timeout_s=0.5))
    await link.start()
    first, second = _raw_peer(udp_port), _raw_peer(udp_port)
    try:
        first.send(encoder(_heartbeat()))
        items = await collect(link, lambda it: bool(events(it, "peer_locked")))
        assert events(items, "peer_locked")[0].detail.endswith(str(first.getsockname()[1]))
        for _ in range(3):  # the locked address is alive: another one is not heard
            second.send(encoder(_heartbeat()))
            first.send(encoder(_heartbeat()))
        await wait_for(lambda: link.counters["ignored_address"] >= 3, "ignored", link)
        await asyncio.sleep(0.8)  # the first address falls silent for longer than timeout_s
        drain(first), drain(second)
        second.send(encoder(_heartbeat()))
        await wait_for(lambda: link.counters["ignored_address"] >= 4, "one is not enough", link)
        second.send(encoder(_heartbeat()))
        items = await collect(link, lambda it: bool(events(it, "peer_locked")))
        assert events(items, "peer_locked")[0].detail.endswith(str(second.getsockname()[1]))
        drain(first)  # what was sent before the re-lock
        await asyncio.sleep(1.2)  # a HEARTBEAT of ours is due every second
        assert drain(second) and not drain(first)
    finally:
        first.close()
        second.close()
        await link.close()


@run_async
async def test_signed_link_drops_unsigned_frames_and_never_answers_their_sender(
        udp_port, tmp_path, encoder):
    key_file = tmp_path / "key.hex"
    key_file.write_text(KEY.hex())
    # the unsigned sender comes first: it must not become the peer
    stray = stray_socket(udp_port)
    clock = ScaledClock()
    link = MavlinkLink(LinkOptions(connect=f"udpin:127.0.0.1:{udp_port}",
                                   signing_key_file=str(key_file)), clock=clock)
    await link.start()
    ap = None
    try:
        for k in range(10):
            stray.send(encoder(_heartbeat()))
            stray.send(encoder(_raw_imu(1.0 + 0.01 * k)))
        await wait_for(lambda: link.counters["signature_rejected"] >= 20, "dropped", link)
        assert not link.connected
        ap = SimAutopilot(StationarySource(seed=3), "ardupilot", f"udpout:127.0.0.1:{udp_port}",
                          clock=clock, signing_key=KEY).start()
        await collect(link, lambda it: count(it, GlobalOrigin) == 1 and count(it, ImuSample) >= 20)
        n_before = link.counters["signature_rejected"]
        got = await _stray_attack(link, ap, stray, encoder, 50)
        assert got == []
        assert link.counters["signature_rejected"] >= n_before + 150
        assert link.counters["reboots"] == 0
        assert link.origin.lat_deg == pytest.approx(47.0, abs=0.01)
        assert link.counters["bad_data"] == 0
    finally:
        stray.close()
        if ap is not None:
            ap.stop()
        await link.close()


@pytest.mark.parametrize("content", [None, b"abcd", bytes(31)])
def test_config_check_refuses_a_missing_or_short_signing_key(tmp_path, capsys, content):
    key = tmp_path / "key.bin"
    if content is not None:
        key.write_bytes(content)
    cfg = tmp_path / "companion.toml"
    cfg.write_text(f'[link]\nsigning_key_file = "{key}"\n')
    check = argparse.Namespace(print_default=False, check=str(cfg))
    assert config_cli.handler(check) == 2  # what ``companion config --check`` returns
    assert "link.signing_key_file" in capsys.readouterr().err
    key.write_bytes(KEY)
    assert config_cli.handler(check) == 0


@run_async
async def test_without_gnss_an_origin_is_judged_against_our_solution(udp_port, encoder):
    async with raw_linked(udp_port, encoder, origin_max_distance_m=5000.0) as (link, ap):
        link.set_position_hint(47.1, 8.0)  # the service's solution, no GNSS on the link
        ap.send(encoder(_origin(47.0, 8.0)))  # 11 km: beyond the configured 5 km
        await wait_for(lambda: link.counters["origin_implausible"] == 1, "refused", link)
        link.set_position_hint(47.02, 8.0)
        ap.send(encoder(_origin(47.0, 8.0)))
        await collect(link, lambda it: count(it, GlobalOrigin) == 1)
        assert link.origin.lat_deg == pytest.approx(47.0)
