"""An independent MAVLink implementation (C++ MAVSDK via the ``mavsdk`` 4.x native binding)
acting as the autopilot decodes our HEARTBEAT and VISION_POSITION_ESTIMATE."""

from __future__ import annotations

import asyncio
import json
import threading
import time

import numpy as np
import pytest

from companion.mavlink._pymavlink import mavlink
from companion.mavlink.decode import GlobalOrigin
from companion.mavlink.link import MavlinkLink
from companion.mavlink.options import LinkOptions
from companion.mavlink.output import VpeEncoder, ardupilot_errors
from companion.types import NavState

mavsdk = pytest.importorskip("mavsdk", reason="mavsdk (C++ MAVSDK binding) not installed")
from mavsdk.plugins.mavlink_direct import MavlinkDirect  # noqa: E402

pytestmark = pytest.mark.timeout(60)
ORIGIN = GlobalOrigin(-35.3632621, 149.1652374, 584.0)


def _wait(cond, timeout_s: float = 10.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.05)
    return False


def test_mavsdk_autopilot_decodes_heartbeat_and_vpe(udp_port):
    config = mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.AUTOPILOT)
    sdk = mavsdk.Mavsdk(config)
    assert sdk.add_any_connection(f"udpin://127.0.0.1:{udp_port}") == \
        mavsdk.ConnectionResult.SUCCESS
    received: list[tuple[str, int, dict]] = []
    lock = threading.Lock()

    def on_message(msg, _user_data) -> None:
        with lock:
            received.append((msg.message_name, msg.component_id, json.loads(msg.fields_json)))

    async def run() -> None:
        link = MavlinkLink(LinkOptions(connect=f"udpout:127.0.0.1:{udp_port}", system_id=1))
        await link.start()
        try:
            link.set_health(mavlink.MAV_STATE_CRITICAL)
            assert await asyncio.to_thread(_wait, lambda: sdk.system_count() > 0)
            system = sdk.get_systems()[0]
            assert 197 in system.component_ids()
            direct = MavlinkDirect(system)
            direct.subscribe_message("", on_message)
            enc = VpeEncoder(ORIGIN, "ardupilot")
            cov = np.diag([2.0**2] * 3 + [0.01] * 3 + [0.0025] * 3 + [1e-6] * 6)
            for k in range(10):
                state = NavState(100.0 + 0.05 * k, ORIGIN.lat_deg + 1e-4, ORIGIN.lon_deg,
                                 ORIGIN.height_m + 10.0, np.zeros(3), np.array([1.0, 0, 0, 0]),
                                 np.array([0.0, 0.0, 0.25]), np.zeros(3), np.zeros(3), cov)
                link.send(enc.encode(state))
                await asyncio.sleep(0.05)

            def have_both() -> bool:
                with lock:
                    names = {n for n, _, _ in received}
                return {"HEARTBEAT", "VISION_POSITION_ESTIMATE"} <= names

            assert await asyncio.to_thread(_wait, have_both)
        finally:
            await link.close()

    try:
        asyncio.run(run())
    finally:
        sdk.destroy()
    with lock:
        hb = [f for n, c, f in received if n == "HEARTBEAT" and c == 197]
        vpe = [f for n, c, f in received if n == "VISION_POSITION_ESTIMATE"]
    assert hb[-1]["type"] == mavlink.MAV_TYPE_ONBOARD_CONTROLLER
    assert hb[-1]["autopilot"] == mavlink.MAV_AUTOPILOT_INVALID
    assert hb[-1]["system_status"] == mavlink.MAV_STATE_CRITICAL
    v = vpe[0]
    assert v["usec"] == 100_000_000
    assert v["x"] == pytest.approx(1e-4 * 1e7 * 0.011131884502, rel=1e-5)  # ArduPilot's metres
    assert v["y"] == pytest.approx(0.0, abs=1e-6)
    assert v["z"] == pytest.approx(-10.0, abs=1e-4)
    assert v["yaw"] == pytest.approx(0.25)
    assert ardupilot_errors(v["covariance"])[0] == pytest.approx(2.0, rel=1e-5)
    assert v["reset_counter"] == 0
