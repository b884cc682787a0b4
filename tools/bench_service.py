#!/usr/bin/env python3
"""Service benchmark: IMU-to-output latency, CPU share, and the IMU message-rate ceiling.

The service (the same ``Service`` as ``companion run``, camera none) runs in its own process on
the real monotonic clock, fed over UDP on 127.0.0.1 by the simulated ArduPilot flying the
loopback racetrack (RAW_IMU at the rate under test, GPS_RAW_INT 5 Hz, ATTITUDE 10 Hz).

* latency: for every VISION_POSITION_ESTIMATE, the time from the timestamp of the newest IMU
  sample it includes (the autopilot's stamp mapped onto our clock, which is never later than
  the message's arrival) to the moment the VPE is handed to the socket: an upper bound of
  arrival -> send, measured inside the service process;
* CPU: process CPU time (all threads, user + system) over wall time of the service process,
  after a warm-up, in % of one core;
* ceiling: the highest IMU rate of a doubling series at which the service still receives
  >= 98 % of the messages, drops none from its queue and keeps its output rate.

The machine is shared: figures are noisy, and the table says the load average.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import multiprocessing
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from companion.loopback.autopilot import ScaledClock, SimAutopilot
from companion.loopback.flight import FreshGnssSource, LoopbackPlan, free_udp_port, sensor_data
from companion.nav.params import NavParams
from companion.service.config import ServiceConfig
from companion.service.service import Service, ServiceObserver
from companion.types import NavState

WARMUP_S = 4.0


class LatencyProbe(ServiceObserver):
    def __init__(self) -> None:
        self.latency_s: list[float] = []
        self.start_s = math.inf

    def output(self, state: NavState, sent: bool) -> None:
        now = time.monotonic()
        if sent and now >= self.start_s:
            self.latency_s.append(now - state.t_s)


def _service_process(port: int, rate_hz: float, run_s: float, out) -> None:
    """Child: run the service for ``run_s`` and report latency, CPU and counters."""
    cfg = ServiceConfig()
    cfg = replace(cfg, link=replace(cfg.link, connect=f"udpin:127.0.0.1:{port}",
                                    imu_rate_hz=rate_hz),
                  logging=replace(cfg.logging, status_s=1e9))
    probe = LatencyProbe()
    service = Service(cfg, observer=probe)

    async def main() -> dict:
        task = asyncio.create_task(service.run())
        await asyncio.sleep(WARMUP_S)
        probe.start_s = time.monotonic()
        cpu0, wall0 = os.times(), time.monotonic()
        rx0 = service.link.counters["rx_RAW_IMU"]
        vpe0 = service.output.sent
        await asyncio.sleep(run_s - WARMUP_S)
        cpu1, wall1 = os.times(), time.monotonic()
        rx1 = service.link.counters["rx_RAW_IMU"]
        vpe1 = service.output.sent
        service.request_stop()
        await task
        wall = wall1 - wall0
        return {
            "cpu_pct": 100.0 * ((cpu1.user - cpu0.user) + (cpu1.system - cpu0.system)) / wall,
            "imu_rx_hz": (rx1 - rx0) / wall,
            "vpe_hz": (vpe1 - vpe0) / wall,
            "queue_drops": service.link.counters["queue_drops"],
            "navigating": service.pipeline.status == "navigating",
            "latency_s": probe.latency_s,
        }

    out.send(asyncio.run(main()))


def measure(rate_hz: float, run_s: float) -> dict:
    """One run at ``rate_hz``: the autopilot here, the service in a child process."""
    plan = LoopbackPlan(duration_s=run_s + 10.0, imu_rate_hz=rate_hz, camera=False,
                        denied=False, spoof=False)
    data = sensor_data(plan, NavParams())
    port = free_udp_port()
    ctx = multiprocessing.get_context("fork")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_service_process, args=(port, rate_hz, run_s, child))
    proc.start()
    time.sleep(0.5)
    autopilot = SimAutopilot(FreshGnssSource(data, plan.duration_s), "ardupilot",
                             f"udpout:127.0.0.1:{port}",
                             # on the machine's monotonic clock, like the service's (to < 1 us)
                             ScaledClock(1.0, start_s=time.monotonic())).start()
    started_s = time.monotonic()
    try:
        result = parent.recv() if parent.poll(run_s + 30.0) else {}
        elapsed_s = time.monotonic() - started_s
    finally:
        autopilot.stop()
        proc.join(10.0)
    # what the simulated autopilot managed to send (it shares this process's interpreter)
    result["tx_hz"] = autopilot.state.sent["RAW_IMU"] / max(elapsed_s, 1e-9)
    lat = np.array(result.pop("latency_s", [])) * 1e3
    result.update(rate_hz=rate_hz, vpe_measured=len(lat),
                  latency_median_ms=float(np.median(lat)) if len(lat) else math.nan,
                  latency_p99_ms=float(np.percentile(lat, 99)) if len(lat) else math.nan)
    return result


def keeps_up(r: dict) -> bool:
    return (r.get("navigating", False) and r["queue_drops"] == 0
            and r["imu_rx_hz"] >= 0.98 * r["rate_hz"] and r["vpe_hz"] >= 0.95 * 20.0)


def sender_limited(r: dict) -> bool:
    """The simulated autopilot, not the service, fell short of the rate."""
    return r["tx_hz"] < 0.98 * r["rate_hz"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", metavar="PATH")
    parser.add_argument("--run-s", type=float, default=12.0, help="seconds per run")
    parser.add_argument("--max-rate", type=float, default=6400.0)
    args = parser.parse_args()
    runs = {}
    for rate in (200.0, 400.0):
        runs[rate] = measure(rate, args.run_s)
    ceiling = 400.0 if keeps_up(runs[400.0]) else (200.0 if keeps_up(runs[200.0]) else 0.0)
    rate = 800.0
    while ceiling >= rate / 2 and rate <= args.max_rate:
        runs[rate] = measure(rate, args.run_s)
        if not keeps_up(runs[rate]):
            break
        ceiling = rate
        rate *= 2
    load = os.getloadavg()[0]
    print(f"service benchmark (camera none; load average {load:.1f} on {os.cpu_count()} cores:"
          " shared machine, noisy)")
    print(f"{'IMU Hz':>8} {'tx Hz':>8} {'rx Hz':>8} {'VPE Hz':>7} {'CPU %':>6} {'lat med ms':>10} "
          f"{'lat p99 ms':>10} {'drops':>6} keeps up")
    for r in runs.values():
        verdict = "yes" if keeps_up(r) else ("no (sender-limited)" if sender_limited(r) else "no")
        print(f"{r['rate_hz']:8.0f} {r['tx_hz']:8.0f} {r['imu_rx_hz']:8.0f} {r['vpe_hz']:7.1f} "
              f"{r['cpu_pct']:6.1f} {r['latency_median_ms']:10.2f} {r['latency_p99_ms']:10.2f} "
              f"{r['queue_drops']:6d} {verdict}")
    last = list(runs.values())[-1]
    if keeps_up(last):
        bound = " (at least: --max-rate reached)"
    elif sender_limited(last):
        bound = " (at least: the simulated sender fell short)"
    else:
        bound = ""
    print(f"IMU message-rate ceiling: {ceiling:.0f} Hz (doubling series){bound}")
    summary = {
        "latency_median_ms_200hz": runs[200.0]["latency_median_ms"],
        "latency_p99_ms_200hz": runs[200.0]["latency_p99_ms"],
        "cpu_pct_200hz": runs[200.0]["cpu_pct"],
        "cpu_pct_400hz": runs[400.0]["cpu_pct"],
        "imu_rate_ceiling_hz": ceiling,
        "ceiling_sender_limited": sender_limited(list(runs.values())[-1]),
        "load_average": load,
        "runs": list(runs.values()),
    }
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
