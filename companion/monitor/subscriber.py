"""The ground's MQTT loop: subscribe to the fleet's topics and feed a FleetModel, forever.

A broker that is away is retried with the same backoff as the vehicle side; the model keeps
what it knew (the dashboard shows growing ages) until the broker is back.
"""

from __future__ import annotations

import asyncio
import logging
import os
import random
import time
from collections.abc import Callable

import aiomqtt

from companion.monitor.fleet import FleetModel
from companion.telemetry.client import backoff_s, make_client
from companion.telemetry.config import MqttConfig

log = logging.getLogger(__name__)


class FleetSubscriber:
    """Run :meth:`run` as a task, cancel it to stop; ``connected``/``last_error`` tell the state."""

    def __init__(
        self,
        config: MqttConfig,
        model: FleetModel,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config
        self.model = model
        self.connected = False
        self.connects = 0
        self.last_error = ""
        self._clock = clock
        self._rng = random.Random()

    async def run(self) -> None:
        attempt = 0
        # a random-suffixed id: several monitors may watch one broker at once
        identifier = f"companion-monitor-{os.getpid()}-{self._rng.randrange(1 << 32):08x}"
        while True:
            try:
                async with make_client(self.config, identifier=identifier) as client:
                    await client.subscribe(self.model.subscription(), qos=1)
                    self.connected, attempt = True, 0
                    self.connects += 1
                    log.info("monitor subscribed to %s on %s:%d", self.model.subscription(),
                             self.config.host, self.config.port)
                    async for message in client.messages:
                        payload = message.payload
                        data = payload if isinstance(payload, bytes) else str(payload).encode()
                        self.model.ingest(str(message.topic), data, self._clock())
            except (aiomqtt.MqttError, OSError) as exc:
                if self.connected:
                    log.warning("monitor lost the broker: %s", exc)
                self.connected = False
                self.last_error = str(exc) or type(exc).__name__
            await asyncio.sleep(backoff_s(attempt, self.config, self._rng))
            attempt += 1
