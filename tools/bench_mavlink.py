"""MAVLink link figures against the simulated autopilot on 127.0.0.1 UDP.

For each dialect: IMU samples delivered per second, time-mapping error of ImuSample.t_s
against the sample's stamp on the shared clock, queue drops, process CPU per delivered IMU
sample (link + simulated autopilot + event loop), the link I/O thread's share of one core,
and the VPE encode rate. Prints a table;
``--json PATH`` writes the figures. Timings are noisy on a shared machine.

    python tools/bench_mavlink.py --seconds 5 --imu-rate 400 --speedup 1
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import threading
import time

import numpy as np

from companion.loopback.autopilot import ScaledClock, SimAutopilot, StationarySource, free_udp_port
from companion.mavlink.decode import GlobalOrigin
from companion.mavlink.link import MavlinkLink
from companion.mavlink.options import LinkOptions
from companion.mavlink.output import VpeEncoder
from companion.types import ImuSample, NavState


def _thread_cpu_s(thread: threading.Thread) -> float:
    """CPU time (user + system) of one thread from /proc (Linux), 0 where unavailable."""
    try:
        with open(f"/proc/self/task/{thread.native_id}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class _StampedLink(MavlinkLink):
    """Hands out (ImuSample, autopilot stamp) pairs: the stamp read in the I/O thread."""

    def _emit(self, item: object) -> None:
        if isinstance(item, ImuSample):
            item = (item, self._last_imu_boot_s)
        super()._emit(item)


async def _run_link(dialect: str, seconds: float, imu_rate_hz: float, speedup: float) -> dict:
    port = free_udp_port()
    clock = ScaledClock(speedup)
    link = _StampedLink(LinkOptions(connect=f"udpin:127.0.0.1:{port}",
                                    imu_rate_hz=imu_rate_hz), clock=clock)
    await link.start()
    ap = SimAutopilot(StationarySource(imu_rate_hz=max(400.0, imu_rate_hz)), dialect,
                      f"udpout:127.0.0.1:{port}", clock=clock).start()
    errors_s: list[float] = []
    n_imu = 0
    t_wall0 = cpu0 = None
    loop = asyncio.get_running_loop()
    end = loop.time() + seconds + 2.0
    while loop.time() < end:
        try:
            item = await asyncio.wait_for(link.get(), 0.5)
        except TimeoutError:
            continue
        if not isinstance(item, tuple):
            continue
        item, boot_s = item
        if t_wall0 is None and link.time_synced:  # measure after sync has settled
            t_wall0, cpu0 = time.perf_counter(), time.process_time()
            io0 = _thread_cpu_s(link._thread)
            end = loop.time() + seconds
        if t_wall0 is None:
            continue
        n_imu += 1
        # the sample's stamp on the shared clock: sim start + boot epoch + time since boot
        true_t_s = ap._t0_s + ap._boot_src_s + boot_s
        errors_s.append(item.t_s - true_t_s)
    wall_s = time.perf_counter() - t_wall0
    cpu_s = time.process_time() - cpu0
    io_s = _thread_cpu_s(link._thread) - io0
    counters = dict(link.counters)
    await link.close()
    ap.stop()
    err_ms = np.abs(np.array(errors_s)) * 1e3
    return {
        "dialect": dialect,
        "imu_message": link.imu_source,
        "imu_per_s": n_imu / wall_s,
        "map_err_median_ms": float(np.median(err_ms)),
        "map_err_p95_ms": float(np.percentile(err_ms, 95)),
        "queue_drops": counters.get("queue_drops", 0),
        "cpu_us_per_imu": 1e6 * cpu_s / max(n_imu, 1),
        "io_thread_cpu_pct": 100.0 * io_s / wall_s,
    }


def _vpe_rate(n: int = 20000) -> float:
    origin = GlobalOrigin(47.0, 8.0, 500.0)
    enc = VpeEncoder(origin)
    cov = np.eye(15)
    t0 = time.perf_counter()
    for k in range(n):
        enc.encode(NavState(1.0 + k * 1e-3, 47.0001, 8.0001, 510.0, np.zeros(3),
                            np.array([1.0, 0, 0, 0]), np.zeros(3), np.zeros(3), np.zeros(3), cov))
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--imu-rate", type=float, default=400.0)
    ap.add_argument("--speedup", type=float, default=1.0)
    ap.add_argument("--json", type=str, default="")
    args = ap.parse_args()
    rows = [asyncio.run(_run_link(d, args.seconds, args.imu_rate, args.speedup))
            for d in ("ardupilot", "px4")]
    vpe_per_s = _vpe_rate()
    print(f"{'dialect':10} {'imu msg':12} {'imu/s':>8} {'map err med ms':>15} "
          f"{'p95 ms':>8} {'drops':>6} {'cpu us/imu':>11} {'io thread %':>12}")
    for r in rows:
        print(f"{r['dialect']:10} {r['imu_message']:12} {r['imu_per_s']:8.1f} "
              f"{r['map_err_median_ms']:15.3f} {r['map_err_p95_ms']:8.3f} "
              f"{r['queue_drops']:6d} {r['cpu_us_per_imu']:11.1f} {r['io_thread_cpu_pct']:12.1f}")
    print(f"VPE encode: {vpe_per_s:.0f} msgs/s (one core, noisy shared machine)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "links": rows, "vpe_encode_per_s": vpe_per_s}, f,
                      indent=2)


if __name__ == "__main__":
    main()
