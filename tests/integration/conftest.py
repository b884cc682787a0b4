"""Fixtures for the integration tests: a real Mosquitto (``support.brokers``) and a
subscriber running in its own process, since ``fly_loopback`` blocks the test's thread."""

from __future__ import annotations

import asyncio
import multiprocessing
import queue
import time
from collections.abc import Callable, Iterator

import aiomqtt
import pytest
from support.brokers import Broker

from companion.telemetry.config import parse_mqtt_url
from companion.telemetry.schema import decode_message


def _collect(host: str, port: int, out: multiprocessing.Queue, ready) -> None:
    """Subscriber process body: forward every ``companion/#`` message, reconnecting."""

    async def run() -> None:
        while True:
            try:
                async with aiomqtt.Client(host, port) as client:
                    await client.subscribe("companion/#", qos=1)
                    ready.set()
                    async for m in client.messages:
                        name = str(m.topic).rsplit("/", 1)[-1]
                        out.put((time.monotonic(), name, bytes(m.payload)))
            except aiomqtt.MqttError:
                await asyncio.sleep(0.1)

    asyncio.run(run())


class Collector:
    """Subscribes to ``companion/#`` in a separate process (the service under test runs in
    this one, and a ground-side client sharing its GIL would disturb its timing); ``messages``
    gives ``(monotonic time, topic name, value, schema errors)`` of every message so far."""

    def __init__(self, url: str) -> None:
        self.url = parse_mqtt_url(url)
        ctx = multiprocessing.get_context("spawn")
        self._queue = ctx.Queue()
        self._ready = ctx.Event()
        self._proc = ctx.Process(target=_collect, daemon=True,
                                 args=(self.url.host, self.url.port, self._queue, self._ready))
        self._raw: list[tuple[float, str, bytes]] = []

    def start(self) -> Collector:
        self._proc.start()
        assert self._ready.wait(15.0), "collector could not subscribe"
        return self

    def stop(self) -> None:
        self._proc.kill()
        self._proc.join(5.0)

    @property
    def messages(self) -> list[tuple[float, str, object, list[str]]]:
        while True:
            try:
                self._raw.append(self._queue.get_nowait())
            except queue.Empty:
                break
        return [(t, name, *decode_message(name, payload)) for t, name, payload in self._raw]

    def of(self, name: str) -> list:
        return [v for _, n, v, _ in self.messages if n == name]

    def wait_for(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() > deadline:
                return False
            time.sleep(0.05)
        return True


@pytest.fixture
def collector(broker: Broker) -> Iterator[Collector]:
    c = Collector(broker.url).start()
    yield c
    c.stop()
