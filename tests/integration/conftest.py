"""Fixtures for the integration tests: a real Mosquitto (the telemetry tests' ``Broker``) and a
subscriber running in its own thread, since ``fly_loopback`` blocks the test's thread."""

from __future__ import annotations

import asyncio
import importlib.util
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import aiomqtt
import pytest

from companion.telemetry.config import parse_mqtt_url
from companion.telemetry.schema import decode_message

_spec = importlib.util.spec_from_file_location(
    "telemetry_conftest", Path(__file__).resolve().parents[1] / "telemetry" / "conftest.py")
_telemetry = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_telemetry)
Broker = _telemetry.Broker
MOSQUITTO = _telemetry.MOSQUITTO


@pytest.fixture
def broker(tmp_path: Path) -> Iterator[Broker]:
    if not Path(MOSQUITTO).exists():
        pytest.skip("mosquitto is not installed (apt-get install mosquitto)")
    b = Broker(tmp_path)
    b.start()
    yield b
    b.kill()


class ThreadCollector:
    """Subscribes to ``companion/#`` (reconnecting when the broker goes away) and keeps
    ``(wall time, topic name, value, schema errors)`` of every message."""

    def __init__(self, url: str) -> None:
        self.url = parse_mqtt_url(url)
        self.messages: list[tuple[float, str, object, list[str]]] = []
        self._ready = threading.Event()
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_until_complete,
                                        args=(self._run(),), daemon=True)
        self._task: asyncio.Task | None = None

    async def _run(self) -> None:
        self._task = asyncio.current_task()
        while True:
            try:
                async with aiomqtt.Client(self.url.host, self.url.port) as client:
                    await client.subscribe("companion/#", qos=1)
                    self._ready.set()
                    async for m in client.messages:
                        name = str(m.topic).rsplit("/", 1)[-1]
                        value, errors = decode_message(name, bytes(m.payload))
                        self.messages.append((time.monotonic(), name, value, errors))
            except aiomqtt.MqttError:
                await asyncio.sleep(0.1)
            except asyncio.CancelledError:
                return

    def start(self) -> ThreadCollector:
        self._thread.start()
        assert self._ready.wait(5.0), "collector could not subscribe"
        return self

    def stop(self) -> None:
        if self._task is not None:
            self._loop.call_soon_threadsafe(self._task.cancel)
        self._thread.join(5.0)

    def of(self, name: str) -> list:
        return [v for _, n, v, _ in list(self.messages) if n == name]

    def wait_for(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() > deadline:
                return False
            time.sleep(0.05)
        return True


@pytest.fixture
def collector(broker: Broker) -> Iterator[ThreadCollector]:
    c = ThreadCollector(broker.url).start()
    yield c
    c.stop()
