"""The link on real UDP sockets on 127.0.0.1 against the simulated autopilot or a raw peer."""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import os
import socket
import time
import tty
from collections.abc import AsyncIterator, Callable
from dataclasses import replace

import numpy as np
import pytest

from companion.loopback.autopilot import ScaledClock, SimAutopilot, StationarySource
from companion.mavlink._pymavlink import mavlink
from companion.mavlink.decode import AutopilotAttitude, GlobalOrigin
from companion.mavlink.link import LinkClosed, LinkEvent, LinkItem, MavlinkLink
from companion.mavlink.options import LinkOptions
from companion.mavlink.output import AutopilotOutput, ekf_source_set_command
from companion.nav.earth import G0_MPS2
from companion.nav.rotations import euler_to_quat
from companion.types import GnssFix, ImuSample, NavState

pytestmark = pytest.mark.timeout(60)


def run_async(test: Callable) -> Callable:
    """Run an async test in a fresh event loop (no asyncio plugin is installed)."""

    @functools.wraps(test)
    def wrapper(*args, **kwargs):
        return asyncio.run(test(*args, **kwargs))

    return wrapper


async def collect(link: MavlinkLink, done: Callable[[list[LinkItem]], bool],
                  timeout_s: float = 8.0) -> list[LinkItem]:
    """Items until ``done(items)``; fails (not a timing assertion) if it never happens."""
    items: list[LinkItem] = []

    async def run() -> None:
        while not done(items):
            items.append(await link.get())

    try:
        await asyncio.wait_for(run(), timeout_s)
    except TimeoutError:
        kinds = sorted({type(i).__name__ for i in items})
        events = [i for i in items if isinstance(i, LinkEvent)]
        pytest.fail(f"condition not met; got {len(items)} items {kinds}, events {events}, "
                    f"counters {dict(link.counters)}")
    return items


def events(items: list[LinkItem], kind: str) -> list[LinkEvent]:
    return [i for i in items if isinstance(i, LinkEvent) and i.kind == kind]


def count(items: list[LinkItem], cls: type) -> int:
    return sum(isinstance(i, cls) for i in items)


@contextlib.asynccontextmanager
async def linked(port: int, dialect: str = "ardupilot", *, clock: ScaledClock | None = None,
                 seed: int = 7, ap_kw: dict | None = None,
                 **link_kw) -> AsyncIterator[tuple[MavlinkLink, SimAutopilot]]:
    """A started link on ``udpin`` and a simulated autopilot sending to it (``ap_kw`` to
    ``SimAutopilot``, ``link_kw`` to ``LinkOptions``); both closed on the way out."""
    clock = ScaledClock() if clock is None else clock
    link = MavlinkLink(LinkOptions(connect=f"udpin:127.0.0.1:{port}", **link_kw), clock=clock)
    await link.start()
    ap = SimAutopilot(StationarySource(seed=seed), dialect, f"udpout:127.0.0.1:{port}",
                      clock=clock, **(ap_kw or {})).start()
    try:
        yield link, ap
    finally:
        await link.close()
        ap.stop()


@contextlib.asynccontextmanager
async def raw_linked(port: int, encoder: Callable[[object], bytes],
                     **link_kw) -> AsyncIterator[tuple[MavlinkLink, socket.socket]]:
    """A started link on ``udpin`` and a raw socket playing the autopilot (its ids, its
    address), whose HEARTBEAT the link has taken; both closed on the way out."""
    link = MavlinkLink(LinkOptions(connect=f"udpin:127.0.0.1:{port}", **link_kw))
    await link.start()
    peer = _raw_peer(port)
    try:
        peer.send(encoder(_heartbeat()))
        await collect(link, lambda it: bool(events(it, "vehicle")))
        yield link, peer
    finally:
        peer.close()
        await link.close()


@run_async
async def test_ardupilot_streams_decode_and_vpe_round_trip(udp_port):
    async with linked(udp_port, imu_rate_hz=200.0) as (link, ap):
        link.set_health(mavlink.MAV_STATE_ACTIVE)
        items = await collect(link, lambda it: count(it, ImuSample) >= 300
                              and count(it, GnssFix) >= 2 and count(it, GlobalOrigin) >= 1
                              and count(it, AutopilotAttitude) >= 2)
        assert link.imu_source == "RAW_IMU" and events(items, "imu_source")[0].detail == "RAW_IMU"
        imu = [i for i in items if isinstance(i, ImuSample)]
        dts = np.array([s.dt_s for s in imu[1:]])
        np.testing.assert_allclose(dts, 0.005, atol=1e-6)  # 400 Hz source decimated to 200
        accel = np.array([s.accel_mps2 for s in imu])
        # level vehicle: specific force -g on z, quantised to 1 mG
        assert abs(accel[:, 2].mean() + 9.806) < 0.01
        assert np.all(np.abs(accel[:, :2]) < 0.5)  # noise σ 0.06 m/s² (Table 1 PSD at 400 Hz)
        t = np.array([s.t_s for s in imu])
        assert np.all(np.diff(t) > 0)
        fix = next(i for i in items if isinstance(i, GnssFix))
        assert abs(fix.lat_deg - 47.0) < 1e-3 and fix.sigma_h_m == pytest.approx(5.0)
        assert link.autopilot_kind() == "ardupilot"

        out = AutopilotOutput(link)
        o = link.origin
        last_t = imu[-1].t_s
        for k in range(5):
            st = NavState(last_t + 0.05 * k, o.lat_deg + 1e-5, o.lon_deg - 2e-5, o.height_m + 3.0,
                          np.zeros(3), euler_to_quat(0.0, 0.0, 0.5), np.array([0.0, 0.0, 0.5]),
                          np.zeros(3), np.zeros(3), np.diag([1.5**2] * 3 + [1e-4] * 12))
            assert out.send(st)
        await collect(link, lambda it: len(ap.state.vpe) >= 5 and any(
            c == 197 and s == mavlink.MAV_STATE_ACTIVE for _, c, s in ap.state.companion_status))
        vpe = ap.state.vpe[-1]
        assert vpe.lat_deg == pytest.approx(o.lat_deg + 1e-5, abs=1e-9)
        assert vpe.lon_deg == pytest.approx(o.lon_deg - 2e-5, abs=1e-9)
        assert vpe.ned_m[2] == pytest.approx(-3.0, abs=1e-4)
        assert vpe.pos_err_m == pytest.approx(1.5, rel=1e-5)
        assert vpe.euler_rad[2] == pytest.approx(0.5)
        assert link.time_synced  # our TIMESYNC requests were answered
        assert link.counters["bad_data"] == 0


@run_async
async def test_px4_refuses_raw_imu_and_link_falls_back_to_highres(udp_port):
    async with linked(udp_port, "px4") as (link, ap):
        items = await collect(link, lambda it: count(it, ImuSample) >= 50
                              and count(it, GlobalOrigin) == 1)
        assert [e.detail for e in events(items, "stream_refused")] == ["RAW_IMU MAV_RESULT_FAILED"]
        assert link.imu_source == "HIGHRES_IMU"
        assert link.autopilot_kind() == "px4"
        assert ap.state.timesync_replies > 0  # we answered PX4's TIMESYNC requests
        imu = [i for i in items if isinstance(i, ImuSample)]
        assert abs(np.mean([s.accel_mps2[2] for s in imu]) + 9.806) < 0.01  # SI, unquantised
        enc = AutopilotOutput(link).encoder()
        assert enc.encoding == "variance"  # PX4 reads the slots as variances
        assert enc.odometry_frame == mavlink.MAV_FRAME_LOCAL_NED


def _raw_peer(port: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.connect(("127.0.0.1", port))
    return sock


def _heartbeat() -> object:
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR,
                                             mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3)


def _raw_imu(t_s: float, az_mg: int = -1000) -> object:
    return mavlink.MAVLink_raw_imu_message(round(t_s * 1e6), 0, 0, az_mg, 0, 0, 0, 0, 0, 0)


@run_async
async def test_garbage_truncated_and_bad_crc_are_counted_and_survived(udp_port, encoder):
    async with raw_linked(udp_port, encoder) as (link, peer):
        rng = np.random.default_rng(0)
        good = encoder(_raw_imu(1.0))
        bad_crc = bytearray(encoder(_raw_imu(1.001)))
        bad_crc[-1] ^= 0xFF
        peer.send(rng.integers(0, 256, 300, dtype=np.uint8).tobytes())
        peer.send(good[: len(good) // 2])  # truncated
        peer.send(bytes(bad_crc))
        peer.send(b"\xfd" * 40)  # start markers without packets
        # the stream parser may take the next datagrams' bytes for the rest of a broken
        # packet, so keep sending until it has resynchronised
        for k in range(1, 41):
            peer.send(encoder(_raw_imu(2.0 + 0.005 * k)))
        items = await collect(link, lambda it: count(it, ImuSample) >= 10)
        assert link.counters["bad_data"] >= 2
        imu = [i for i in items if isinstance(i, ImuSample)]
        assert all(s.accel_mps2[2] == pytest.approx(-G0_MPS2) for s in imu)


@run_async
async def test_imu_duplicates_out_of_order_and_gaps(udp_port, encoder):
    async with raw_linked(udp_port, encoder, imu_gap_s=0.1) as (link, peer):
        for t_s in (1.000, 1.005, 1.005, 1.003, 1.010, 1.300, 1.305):
            peer.send(encoder(_raw_imu(t_s)))
        items = await collect(link, lambda it: count(it, ImuSample) >= 5)
        dts = [i.dt_s for i in items if isinstance(i, ImuSample)]
        np.testing.assert_allclose(dts, [0.0, 0.005, 0.005, 0.290, 0.005], atol=1e-9)
        assert link.counters["imu_duplicate"] == 1
        assert link.counters["imu_out_of_order"] == 1
        assert link.counters["imu_gaps"] == 1
        assert events(items, "imu_gap")[0].detail == "0.290 s"
        # out-of-range accelerometer: counted, not delivered
        peer.send(encoder(_raw_imu(1.310, az_mg=-20000)))
        peer.send(encoder(_raw_imu(1.315)))
        items = await collect(link, lambda it: count(it, ImuSample) >= 1)
        assert link.counters["imu_accel_out_of_range"] == 1


@run_async
async def test_autopilot_reboot_detected_and_streams_requested_again(udp_port):
    # the simulated reboot is instantaneous: the offset falls by the uptime before it (1.5 s)
    async with linked(udp_port, reboot_threshold_s=0.5) as (link, ap):
        await collect(link, lambda it: count(it, ImuSample) >= 300)
        n_requests = len(ap.state.interval_requests)
        ap.reboot()
        wanted = {mavlink.MAVLINK_MSG_ID_RAW_IMU, mavlink.MAVLINK_MSG_ID_GPS_RAW_INT}

        def asked_again() -> bool:  # the requests reach the autopilot on its own thread
            return wanted <= {r[1] for r in ap.state.interval_requests[n_requests:]}

        # fails (with what it got) unless the reboot is seen and both streams are asked for
        # again; a loaded machine may deliver IMU samples before the autopilot has the requests
        items = await collect(link, lambda it: bool(events(it, "reboot")) and asked_again()
                              and count(it[-1:], ImuSample) == 1)
        assert link.counters["reboots"] == 1
        after = items.index(events(items, "reboot")[0])
        assert count(items[after:], ImuSample) >= 1  # streaming again after the reboot


@run_async
async def test_link_lost_and_restored_with_a_new_autopilot_process(udp_port):
    async with linked(udp_port, timeout_s=0.5) as (link, ap):
        await collect(link, lambda it: count(it, ImuSample) >= 20)
        ap.stop()
        await collect(link, lambda it: bool(events(it, "link_lost")))
        assert not link.connected
        restarted = SimAutopilot(StationarySource(seed=8), "ardupilot",
                                 f"udpout:127.0.0.1:{udp_port}", clock=link.clock).start()
        try:
            await collect(link, lambda it: bool(events(it, "link_restored"))
                          and count(it, ImuSample) >= 20)
            assert link.connected
            assert link.imu_source == "RAW_IMU"
            assert restarted.state.interval_requests  # the new process was asked for its streams
        finally:
            restarted.stop()


@run_async
async def test_tcp_reconnects_after_the_autopilot_restarts(udp_port):
    port = udp_port  # a free port number serves for TCP as well here
    clock = ScaledClock()
    ap = SimAutopilot(StationarySource(), "ardupilot", f"tcpin:127.0.0.1:{port}",
                      clock=clock).start()
    link = MavlinkLink(LinkOptions(connect=f"tcp:127.0.0.1:{port}", reconnect_s=0.2),
                       clock=clock)
    await link.start()
    try:
        await collect(link, lambda it: count(it, ImuSample) >= 20)
        ap.stop()
        await collect(link, lambda it: bool(events(it, "connection_error")))
        ap = SimAutopilot(StationarySource(), "ardupilot", f"tcpin:127.0.0.1:{port}",
                          clock=clock).start()
        items = await collect(link, lambda it: count(it, ImuSample) >= 20)
        assert link.counters["connection_errors"] >= 1
        assert events(items, "reboot") or events(items, "link_restored")
    finally:
        await link.close()
        ap.stop()


@run_async
async def test_px4_gps_raw_int_without_time_is_stamped_on_arrival(udp_port):
    """PX4 (SIH) sends GPS_RAW_INT with time_usec 0: every fix is used, not one then "repeats",
    and it is stamped now, not at the autopilot's boot (issue 11)."""
    async with linked(udp_port, "px4") as (link, _):
        items = await collect(link, lambda it: count(it, GnssFix) >= 4)
        assert link.counters["gnss_repeated"] == 0
        imu_t = np.array([i.t_s for i in items if isinstance(i, ImuSample)])
        fix_t = np.array([i.t_s for i in items if isinstance(i, GnssFix)])
        assert np.all(np.diff(fix_t) >= 0.0)  # each stamped when it came
        assert np.min(np.abs(imu_t - fix_t[-1])) < 1.0  # on the IMU's time axis, not at boot


@run_async
async def test_gnss_lag_dates_each_fix_back_from_its_stamp(udp_port):
    """``gnss_lag_s``: a fix is of that long before its time_usec (ArduPilot stamps it when the
    receiver delivers it). Set mid-stream, the fix interval across the change is the 0.2 s of
    a 5 Hz receiver less the lag, the others 0.2 s: a comparison that the run's own epoch-to-
    boot offset (SYSTEM_TIME's millisecond boot time, up to 2.5 ms) cannot blur."""
    lag_s = 0.0725
    async with linked(udp_port) as (link, _):
        before = await collect(link, lambda it: count(it, GnssFix) >= 4)
        link.options = replace(link.options, gnss_lag_s=lag_s)
        after = await collect(link, lambda it: count(it, GnssFix) >= 4)
    fix_t = np.array([i.t_s for i in before + after if isinstance(i, GnssFix)])
    steps = np.diff(fix_t)
    # the interval across the change (a fix already queued when the option changed is stamped
    # without the lag: the change shows one interval later)
    k = int(np.argmin(steps))
    assert count(before, GnssFix) - 1 <= k <= count(before, GnssFix)
    assert steps[k] == pytest.approx(0.2 - lag_s, abs=0.01)  # the sender jitters by ~2 ms
    assert np.delete(steps, k) == pytest.approx(np.full(len(steps) - 1, 0.2), abs=0.01)


@run_async
async def test_px4_origin_through_set_gps_global_origin(udp_port):
    """PX4 refuses the COMMAND_INT DO_SET_GLOBAL_ORIGIN with result 9 (named, not pymavlink's
    ENUM_END) and takes SET_GPS_GLOBAL_ORIGIN, which the output sends as well."""
    async with linked(udp_port, "px4", ap_kw={"origin_from_gnss": False}) as (link, ap):
        await collect(link, lambda it: count(it, ImuSample) >= 20)
        AutopilotOutput(link).set_origin(GlobalOrigin(47.0, 8.0, 500.0))
        items = await collect(link, lambda it: count(it, GlobalOrigin) == 1
                              and bool(events(it, "command_ack")))
        assert ap.origin == GlobalOrigin(47.0, 8.0, 500.0)
        assert [e.detail for e in events(items, "command_ack")] == \
            ["MAV_CMD_DO_SET_GLOBAL_ORIGIN MAV_RESULT_COMMAND_UNSUPPORTED_MAV_FRAME"]


@run_async
async def test_px4_ekf_source_switch_is_a_param_set_of_ekf2_gps_ctrl(udp_port):
    """PX4 has no EKF source sets (PX4 SIH answers MAV_CMD_SET_EKF_SOURCE_SET with
    UNSUPPORTED, as the simulated PX4 now does): the output sets EKF2_GPS_CTRL instead, an
    INT32 in PX4's bytewise encoding, which the autopilot decodes to the mask sent."""
    async with linked(udp_port, "px4") as (link, ap):
        await collect(link, lambda it: count(it, ImuSample) >= 20)
        out = AutopilotOutput(link)
        out.set_ekf_source_set(2, 0)
        await collect(link, lambda it: "EKF2_GPS_CTRL" in ap.state.params)
        assert ap.state.params == {"EKF2_GPS_CTRL": 0}
        out.set_ekf_source_set(1, 7)
        await collect(link, lambda it: ap.state.params["EKF2_GPS_CTRL"] == 7)
        assert mavlink.MAV_CMD_SET_EKF_SOURCE_SET not in {c for c, _ in ap.state.commands}
        link.send(ekf_source_set_command(2, link.target()))
        items = await collect(link, lambda it: bool(events(it, "command_ack")))
        assert [e.detail for e in events(items, "command_ack")] == \
            ["MAV_CMD_SET_EKF_SOURCE_SET MAV_RESULT_UNSUPPORTED"]


@run_async
async def test_faster_than_real_time_with_a_shared_sim_clock(udp_port):
    async with linked(udp_port, "px4", clock=ScaledClock(speedup=4.0), seed=1) as (link, _):
        items = await collect(link, lambda it: count(it, ImuSample) >= 800)
        imu = [i for i in items if isinstance(i, ImuSample)][200:]
        span_s = imu[-1].t_s - imu[0].t_s
        # companion times follow the autopilot's stamps on the shared sim clock
        assert span_s == pytest.approx(sum(s.dt_s for s in imu[1:]), abs=0.05)
        assert link.time_synced


@run_async
async def test_request_streams_and_close_ends_iteration(udp_port):
    async with linked(udp_port) as (link, ap):
        await collect(link, lambda it: count(it, ImuSample) >= 10)
        n = len(ap.state.interval_requests)
        link.request_streams()
        await collect(link, lambda it: len(ap.state.interval_requests) >= n + 4)

        async def consume() -> int:
            return sum([1 async for _ in link])

        task = asyncio.create_task(consume())
        await asyncio.sleep(0.1)
        await link.close()
        assert await asyncio.wait_for(task, 5.0) > 0  # the async for ended
        with pytest.raises(LinkClosed):
            await link.get()


@run_async
async def test_full_queue_drops_oldest_and_counts(udp_port):
    async with linked(udp_port, queue_size=16) as (link, _):
        await collect(link, lambda it: count(it, ImuSample) >= 1)
        await asyncio.sleep(0.5)  # not consuming: ≈ 100 IMU samples arrive
        assert link.counters["queue_drops"] > 0
        items = await collect(link, lambda it: len(it) >= 16)
        imu_t = [i.t_s for i in items if isinstance(i, ImuSample)]
        assert imu_t == sorted(imu_t)


@run_async
async def test_signed_link(udp_port, tmp_path):
    key = bytes(range(32))
    key_file = tmp_path / "key.hex"
    key_file.write_text(key.hex() + "\n")
    async with linked(udp_port, seed=1, ap_kw={"signing_key": key},
                      signing_key_file=str(key_file)) as (link, ap):
        await collect(link, lambda it: count(it, ImuSample) >= 20
                      and ap.state.received["HEARTBEAT"] >= 1)  # our signed messages accepted
        assert link.counters["bad_data"] == 0


@run_async
async def test_signed_link_rejects_unsigned_autopilot(udp_port, tmp_path):
    key_file = tmp_path / "key.bin"
    key_file.write_bytes(bytes(range(32)))
    link = MavlinkLink(LinkOptions(connect=f"udpin:127.0.0.1:{udp_port}",
                                   signing_key_file=str(key_file)))
    await link.start()
    peer = _raw_peer(udp_port)
    mav_encoder = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    try:
        for k in range(10):
            peer.send(_raw_imu(1.0 + 0.01 * k).pack(mav_encoder))
            peer.send(_heartbeat().pack(mav_encoder))
        await asyncio.sleep(0.5)
        assert not link.connected
        assert link.counters["signature_rejected"] >= 10
    finally:
        peer.close()
        await link.close()


def test_bad_options_raise_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="connection string"):
        LinkOptions(connect="udp-in:1.2.3.4")
    with pytest.raises(ValueError, match="HOST:PORT"):
        LinkOptions(connect="udpin:127.0.0.1:notaport")
    short = tmp_path / "short.key"
    short.write_text("abcd")
    with pytest.raises(ValueError, match="32 raw bytes or 64 hex"):
        MavlinkLink(LinkOptions(connect="udpin:127.0.0.1:14550", signing_key_file=str(short)))


@run_async
async def test_origin_set_by_us_then_every_output_form_reaches_the_autopilot(udp_port):
    async with linked(udp_port, seed=1, ap_kw={"origin_from_gnss": False}) as (link, ap):
        items = await collect(link, lambda it: count(it, ImuSample) >= 20)
        assert link.origin is None and count(items, GlobalOrigin) == 0
        out = AutopilotOutput(link)
        imu_t = [i.t_s for i in items if isinstance(i, ImuSample)][-1]
        state = NavState(imu_t, 47.001, 8.002, 520.0, np.array([3.0, 4.0, 0.0]),
                         euler_to_quat(0.0, 0.0, 0.3), np.array([0.0, 0.0, 0.3]),
                         np.zeros(3), np.zeros(3), np.diag([1.0] * 15))
        assert not out.send(state) and out.rejected == {"no_ekf_origin": 1}
        out.set_origin(GlobalOrigin(47.0, 8.0, 500.0))
        items = await collect(link, lambda it: count(it, GlobalOrigin) == 1)
        assert ap.origin == GlobalOrigin(47.0, 8.0, 500.0)
        assert [e.detail for e in events(items, "command_ack")] == \
            ["MAV_CMD_DO_SET_GLOBAL_ORIGIN MAV_RESULT_ACCEPTED"]
        assert out.send(state)
        for form in ("odometry", "external_position_estimate", "gps_input"):
            other = AutopilotOutput(link, form)
            state.t_s += 0.1
            assert other.send(state), other.rejected
        out.set_ekf_source_set(2, 0)
        out.statustext("companion: GNSS lost, vision aiding")
        out.named_value("nav_sig_m", 1.25)

        def arrived() -> set[str]:
            return {m.get_type() for m in ap.state.messages} | ({"VPE"} if ap.state.vpe else set())

        wanted = {"VPE", "ODOMETRY", "GPS_INPUT", "STATUSTEXT", "NAMED_VALUE_FLOAT"}
        await collect(link, lambda it: wanted <= arrived())
        vpe = ap.state.vpe[0]
        assert (vpe.lat_deg, vpe.lon_deg) == pytest.approx((47.001, 8.002), abs=1e-9)
        commands = {c for c, _ in ap.state.commands}
        assert {mavlink.MAV_CMD_EXTERNAL_POSITION_ESTIMATE, mavlink.MAV_CMD_SET_EKF_SOURCE_SET,
                mavlink.MAV_CMD_DO_SET_GLOBAL_ORIGIN} <= commands
        odo = next(m for m in ap.state.messages if m.get_type() == "ODOMETRY")
        assert odo.frame_id == mavlink.MAV_FRAME_LOCAL_FRD


@run_async
async def test_serial_device_through_a_pseudo_terminal(encoder):
    pytest.importorskip("serial", reason="pyserial (pymavlink's serial backend) not installed")
    master_fd, slave_fd = os.openpty()
    tty.setraw(master_fd)
    tty.setraw(slave_fd)
    link = MavlinkLink(LinkOptions(connect=os.ttyname(slave_fd), baud=115200))
    await link.start()
    try:
        os.write(master_fd, encoder(_heartbeat()))
        for k in range(10):
            os.write(master_fd, encoder(_raw_imu(3.0 + 0.005 * k)))
        items = await collect(link, lambda it: count(it, ImuSample) >= 10)
        assert events(items, "vehicle")
        assert link.imu_source == "RAW_IMU"
        # our HEARTBEAT goes out on the serial line too
        out = await asyncio.to_thread(os.read, master_fd, 4096)
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        assert "HEARTBEAT" in {m.get_type() for m in parser.parse_buffer(out) or []}
    finally:
        await link.close()
        os.close(master_fd)
        os.close(slave_fd)


def test_tcpin_disconnects_are_one_line_each_never_a_traceback(encoder, caplog):
    """A ground station on ``tcpin:`` that keeps dropping (resets) while the service sends:
    pymavlink's connection is not thread-safe, so a send racing the receive once crashed it
    (AttributeError, logged with a traceback at every disconnect)."""
    import struct
    import threading

    port = socket.socket()
    port.bind(("127.0.0.1", 0))
    number = port.getsockname()[1]
    port.close()
    heartbeat = encoder(mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3))
    stop = threading.Event()

    async def main() -> MavlinkLink:
        link = MavlinkLink(LinkOptions(connect=f"tcpin:127.0.0.1:{number}", reconnect_s=0.05))
        await link.start()

        def hammer() -> None:  # the service's output, from another thread
            msg = mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)
            while not stop.is_set():
                link.send(msg)
                time.sleep(0.0005)

        def client() -> None:
            for _ in range(30):
                sock = None
                for _ in range(200):
                    with contextlib.suppress(OSError):
                        sock = socket.create_connection(("127.0.0.1", number), timeout=1.0)
                        break
                    time.sleep(0.02)
                assert sock is not None
                sock.sendall(heartbeat * 3)
                time.sleep(0.05)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
                sock.close()
                time.sleep(0.05)

        sender = threading.Thread(target=hammer, daemon=True)
        sender.start()
        try:
            await asyncio.to_thread(client)
        finally:
            stop.set()
            sender.join()
            await link.close()
        return link

    with caplog.at_level(logging.INFO, logger="companion.mavlink.link"):
        link = asyncio.run(main())
    assert not [r for r in caplog.records if r.exc_info or r.levelno >= logging.ERROR]
    assert link.counters["io_errors"] == 0
    gone = [r for r in caplog.records if "peer_disconnected" in r.getMessage()]
    assert 1 <= len(gone) <= 30
