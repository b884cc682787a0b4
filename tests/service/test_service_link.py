"""The service against link trouble, over real UDP on 127.0.0.1: drop and reconnect, autopilot
reboot, and a clean SIGTERM shutdown of a ``companion run`` process."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest

from companion.loopback.autopilot import ScaledClock, SimAutopilot, StationarySource
from companion.loopback.flight import free_udp_port
from companion.service.config import ServiceConfig
from companion.service.service import Service

pytestmark = pytest.mark.timeout(90)
REPO = Path(__file__).resolve().parents[2]
LAT, LON = 47.02, -99.15


class UdpRelay:
    """Forwards datagrams between an autopilot and the service; ``cut`` drops them all."""

    def __init__(self, service_port: int) -> None:
        self.to_autopilot = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.to_autopilot.bind(("127.0.0.1", 0))
        self.port = self.to_autopilot.getsockname()[1]
        self.to_service = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.service_addr = ("127.0.0.1", service_port)
        self.autopilot_addr: tuple[str, int] | None = None
        self.cut = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        socks = [self.to_autopilot, self.to_service]
        while not self._stop.is_set():
            ready, _, _ = select.select(socks, [], [], 0.05)
            for s in ready:
                data, addr = s.recvfrom(65536)
                if self.cut.is_set():
                    continue
                if s is self.to_autopilot:
                    self.autopilot_addr = addr
                    self.to_service.sendto(data, self.service_addr)
                elif self.autopilot_addr is not None:
                    self.to_autopilot.sendto(data, self.autopilot_addr)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.to_autopilot.close()
        self.to_service.close()


def config(port: int) -> ServiceConfig:
    cfg = ServiceConfig()
    return replace(cfg, link=replace(cfg.link, connect=f"udpin:127.0.0.1:{port}", timeout_s=2.0,
                                     imu_rate_hz=100.0),
                   logging=replace(cfg.logging, status_s=1e9))


async def wait_for(predicate, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        await asyncio.sleep(0.05)
    return False


def test_link_drop_and_reconnect():
    async def main() -> None:
        clock = ScaledClock(2.0)
        port = free_udp_port()
        service = Service(config(port), clock=clock)
        task = asyncio.create_task(service.run())
        relay = UdpRelay(port)
        autopilot = SimAutopilot(StationarySource(LAT, LON, imu_rate_hz=100.0),
                                 connect=f"udpout:127.0.0.1:{relay.port}", clock=clock).start()
        try:
            assert await wait_for(lambda: len(autopilot.state.vpe) > 20, 20.0)
            relay.cut.set()
            assert await wait_for(lambda: service.counters["link_link_lost"] >= 1, 10.0)
            await asyncio.sleep(0.5)
            n_before = len(autopilot.state.vpe)
            relay.cut.clear()
            assert await wait_for(lambda: service.counters["link_link_restored"] >= 1, 10.0)
            assert await wait_for(lambda: len(autopilot.state.vpe) > n_before + 20, 20.0)
            last = autopilot.state.vpe[-1]
            assert abs(last.lat_deg - LAT) < 3e-4 and abs(last.lon_deg - LON) < 4e-4
            assert not task.done()
        finally:
            service.request_stop()
            await task
            autopilot.stop()
            relay.close()

    asyncio.run(main())


async def service_and_autopilot(
    speedup: float, dialect: str = "ardupilot", imu_rate_hz: float = 100.0,
) -> tuple[ScaledClock, Service, asyncio.Task, SimAutopilot]:
    """A running service, then (0.2 s later) a simulated autopilot at rest sending to it."""
    clock = ScaledClock(speedup)
    port = free_udp_port()
    service = Service(config(port), clock=clock)
    task = asyncio.create_task(service.run())
    await asyncio.sleep(0.2)
    autopilot = SimAutopilot(StationarySource(LAT, LON, imu_rate_hz=imu_rate_hz), dialect,
                             connect=f"udpout:127.0.0.1:{port}", clock=clock).start()
    return clock, service, task, autopilot


def test_px4_on_the_ground_starts_within_10_s():
    """PX4 SITL SIH at rest on the ground (GPS_RAW_INT time_usec 0, HIGHRES_IMU, TIMESYNC
    requests): the service navigates and sends VISION_POSITION_ESTIMATE within 10 s (issue 11)."""
    async def main() -> None:
        clock, service, task, autopilot = await service_and_autopilot(2.0, "px4", 250.0)
        t0_s = clock.now()  # the autopilot has just started
        try:
            assert await wait_for(lambda: len(autopilot.state.vpe) > 0, 30.0), \
                service.pipeline.status
            assert autopilot.state.vpe[0].recv_t_s - t0_s < 10.0
            assert service.pipeline.started_how in ("static", "gnss+attitude")
            assert abs(autopilot.state.vpe[-1].lat_deg - LAT) < 3e-4
        finally:
            service.request_stop()
            await task
            autopilot.stop()

    asyncio.run(main())


def test_autopilot_reboot_reinitialises_with_reset_counter():
    async def main() -> None:
        _, service, task, autopilot = await service_and_autopilot(4.0)
        try:
            assert await wait_for(lambda: len(autopilot.state.vpe) > 40, 20.0)
            counter_before = autopilot.state.vpe[-1].reset_counter
            autopilot.reboot()
            assert await wait_for(lambda: service.counters["link_reboot"] >= 1, 10.0)
            assert service.pipeline.reset_counter >= 1
            n = len(autopilot.state.vpe)
            # streams re-requested, origin re-established, navigation resumed
            assert await wait_for(lambda: len(autopilot.state.vpe) > n + 20, 30.0)
            after = autopilot.state.vpe[-1]
            assert after.reset_counter != counter_before
            assert abs(after.lat_deg - LAT) < 3e-4
        finally:
            service.request_stop()
            await task
            autopilot.stop()

    asyncio.run(main())


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_signal_clean_shutdown_of_companion_run(tmp_path, sig):
    """SIGTERM (systemd) and SIGHUP (a closed terminal) both stop cleanly: exit 0, the signal
    named, the stop line with the counters."""
    port = free_udp_port()
    cfg = tmp_path / "c.toml"
    cfg.write_text('[logging]\nformat = "json"\nstatus_s = 1.0\n')
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp_path / "notify.sock"))
    notify.setblocking(False)
    env = dict(os.environ, PYTHONPATH=str(REPO), NOTIFY_SOCKET=str(tmp_path / "notify.sock"))
    proc = subprocess.Popen(
        [sys.executable, "-m", "companion", "run", "--config", str(cfg),
         "--connect", f"udpin:127.0.0.1:{port}", "--camera", "none"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    autopilot = None
    try:
        time.sleep(1.0)
        autopilot = SimAutopilot(StationarySource(LAT, LON, imu_rate_hz=100.0),
                                 connect=f"udpout:127.0.0.1:{port}").start()
        deadline = time.monotonic() + 30.0
        while len(autopilot.state.vpe) < 10 and time.monotonic() < deadline:
            assert proc.poll() is None, proc.stderr.read()
            time.sleep(0.1)
        assert len(autopilot.state.vpe) >= 10
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=15.0)
    finally:
        if proc.poll() is None:
            proc.kill()
        if autopilot is not None:
            autopilot.stop()
    assert proc.returncode == 0, err
    events = []
    for line in err.splitlines():
        with contextlib.suppress(json.JSONDecodeError):
            events.append(json.loads(line))
    names = [e.get("event") for e in events]
    assert "service_start" in names and "service_stop" in names
    assert {"event": "stop_requested", "signal": sig.name}.items() <= events[
        names.index("stop_requested")].items()
    stop = next(e for e in events if e.get("event") == "service_stop")
    assert stop["vpe_sent"] >= 10
    # systemd notifications (Type=notify unit): ready at start, stopping at shutdown
    messages = []
    with contextlib.suppress(BlockingIOError):
        while True:
            messages.append(notify.recv(4096).decode())
    notify.close()
    assert any("READY=1" in m for m in messages)
    assert any("STOPPING=1" in m for m in messages)
