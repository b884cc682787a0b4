"""Telemetry and monitor figures: enqueue cost, broker throughput/latency, tile rendering.

    python tools/bench_telemetry.py [--messages 5000] [--map GEOTIFF] [--json PATH]

Runs a private mosquitto on a free loopback port (skipped when mosquitto is missing). Timings
on a shared machine are noisy: compare runs on one machine, not across machines.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import shutil
import socket
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import aiomqtt
import numpy as np

from companion.monitor.fleet import FleetModel
from companion.telemetry import MqttConfig, TelemetryPublisher, payloads
from companion.types import NavState, VisionFix

DEFAULT_MAP = (Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "naip"
               / "m_4709963_se_14_1_20200831.tif")


def _state(i: int) -> NavState:
    return NavState(
        t_s=i * 0.01, lat_deg=47.02 + 1e-6 * i, lon_deg=-99.15, height_m=900.0,
        vel_ned_mps=np.array([12.0, 0.1, 0.0]), q_nb=np.array([1.0, 0.0, 0.0, 0.0]),
        euler_rad=np.zeros(3), accel_bias_mps2=np.zeros(3), gyro_bias_radps=np.zeros(3),
        cov=np.eye(15), health={"gnss": "good", "vision": "ok", "filter": "ok"},
    )


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


def bench_enqueue(n: int) -> dict[str, float]:
    """publish_state cost with no broker: JSON building + buffer append (the loop's only cost)."""
    pub = TelemetryPublisher(MqttConfig.from_dict({"vehicle": "bench", "state_rate_hz": 1e9,
                                                   "queue_size": 1000}))
    states = [_state(i) for i in range(n)]
    costs = []
    for s in states:
        t0 = time.perf_counter()
        pub.publish_state(s)
        costs.append((time.perf_counter() - t0) * 1e6)
    limited = TelemetryPublisher(MqttConfig.from_dict({"vehicle": "bench"}))
    throttled = []
    for s in states:
        t0 = time.perf_counter()
        limited.publish_state(s)
        throttled.append((time.perf_counter() - t0) * 1e6)
    return {"enqueue_state_median_us": statistics.median(costs),
            "enqueue_state_p99_us": _pct(costs, 99), "enqueue_state_max_us": max(costs),
            "throttled_call_median_us": statistics.median(throttled)}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def _throughput(port: int, n: int) -> dict[str, float]:
    url = f"mqtt://127.0.0.1:{port}"
    received: list[float] = []
    latencies_ms: list[float] = []
    done = asyncio.Event()

    async def subscribe(ready: asyncio.Event) -> None:
        async with aiomqtt.Client("127.0.0.1", port) as client:
            await client.subscribe("companion/bench/fix")
            ready.set()
            async for m in client.messages:
                now = time.time()
                sent = json.loads(m.payload)["time_unix_s"]
                latencies_ms.append((now - sent) * 1e3)
                received.append(now)
                if len(received) >= n and latencies_ms[100:]:
                    done.set()

    ready = asyncio.Event()
    sub = asyncio.create_task(subscribe(ready))
    await asyncio.wait_for(ready.wait(), 10)
    pub = TelemetryPublisher(MqttConfig.from_dict({"url": url, "vehicle": "bench",
                                                   "queue_size": n}))
    pub.start()
    fix = VisionFix(t_s=0.0, ok=True, lat_deg=47.0, lon_deg=-99.0, cov_neh=np.eye(3))
    # latency at a steady 50 Hz (each message waits for no other), then a burst of n
    for _ in range(100):
        pub.publish_fix(fix)
        await asyncio.sleep(0.02)
    while len(received) < 100 and pub.stats.connected:
        await asyncio.sleep(0.01)
    paced_ms = list(latencies_ms)
    received.clear()
    t0 = time.time()
    for _ in range(n):
        pub.publish_fix(fix)
    try:
        await asyncio.wait_for(done.wait(), 60)
    except TimeoutError:
        pass
    elapsed = (received[-1] if received else time.time()) - t0
    await pub.stop()
    sub.cancel()
    await asyncio.gather(sub, return_exceptions=True)
    return {"burst_msgs_per_s": len(received) / elapsed if elapsed > 0 else math.nan,
            "burst_received": float(len(received)),
            "latency_50hz_median_ms": _pct(paced_ms, 50),
            "latency_50hz_p95_ms": _pct(paced_ms, 95),
            "dropped": float(sum(pub.stats.dropped.values()))}


def bench_broker(n: int) -> dict[str, float]:
    mosquitto = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
    if not Path(mosquitto).exists():
        return {}
    port = _free_port()
    with tempfile.TemporaryDirectory() as d:
        conf = Path(d) / "m.conf"
        conf.write_text(f"listener {port} 127.0.0.1\nallow_anonymous true\n")
        proc = subprocess.Popen([mosquitto, "-c", str(conf)], stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        try:
            for _ in range(100):
                try:
                    socket.create_connection(("127.0.0.1", port), 0.1).close()
                    break
                except OSError:
                    time.sleep(0.05)
            return asyncio.run(_throughput(port, n))
        finally:
            proc.kill()
            proc.wait()


def bench_tiles(path: Path) -> dict[str, float]:
    if not path.exists():
        return {}
    from companion.monitor.tiles import MapTiles

    tiles = MapTiles(path, cache_tiles=0)  # every render is a cold one
    info = tiles.info()
    west, south, east, north = info["bounds"]
    lat, lon = (south + north) / 2, (west + east) / 2
    out: dict[str, float] = {}
    for dz, name in ((0, "tile_native_zoom_ms"), (-3, "tile_zoom_minus3_ms")):
        z = info["native_zoom"] + dz
        n = 2**z
        x = int((lon + 180.0) / 360.0 * n)
        y0 = int((1.0 - math.asinh(math.tan(math.radians(lat))) / math.pi) / 2.0 * n)
        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            assert tiles.render(z, x, y0, "png") is not None
            times.append((time.perf_counter() - t0) * 1e3)
        out[name] = statistics.median(times)
    tiles.close()
    return out


def bench_snapshot() -> dict[str, float]:
    """The web page's first poll with a full 5000-point track (JSON build + encode)."""
    model = FleetModel()
    for i in range(5000):
        data = payloads.encode(payloads.state_payload(_state(i), "v1", i, 1.7e9))
        model.ingest("companion/v1/state", data, float(i))
    t0 = time.perf_counter()
    body = json.dumps(model.snapshot(0, 5000.0), allow_nan=False)
    elapsed_ms = (time.perf_counter() - t0) * 1e3
    t0 = time.perf_counter()
    for i in range(1000):
        model.ingest("companion/v1/state",
                     payloads.encode(payloads.state_payload(_state(i), "v1", i, 1.7e9)), 0.0)
    ingest_us = (time.perf_counter() - t0) * 1e3
    return {"snapshot_5000pts_ms": elapsed_ms, "snapshot_5000pts_kb": len(body) / 1024,
            "ingest_validate_us": ingest_us}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--messages", type=int, default=5000)
    parser.add_argument("--map", type=Path, default=DEFAULT_MAP)
    parser.add_argument("--json", type=Path, help="write the figures as JSON here")
    args = parser.parse_args()
    results: dict[str, float] = {}
    results.update(bench_enqueue(args.messages))
    results.update(bench_broker(args.messages))
    results.update(bench_tiles(args.map.resolve()))
    results.update(bench_snapshot())
    width = max(map(len, results))
    print(f"{'figure':<{width}}  value")
    for key, value in results.items():
        print(f"{key:<{width}}  {value:10.3f}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
