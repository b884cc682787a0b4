"""The publisher against a real Mosquitto: schema-valid messages, rate limit, bounded buffers,
a broker killed and restarted mid-stream, and the Last Will of a SIGKILLed process."""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import aiomqtt
import numpy as np
import pytest

from companion.telemetry import MqttConfig, TelemetryPublisher, topics
from companion.telemetry.schema import decode_message
from companion.types import NavState, VisionFix

REPO = Path(__file__).resolve().parents[2]


def nav_state(t_s: float, lat_deg: float = 47.05, lon_deg: float = -99.15) -> NavState:
    cov = np.diag([4.0, 9.0, 16.0, 0.01, 0.01, 0.04, 1e-4, 1e-4, 4e-4] + [1e-6] * 6)
    return NavState(
        t_s=t_s, lat_deg=lat_deg, lon_deg=lon_deg, height_m=612.0,
        vel_ned_mps=np.array([10.0, 1.0, 0.0]), q_nb=np.array([1.0, 0.0, 0.0, 0.0]),
        euler_rad=np.zeros(3), accel_bias_mps2=np.zeros(3), gyro_bias_radps=np.zeros(3),
        cov=cov, health={"gnss": "ok", "vision": "tracking"},
    )


def vision_fix(t_s: float, ok: bool = True) -> VisionFix:
    if not ok:
        return VisionFix(t_s=t_s, ok=False, reason="too few inliers", inliers=4, ms=80.0)
    return VisionFix(t_s=t_s, ok=True, lat_deg=47.05, lon_deg=-99.15, north_m=1.0, east_m=2.0,
                     heading_rad=0.1, cov_neh=np.diag([25.0, 25.0, 1e-4]), quality=0.8,
                     inliers=120, ms=95.0)


def config(broker_url: str, **kw) -> MqttConfig:
    base = {"url": broker_url, "vehicle": "uav7", "backoff_min_s": 0.05, "backoff_max_s": 0.4,
            "keepalive_s": 5, "connect_timeout_s": 2.0}
    return MqttConfig.from_dict({**base, **kw})


class Collector:
    """Subscribes to companion/+/# and keeps (topic name, value, errors) for every message."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.messages: list[tuple[str, object, list[str]]] = []
        self._task: asyncio.Task | None = None
        self._ready = asyncio.Event()

    async def _run(self) -> None:
        cfg = MqttConfig.from_dict({"url": self.url, "vehicle": "ground"})
        while True:
            try:
                async with aiomqtt.Client(cfg.host, cfg.port) as client:
                    await client.subscribe("companion/+/#", qos=1)
                    self._ready.set()
                    async for m in client.messages:
                        name = str(m.topic).rsplit("/", 1)[-1]
                        value, errors = decode_message(name, bytes(m.payload))
                        self.messages.append((name, value, errors))
            except aiomqtt.MqttError:
                await asyncio.sleep(0.1)

    async def __aenter__(self) -> Collector:
        self._task = asyncio.create_task(self._run())
        await asyncio.wait_for(self._ready.wait(), 5)
        return self

    async def __aexit__(self, *exc) -> None:
        assert self._task is not None
        self._task.cancel()
        await asyncio.gather(self._task, return_exceptions=True)

    def of(self, name: str) -> list:
        return [v for n, v, _ in self.messages if n == name]

    async def wait_for(self, predicate, timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out; got {[(n, v) for n, v, _ in self.messages]}")
            await asyncio.sleep(0.02)


@pytest.mark.timeout(30)
def test_every_topic_arrives_and_validates(broker):
    async def main():
        async with Collector(broker.url) as col:
            pub = TelemetryPublisher(config(broker.url))
            pub.start()
            assert pub.publish_state(nav_state(1.0))
            assert pub.publish_fix(vision_fix(1.0))
            assert pub.publish_fix(vision_fix(1.1, ok=False))
            assert pub.publish_health({"gnss": "ok", "vision": "stale"}, t_s=1.0)
            assert pub.publish_event("gnss_lost", "no fix for 2 s", severity="warning", t_s=1.2,
                                     last_fix_age_s=2.0, satellites=0)
            await col.wait_for(lambda: len(col.of("fix")) == 2 and col.of("state")
                               and col.of("events") and col.of("health"))
            await pub.stop()
            await col.wait_for(lambda: col.of("status")[-1:] == ["offline"])
        for name, value, errors in col.messages:
            assert errors == [], (name, value, errors)
        assert col.of("status")[0] == "online"
        state = col.of("state")[0]
        assert state["schema"] == "companion/state/1" and state["vehicle"] == "uav7"
        assert state["sigma_pos_ned_m"] == pytest.approx([2.0, 3.0, 4.0])
        assert state["sigma_h_m"] == pytest.approx(math.sqrt(13.0))
        rejected = next(f for f in col.of("fix") if not f["ok"])
        assert rejected["lat_deg"] is None and rejected["reason"] == "too few inliers"
        event = col.of("events")[0]
        assert event["kind"] == "gnss_lost" and event["detail"]["satellites"] == 0
        stats = pub.stats
        assert stats.published["state"] == 1 and stats.published["fix"] == 2
        assert stats.dropped == dict.fromkeys(topics.TOPICS, 0)

    asyncio.run(main())


@pytest.mark.timeout(30)
def test_retained_health_and_status_reach_a_late_subscriber(broker):
    async def main():
        pub = TelemetryPublisher(config(broker.url))
        pub.start()
        pub.publish_health({"nav": "ok"}, t_s=3.0)
        while pub.stats.published["health"] < 1:
            await asyncio.sleep(0.02)
        async with Collector(broker.url) as col:
            await col.wait_for(lambda: col.of("health") and col.of("status"))
            assert col.of("status") == ["online"]
            assert col.of("health")[0]["components"] == {"nav": "ok"}
        await pub.stop()

    asyncio.run(main())


def test_state_rate_is_limited_inside_the_publisher():
    now = [0.0]
    pub = TelemetryPublisher(config("mqtt://127.0.0.1:1"), clock=lambda: now[0])
    queued = 0
    for i in range(200):  # 200 states at 100 Hz over 2 s
        now[0] = i * 0.01
        queued += pub.publish_state(nav_state(now[0]))
    assert queued == 10  # 5 Hz
    assert pub.stats.throttled == 190


def test_health_is_throttled_unless_it_changes():
    now = [0.0]
    pub = TelemetryPublisher(config("mqtt://127.0.0.1:1"), clock=lambda: now[0])
    assert pub.publish_health({"gnss": "ok"})
    now[0] = 0.5
    assert not pub.publish_health({"gnss": "ok"})
    assert pub.publish_health({"gnss": "lost"})
    now[0] = 1.6
    assert pub.publish_health({"gnss": "lost"})


def test_bad_inputs_are_counted_rejections_not_exceptions():
    pub = TelemetryPublisher(config("mqtt://127.0.0.1:1"))
    assert not pub.publish_state(nav_state(0.0, lat_deg=float("nan")))
    bad_cov = nav_state(1.0)
    bad_cov.cov = np.eye(9)
    assert not pub.publish_state(bad_cov)
    assert not pub.publish_fix(VisionFix(t_s=0.0, ok=True))  # ok but no position
    assert not pub.publish_event("weather_nice")
    assert not pub.publish_event("gnss_lost", severity="panic")
    assert pub.stats.rejected == 5
    assert pub.stats.queued == 0
    # NaN inside a good state becomes null, never invalid JSON
    odd = nav_state(2.0)
    odd.vel_ned_mps = np.array([np.nan, 0.0, 0.0])
    odd.cov[3, 3] = -1.0
    assert pub.publish_state(odd)
    payload = json.loads(pub._stream[-1].payload)
    assert payload["vel_ned_mps"][0] is None and payload["sigma_vel_ned_mps"][0] is None


def test_full_buffer_drops_oldest_and_counts():
    pub = TelemetryPublisher(config("mqtt://127.0.0.1:1", queue_size=10, event_queue_size=3))
    for i in range(100):
        pub.publish_fix(vision_fix(float(i)))
    for _ in range(5):
        pub.publish_event("link_lost")
    stats = pub.stats
    assert stats.dropped["fix"] == 90 and stats.dropped["events"] == 2
    assert [json.loads(m.payload)["seq"] for m in pub._stream] == list(range(90, 100))
    assert stats.queued == 13


@pytest.mark.timeout(60)
def test_broker_killed_and_restarted_mid_stream(broker):
    """Enqueueing never blocks while the broker is away; telemetry resumes after its restart."""

    async def main():
        pub = TelemetryPublisher(config(broker.url))
        pub.start()
        worst_enqueue_s = 0.0
        seqs: list[int] = []

        async def navigation(duration_s: float, t0: float) -> None:
            nonlocal worst_enqueue_s
            end = time.monotonic() + duration_s
            i = 0
            while time.monotonic() < end:
                t_s = t0 + i * 0.02
                start = time.perf_counter()
                pub.publish_state(nav_state(t_s))
                pub.publish_fix(vision_fix(t_s))
                if i % 25 == 0:
                    pub.publish_event("source_switched", t_s=t_s, to="vision")
                    pub.publish_health({"i": str(i)}, t_s=t_s)
                worst_enqueue_s = max(worst_enqueue_s, time.perf_counter() - start)
                i += 1
                await asyncio.sleep(0.02)

        async with Collector(broker.url) as col:
            await navigation(1.0, 0.0)
            await col.wait_for(lambda: len(col.of("state")) >= 3)
            broker.kill()
            await navigation(1.5, 100.0)  # broker down: the loop keeps its pace
            assert not pub.stats.connected
            broker.start()
            await navigation(2.0, 200.0)
            await col.wait_for(lambda: any(s["t_s"] >= 200.0 for s in col.of("state")))
            await col.wait_for(lambda: any(e["t_s"] >= 200.0 for e in col.of("events")))
            await col.wait_for(lambda: "online" in col.of("status"))
            seqs = [s["seq"] for s in col.of("state")]
        await pub.stop()
        stats = pub.stats
        assert stats.reconnects >= 1 and stats.connects >= 2
        # order of magnitude only: a call that waited on the dead broker would take the 2 s
        # connect timeout; 0.2 s leaves room for preemption on a loaded 2-core CI machine
        assert worst_enqueue_s < 0.2, worst_enqueue_s
        assert seqs == sorted(seqs)
        assert all(not errors for _, _, errors in col.messages)

    asyncio.run(main())


PUBLISHER_SCRIPT = """
import asyncio, sys
from companion.telemetry import MqttConfig, TelemetryPublisher

async def main():
    pub = TelemetryPublisher(MqttConfig.from_dict({"url": sys.argv[1], "vehicle": "doomed"}))
    pub.start()
    while not pub.stats.connected:
        await asyncio.sleep(0.02)
    print("connected", flush=True)
    await asyncio.sleep(60)

asyncio.run(main())
"""


@pytest.mark.timeout(30)
def test_last_will_offline_when_the_process_is_killed(broker):
    async def main():
        async with Collector(broker.url) as col:
            proc = subprocess.Popen(
                [sys.executable, "-c", PUBLISHER_SCRIPT, broker.url], stdout=subprocess.PIPE,
                cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)},
            )
            try:
                line = await asyncio.wait_for(asyncio.to_thread(proc.stdout.readline), 15)
                assert line.strip() == b"connected"
                await col.wait_for(lambda: col.of("status") == ["online"])
                proc.send_signal(signal.SIGKILL)
                await col.wait_for(lambda: col.of("status") == ["online", "offline"])
            finally:
                proc.kill()
                proc.wait()

    asyncio.run(main())


@pytest.mark.timeout(30)
def test_a_worker_thread_may_publish(broker):
    """A call from another thread is handed to the loop; it arrives like any other."""

    async def main():
        async with Collector(broker.url) as col:
            pub = TelemetryPublisher(config(broker.url))
            pub.start()
            while not pub.stats.connected:
                await asyncio.sleep(0.02)
            await asyncio.to_thread(pub.publish_fix, vision_fix(5.0))
            await col.wait_for(lambda: col.of("fix"))
            await pub.stop()
        assert col.of("fix")[0]["t_s"] == 5.0 and pub.stats.enqueued["fix"] == 1

    asyncio.run(main())
