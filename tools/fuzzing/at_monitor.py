"""Hostile MQTT payloads at the ground monitor: a real Mosquitto, the monitor's own subscriber
and fleet model, and a publisher sending what a broken or malicious vehicle could.

Payloads: valid states with fields mutated (wrong types, NaN words, huge numbers, missing
keys), deeply nested and oversized JSON, random bytes and UTF-8 junk, each on a vehicle id
drawn from a growing set (phantom vehicles). After each burst a valid state from a fresh
vehicle must show in the fleet within ``RECOVER_S``: the recovery time. An escape is the
subscriber task ending or the fleet model raising on a message; a hang is a burst the monitor
did not come back from, or more vehicles kept than the fleet's cap.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import random
import tempfile
import time
from pathlib import Path
from typing import Any

import aiomqtt
import numpy as np
from support.brokers import MOSQUITTO, Broker

from companion.monitor.fleet import FleetModel
from companion.monitor.subscriber import FleetSubscriber
from companion.telemetry.config import MqttConfig
from companion.telemetry.payloads import encode, state_payload
from companion.types import NavState
from fuzzing.tally import Tally

RECOVER_S = 5.0
NAMES = ("state", "fix", "health", "events", "status", "bridge", "unknown")


def _state(vehicle: str, seq: int) -> dict[str, Any]:
    cov = np.eye(15)
    s = NavState(float(seq), 47.0, 8.5, 500.0, np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]),
                 np.zeros(3), np.zeros(3), np.zeros(3), cov, {"gnss": "good"})
    return state_payload(s, vehicle, seq, time.time())


def _junk_value(rnd: random.Random) -> Any:
    return rnd.choice((None, "NaN", math.inf, -1e308, 1e308, "x" * rnd.randint(0, 5000), [],
                       {}, True, -1, 2**70, "\udcff".encode("utf-8", "surrogatepass").hex()))


def _payload(rnd: random.Random, vehicle: str, seq: int) -> bytes:
    kind = rnd.randrange(6)
    if kind == 0:  # a valid state with one field made wrong
        doc = _state(vehicle, seq)
        doc[rnd.choice(list(doc))] = _junk_value(rnd)
        return json.dumps(doc, allow_nan=True).encode()
    if kind == 1:  # a valid state without a key
        doc = _state(vehicle, seq)
        doc.pop(rnd.choice(list(doc)))
        return encode(doc)
    if kind == 2:  # nested deeper than any parser should follow
        depth = rnd.choice((10, 100, 10_000, 100_000))
        return b"[" * depth + b"]" * depth
    if kind == 3:  # oversized
        return b'{"a":"' + b"x" * rnd.choice((70_000, 1_000_000)) + b'"}'
    if kind == 4:
        return rnd.randbytes(rnd.randint(0, 2000))
    return "".join(chr(rnd.randint(1, 0x10FFFF)) for _ in range(rnd.randint(1, 200))).encode(
        "utf-8", "surrogatepass")


async def _run(cases: int, bursts: int, seed: int, tally: Tally, workdir: Path) -> None:
    broker = Broker(workdir)
    broker.start()
    try:
        model = FleetModel()
        subscriber = FleetSubscriber(MqttConfig(host="127.0.0.1", port=broker.port), model)
        task = asyncio.create_task(subscriber.run())
        rnd = random.Random(seed)
        async with aiomqtt.Client("127.0.0.1", broker.port, identifier="fuzz-publisher") as pub:
            deadline = time.monotonic() + 10.0
            while not subscriber.connected and time.monotonic() < deadline:
                await asyncio.sleep(0.05)
            for k in range(bursts):
                for i in range(cases // bursts):
                    vehicle = f"v{rnd.randrange(10 * (i + 1))}"
                    topic = f"companion/{vehicle}/{rnd.choice(NAMES)}"
                    await pub.publish(topic, _payload(rnd, vehicle, i), qos=0)
                    tally.cases += 1
                probe = f"probe{k}"
                t_end = time.monotonic()
                await pub.publish(f"companion/{probe}/state", encode(_state(probe, 1)), qos=1)
                while probe not in model.vehicles and time.monotonic() - t_end < RECOVER_S:
                    if task.done():
                        break
                    await asyncio.sleep(0.01)
                if probe in model.vehicles:
                    tally.recovery_s.append(time.monotonic() - t_end)
                else:
                    tally.recovery_s.append(math.inf)
                    tally.hang(f"burst {k + 1}: a valid state not shown within {RECOVER_S} s")
            if task.done():
                tally.escape(f"subscriber task ended: {task.exception()!r}")
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        if subscriber.failures:
            tally.escape(f"the fleet model raised on {subscriber.failures} messages")
        tally.figures["vehicles_kept"] = len(model.vehicles)
        if len(model.vehicles) > model.max_vehicles:
            tally.hang(f"{len(model.vehicles)} vehicles kept, cap {model.max_vehicles}")
        tally.figures["invalid_counted"] = model.invalid
        tally.figures["evicted"] = model.evicted
    finally:
        broker.kill()


def run(cases: int, bursts: int, seed: int) -> Tally:
    tally = Tally("mqtt→monitor")
    if not Path(MOSQUITTO).exists():
        tally.skipped = "mosquitto not installed"
        return tally
    with tempfile.TemporaryDirectory(prefix="companion-fuzz-mqtt-") as tmp:
        asyncio.run(_run(cases, bursts, seed, tally, Path(tmp)))
    return tally
