"""The ground's MQTT loop: subscribe to the fleet's topics and feed a FleetModel, forever.

A broker that is away is retried with the same backoff as the vehicle side; the model keeps
what it knew (the dashboard shows growing ages) until the broker is back. A message the model
fails on is counted and logged (rate-limited) and the loop goes on: one message must never
end the subscription while the page still says "connected".
"""

from __future__ import annotations

import asyncio
import logging
import os
import random
import time
from collections.abc import Callable

import aiomqtt

from companion.monitor.fleet import REASON_CHARS, FleetModel
from companion.monitor.ratelog import RateLimitedLog
from companion.telemetry.client import backoff_s, make_client
from companion.telemetry.config import MqttConfig

log = logging.getLogger(__name__)


class FleetSubscriber:
    """Run :meth:`run` as a task, cancel it to stop; ``connected``/``last_error`` tell the state,
    ``failures`` counts the messages the model raised on."""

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
        self.failures = 0
        self._clock = clock
        self._rng = random.Random()
        self._failure_log = RateLimitedLog(log)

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
                        self._ingest(message)
            except (aiomqtt.MqttError, OSError) as exc:
                if self.connected:
                    log.warning("monitor lost the broker: %s", exc)
                self.connected = False
                self.last_error = str(exc) or type(exc).__name__
            await asyncio.sleep(backoff_s(attempt, self.config, self._rng))
            attempt += 1

    def _ingest(self, message: aiomqtt.Message) -> None:
        """One message into the model; what it fails on is counted and logged, never raised."""
        payload = message.payload
        data = payload if isinstance(payload, bytes) else str(payload).encode()
        now = self._clock()
        try:
            self.model.ingest(str(message.topic), data, now)
        except Exception:  # whatever one message trips on, the next ones must still be seen
            self.failures += 1
            self._failure_log.warning(now, "monitor failed on a message on %s",
                                      str(message.topic)[:REASON_CHARS], exc_info=True)
