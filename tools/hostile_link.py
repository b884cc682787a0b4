"""Forged and stray MAVLink against the link, on 127.0.0.1 UDP (issue 13, item 3).

A simulated ArduPilot streams to the link on ``udpin:``; positions are sent back at 20 Hz, a
fixed point 10 m north of the autopilot's origin. Each scenario runs ``--seconds``:

* ``origin``: GPS_GLOBAL_ORIGIN at 0,0 at 50 Hz from the autopilot's own address and a stray
  one; the figure is how far the positions the autopilot decodes (through its real origin) land
  from the point sent.
* ``boot``: RAW_IMU with boot times of 0-1 s at 200 Hz, interleaved with the real ones, from the
  autopilot's own address; the figure is the number of reboots (resets) declared.
* ``stray`` / ``stray-signed``: an unsigned sender on another address floods the port with
  HEARTBEAT and RAW_IMU carrying the autopilot's ids; the figures are the datagrams it receives
  and the positions the autopilot receives (``stray-signed``: autopilot and link signed).

    python tools/hostile_link.py --seconds 20 [--json PATH]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import socket
import tempfile
import time
from pathlib import Path

import numpy as np

from companion.loopback.autopilot import ScaledClock, SimAutopilot, StationarySource, free_udp_port
from companion.mavlink import apgeo
from companion.mavlink._pymavlink import mavlink
from companion.mavlink.link import MavlinkLink
from companion.mavlink.options import LinkOptions
from companion.mavlink.output import AutopilotOutput
from companion.types import ImuSample, NavState

SCENARIOS = ("origin", "boot", "stray", "stray-signed")
KEY = bytes(range(32))


def _packer() -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)  # the autopilot's ids
    mav.robust_parsing = True
    return mav


def _forged(scenario: str, k: int, mav: mavlink.MAVLink, rng: np.random.Generator) -> list[bytes]:
    """The frames one step of the scenario forges."""
    if scenario == "origin":
        return [mavlink.MAVLink_gps_global_origin_message(0, 0, 0, 0).pack(mav)]
    if scenario == "boot":
        t_us = int(rng.integers(0, 1_000_000))
        return [mavlink.MAVLink_raw_imu_message(t_us, 0, 0, -1000, 0, 0, 0, 0, 0, 0).pack(mav)]
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR,
                                           mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3)
    imu = mavlink.MAVLink_raw_imu_message(k * 5000, 0, 0, -1000, 0, 0, 0, 0, 0, 0)
    return [hb.pack(mav), imu.pack(mav)]


def _count_datagrams(sock: socket.socket) -> int:
    n = 0
    while True:
        try:
            sock.recv(65536)
        except BlockingIOError:
            return n
        n += 1


async def _consume(link: MavlinkLink) -> None:
    async for _ in link:
        pass


async def run(scenario: str, seconds: float, seed: int, key_dir: Path) -> dict:
    port = free_udp_port()
    clock = ScaledClock()
    signed = scenario == "stray-signed"
    key_file = key_dir / "mavlink.key"
    key_file.write_text(KEY.hex())
    link = MavlinkLink(LinkOptions(connect=f"udpin:127.0.0.1:{port}",
                                   signing_key_file=str(key_file) if signed else ""),
                       clock=clock)
    await link.start()
    ap = SimAutopilot(StationarySource(seed=seed), "ardupilot", f"udpout:127.0.0.1:{port}",
                      clock=clock, signing_key=KEY if signed else None).start()
    stray = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stray.connect(("127.0.0.1", port))
    stray.setblocking(False)
    rng = np.random.default_rng(seed)
    mav = _packer()
    n_imu = 0
    try:
        while link.origin is None or n_imu < 50:  # streaming, origin known
            n_imu += isinstance(await asyncio.wait_for(link.get(), 10.0), ImuSample)
        o = ap.origin
        truth = apgeo.geodetic_from_ned(o.lat_deg, o.lon_deg, o.height_m, np.array([10, 0, 0]))
        out = AutopilotOutput(link)
        consumer = asyncio.create_task(_consume(link))
        n_vpe0, sent, stray_rx = len(ap.state.vpe), 0, 0
        t_end = time.monotonic() + seconds
        k = 0
        while time.monotonic() < t_end:
            for frame in _forged(scenario, k, mav, rng):
                if scenario in ("origin", "boot"):
                    ap.conn.write(frame)  # from the autopilot's own address
                if scenario != "boot":
                    stray.send(frame)
            if k % 10 == 0:  # 20 Hz at the 5 ms step
                state = NavState(link.clock(), *truth, np.zeros(3), np.array([1.0, 0, 0, 0]),
                                 np.zeros(3), np.zeros(3), np.zeros(3), np.eye(15))
                sent += out.send(state)
            stray_rx += _count_datagrams(stray)
            k += 1
            await asyncio.sleep(0.005)
        await asyncio.sleep(0.3)
        stray_rx += _count_datagrams(stray)
        consumer.cancel()
        vpe = ap.state.vpe[n_vpe0:]
        errors_m = [math.hypot(*apgeo.ned_from_geodetic(*truth, v.lat_deg, v.lon_deg,
                                                         v.height_m)[:2]) for v in vpe]
        c = link.counters
        return {
            "scenario": scenario, "seconds": seconds, "forged_steps": k,
            "positions_sent": sent, "positions_received": len(vpe),
            "max_decoded_error_m": max(errors_m, default=math.nan),
            "max_abs_lat_deg": max((abs(v.lat_deg) for v in vpe), default=math.nan),
            "reboots": c["reboots"], "stray_datagrams": stray_rx,
            "rejected": {r: c[r] for r in sorted(c) if r.startswith(
                ("origin_", "boot_time_", "reboot_held", "ignored_address", "signature_"))},
            "output_rejected": dict(out.rejected),
        }
    finally:
        stray.close()
        await link.close()
        ap.stop()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--scenario", choices=SCENARIOS, action="append")
    p.add_argument("--json", metavar="PATH")
    a = p.parse_args()
    with tempfile.TemporaryDirectory() as key_dir:
        results = [asyncio.run(run(s, a.seconds, a.seed, Path(key_dir)))
                   for s in a.scenario or SCENARIOS]
    for r in results:
        print(f"{r['scenario']:13s} positions {r['positions_received']:4d}/{r['positions_sent']:4d}"
              f"  max decoded error {r['max_decoded_error_m']:8.3f} m"
              f"  |lat| ≤ {r['max_abs_lat_deg']:.4f}°  reboots {r['reboots']}"
              f"  stray datagrams {r['stray_datagrams']}  rejected {r['rejected']}"
              f"  output rejected {r['output_rejected']}")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(results, fh, indent=1)


if __name__ == "__main__":
    main()
