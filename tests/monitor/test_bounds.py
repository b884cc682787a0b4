"""Hostile input on the ground: one poisonous message must not stop the subscriber, junk must
not grow the fleet, and neither may flood the log."""

from __future__ import annotations

import asyncio
import json
import logging
import random

import aiomqtt
import pytest
from support.telemetry import nav_state

from companion.monitor import dashboard
from companion.monitor.fleet import FleetModel
from companion.monitor.ratelog import RateLimitedLog
from companion.monitor.subscriber import FleetSubscriber
from companion.telemetry import MqttConfig, payloads, topics
from companion.telemetry.schema import MAX_NESTING, decode_message

NESTED = b"[" * 12500 + b"]" * 12500  # 25 kB: RecursionError in json.loads


def _state(vehicle: str, seq: int = 0) -> bytes:
    return payloads.encode(payloads.state_payload(nav_state(float(seq)), vehicle, seq, 1.7e9))


def test_size_and_nesting_are_bounded_before_parsing():
    _, errors = decode_message("state", NESTED)
    assert errors == [f"payload nests deeper than {MAX_NESTING} levels"]
    _, errors = decode_message("state", b" " * (topics.MAX_PAYLOAD_BYTES + 1))
    assert errors == [f"payload of {topics.MAX_PAYLOAD_BYTES + 1} bytes, more than "
                      f"{topics.MAX_PAYLOAD_BYTES}"]
    # brackets inside strings (escaped quotes too) are text, not nesting
    event = payloads.event_payload("gnss_lost", '\\"[' * 40, "warning", {"why": "{" * 40}, "uav1",
                                   0, 1.0, 1.7e9)
    value, errors = decode_message("events", payloads.encode(event))
    assert errors == [] and value["message"] == '\\"[' * 40
    with pytest.raises(payloads.PayloadError, match="more than"):  # never sent either
        payloads.encode({"message": "x" * topics.MAX_PAYLOAD_BYTES})


def test_invalid_messages_make_no_vehicle_and_the_fleet_is_bounded():
    rng = random.Random(5)
    model = FleetModel(max_vehicles=3)
    for i in range(2000):
        name = rng.choice(sorted(topics.TOPICS))
        assert not model.ingest(f"companion/v{rng.randrange(1 << 32):08x}/{name}",
                                rng.randbytes(rng.randrange(1, 300)), float(i))
    assert model.vehicles == {} and model.invalid == 2000
    assert model.last_invalid.startswith("companion/v")
    for k in range(4):  # uav0 keeps talking, uav1..uav4 arrive one after another
        assert model.ingest("companion/uav0/status", b"online", 10.0 + k)
        assert model.ingest(f"companion/uav{k + 1}/state", _state(f"uav{k + 1}"), 10.5 + k)
    assert sorted(model.vehicles) == ["uav0", "uav3", "uav4"] and model.evicted == 2
    assert not model.ingest("companion/uav0/state", NESTED, 20.0)  # a known vehicle's own count
    assert model.vehicles["uav0"].invalid == 1 and model.invalid == 2000
    snapshot = model.snapshot(0, 21.0)
    assert snapshot["invalid"] == 2000 and snapshot["evicted"] == 2
    assert len(json.dumps(snapshot)) < 10_000
    text = dashboard.render(model, 21.0)
    assert "2000 message(s) from outside the fleet rejected, last: companion/v" in text
    assert "fleet full (3): 2 vehicle(s) heard least recently dropped" in text


def test_rejections_are_logged_at_most_once_per_interval(caplog):
    model = FleetModel()
    with caplog.at_level(logging.WARNING, logger="companion.monitor.fleet"):
        for i in range(100):  # 10 s of junk at 10 Hz, then one more
            model.ingest("companion/x/state", b"junk", 0.1 * i)
        model.ingest("companion/x/state", b"junk", 10.5)
    records = [r.getMessage() for r in caplog.records]
    assert len(records) == 2 and "companion/x/state" in records[0]
    assert "and 99 more since the last report" in records[1]


def test_rate_limited_log_passes_exception_info(caplog):
    limited = RateLimitedLog(logging.getLogger("t"), interval_s=1.0)
    with caplog.at_level(logging.WARNING, logger="t"):
        try:
            raise KeyError("x")
        except KeyError:
            limited.warning(0.0, "failed %s", "once", exc_info=True)
            limited.warning(0.5, "failed %s", "twice", exc_info=True)
    assert [r.getMessage() for r in caplog.records] == ["failed once"]
    assert caplog.records[0].exc_info is not None and limited.held == 1


class _Fragile(FleetModel):
    """A model with a bug one payload meets: the subscriber must count it and carry on."""

    def ingest(self, topic_name: str, payload: bytes, rx_s: float) -> bool:
        if payload == b"boom":
            raise KeyError("boom")
        return super().ingest(topic_name, payload, rx_s)


async def _until(condition, timeout_s: float = 10.0) -> None:
    deadline = asyncio.get_running_loop().time() + timeout_s
    while not condition():
        assert asyncio.get_running_loop().time() < deadline, "condition not met in time"
        await asyncio.sleep(0.02)


@pytest.mark.timeout(30)
def test_poison_and_junk_through_a_real_broker_leave_the_monitor_working(broker):
    async def main():
        model = _Fragile()
        subscriber = FleetSubscriber(MqttConfig.from_dict({"url": broker.url}), model)
        task = asyncio.create_task(subscriber.run())
        await _until(lambda: subscriber.connected)
        rng = random.Random(11)
        async with aiomqtt.Client("127.0.0.1", broker.port) as client:
            await client.publish("companion/uav1/state", NESTED, qos=1)
            await client.publish("companion/uav1/health", b"boom", qos=1)
            for _ in range(300):
                await client.publish(f"companion/j{rng.randrange(1 << 32):08x}/state",
                                     rng.randbytes(64), qos=1)
            await client.publish("companion/uav1/state", _state("uav1", 7), qos=1)
        await _until(lambda: "uav1" in model.vehicles and model.vehicles["uav1"].state)
        running = not task.done() and subscriber.connected
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        return model, subscriber, running

    model, subscriber, running = asyncio.run(main())
    assert running and subscriber.failures == 1
    assert list(model.vehicles) == ["uav1"] and model.vehicles["uav1"].state["seq"] == 7
    assert model.invalid == 301  # the nested payload (uav1 not yet in the fleet) and the junk
