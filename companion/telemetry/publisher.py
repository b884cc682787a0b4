"""A non-blocking MQTT telemetry publisher: navigation never waits for the ground.

The ``publish_*`` methods are plain functions called from the service's event loop: they
build the JSON payload and append it to a bounded buffer, nothing else. A background task
(:meth:`TelemetryPublisher.run`) owns the broker connection: it connects with a Last Will
(``status`` = ``offline``, retained), drains the buffers, and after any broker error
reconnects with capped exponential backoff and jitter. When a buffer is full the oldest
message is dropped and counted; events have their own buffer so a state flood cannot push
them out, and health keeps only its latest value (it is retained: only the last one matters).
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import math
import random
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import aiomqtt

from companion.telemetry import payloads, topics
from companion.telemetry.client import backoff_s, make_client
from companion.telemetry.config import MqttConfig
from companion.types import NavState, VisionFix

log = logging.getLogger(__name__)

_STATE_RATE_TOLERANCE_S = 1e-3  # a caller at exactly 5 Hz with clock jitter is not halved


def _on_loop_thread(method: Callable[..., bool]) -> Callable[..., bool]:
    """Run an enqueue method on the loop's thread: a call from another thread (a worker) is
    handed over with ``call_soon_threadsafe`` and reported as queued, so the buffers, counters
    and rate limits are only ever touched by one thread. The arguments must not change after."""

    @functools.wraps(method)
    def wrapper(self: TelemetryPublisher, *args: Any, **kwargs: Any) -> bool:
        loop = self._loop
        if loop is not None and threading.get_ident() != self._loop_thread:
            loop.call_soon_threadsafe(functools.partial(method, self, *args, **kwargs))
            return True
        return method(self, *args, **kwargs)

    return wrapper


@dataclass(slots=True)
class _Message:
    kind: str  # topic name: state, fix, health, events
    topic: str
    payload: bytes
    qos: int
    retain: bool


@dataclass
class TelemetryStats:
    """Counters since start; ``dropped`` counts buffer overflows and QoS-0 messages lost in a
    broken connection, ``throttled`` states refused by the rate limit, ``rejected`` inputs that
    could not become a valid payload."""

    enqueued: dict[str, int] = field(default_factory=dict)
    published: dict[str, int] = field(default_factory=dict)
    dropped: dict[str, int] = field(default_factory=dict)
    throttled: int = 0
    rejected: int = 0
    connects: int = 0
    reconnects: int = 0
    connected: bool = False
    last_error: str = ""
    queued: int = 0

    def counters(self) -> dict[str, int]:
        """The totals carried in the health payload's ``telemetry`` object."""
        return {
            "published": sum(self.published.values()),
            "dropped": sum(self.dropped.values()),
            "throttled": self.throttled,
            "rejected": self.rejected,
            "reconnects": self.reconnects,
            "queued": self.queued,
        }


class TelemetryPublisher:
    """Publishes one vehicle's telemetry under ``<prefix>/<vehicle>/``; see module docstring."""

    def __init__(
        self,
        config: MqttConfig,
        *,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
        rng: random.Random | None = None,
    ) -> None:
        self.config = config
        self._clock = clock
        self._wall = wall_clock
        self._rng = rng or random.Random()
        self._stream: deque[_Message] = deque()
        self._events: deque[_Message] = deque()
        self._health: _Message | None = None
        self._last_health: _Message | None = None  # republished on every (re)connect
        self._health_key: tuple | None = None
        self._health_sent_at = -math.inf
        self._state_sent_at = -math.inf
        self._seq: dict[str, int] = dict.fromkeys(topics.TOPICS, 0)
        self._stats = TelemetryStats(
            enqueued=dict.fromkeys(topics.TOPICS, 0),
            published=dict.fromkeys(topics.TOPICS, 0),
            dropped=dict.fromkeys(topics.TOPICS, 0),
        )
        self._wake = asyncio.Event()  # binds to a loop on first use (Python >= 3.10)
        self._stop = asyncio.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._loop_thread = 0
        self._task: asyncio.Task[None] | None = None

    # ---- enqueue side: called from the navigation loop, never blocks ------------------------

    @_on_loop_thread
    def publish_state(self, state: NavState) -> bool:
        """Queue the fused state if the rate limit allows; True if queued."""
        now = self._clock()
        period_s = 1.0 / self.config.state_rate_hz
        if now - self._state_sent_at < period_s - _STATE_RATE_TOLERANCE_S:
            self._stats.throttled += 1
            return False
        message = self._build(
            topics.STATE, lambda v, seq, unix_s: payloads.state_payload(state, v, seq, unix_s)
        )
        if message is None:
            return False
        self._state_sent_at = now
        self._push(self._stream, self.config.queue_size, message)
        return True

    @_on_loop_thread
    def publish_fix(self, fix: VisionFix, accepted: bool | None = None) -> bool:
        """Queue one scene-matching result, ``accepted`` = fused by the filter; True if queued."""
        message = self._build(
            topics.FIX,
            lambda v, seq, unix_s: payloads.fix_payload(fix, v, seq, unix_s, accepted),
        )
        if message is None:
            return False
        self._push(self._stream, self.config.queue_size, message)
        return True

    @_on_loop_thread
    def publish_health(self, components: Mapping[str, str], t_s: float = math.nan) -> bool:
        """Queue health when it changed or ``health_period_s`` passed; True if queued."""
        now = self._clock()
        key = tuple(sorted((str(k), str(v)) for k, v in components.items()))
        if key == self._health_key and now - self._health_sent_at < self.config.health_period_s:
            return False
        counters = self.stats.counters()
        message = self._build(
            topics.HEALTH,
            lambda v, seq, unix_s: payloads.health_payload(
                components, v, seq, t_s, unix_s, counters
            ),
        )
        if message is None:
            return False
        self._health_key, self._health_sent_at = key, now
        self._health = self._last_health = message
        self._stats.enqueued[topics.HEALTH.name] += 1
        self._notify()
        return True

    @_on_loop_thread
    def publish_event(
        self,
        kind: str,
        message: str = "",
        *,
        severity: str = "info",
        t_s: float = math.nan,
        **detail: Any,
    ) -> bool:
        """Queue an event of ``topics.EVENT_KINDS``; an unknown kind is rejected and counted."""
        built = self._build(
            topics.EVENTS,
            lambda v, seq, unix_s: payloads.event_payload(
                kind, message, severity, detail, v, seq, t_s, unix_s
            ),
        )
        if built is None:
            return False
        self._push(self._events, self.config.event_queue_size, built)
        return True

    @property
    def stats(self) -> TelemetryStats:
        """A snapshot of the counters (a copy: safe to keep)."""
        s = self._stats
        queued = len(self._stream) + len(self._events) + (self._health is not None)
        return TelemetryStats(
            dict(s.enqueued), dict(s.published), dict(s.dropped), s.throttled, s.rejected,
            s.connects, s.reconnects, s.connected, s.last_error, queued,
        )

    def _build(
        self, spec: topics.TopicSpec, make: Callable[[str, int, float], dict[str, Any]]
    ) -> _Message | None:
        """Encode ``make(vehicle, seq, unix_s)``; a bad input is counted and logged, not raised."""
        seq = self._seq[spec.name]
        try:
            data = payloads.encode(make(self.config.vehicle, seq, self._wall()))
        except payloads.PayloadError as exc:
            self._stats.rejected += 1
            log.warning("telemetry %s rejected: %s", spec.name, exc)
            return None
        self._seq[spec.name] = seq + 1
        name = topics.topic(self.config.topic_prefix, self.config.vehicle, spec)
        return _Message(spec.name, name, data, spec.qos, spec.retain)

    def _push(self, buffer: deque[_Message], limit: int, message: _Message) -> None:
        if len(buffer) >= limit:
            self._stats.dropped[buffer.popleft().kind] += 1
        buffer.append(message)
        self._stats.enqueued[message.kind] += 1
        self._notify()

    def _notify(self) -> None:
        self._wake.set()  # on the loop's thread (see _on_loop_thread), or before run() started

    def _next(self) -> _Message | None:
        """Events first (they matter most), then the latest health, then state and fixes."""
        if self._events:
            return self._events.popleft()
        if self._health is not None:
            message, self._health = self._health, None
            return message
        if self._stream:
            return self._stream.popleft()
        return None

    # ---- connection side: the background task ------------------------------------------------

    def start(self) -> asyncio.Task[None]:
        """Start :meth:`run` as a task of the running loop and return it."""
        if self._task is None:
            self._task = asyncio.get_running_loop().create_task(self.run(), name="telemetry")
        return self._task

    async def stop(self, timeout_s: float = 2.0) -> None:
        """Flush what is queued, publish ``offline`` and disconnect; give up after ``timeout_s``.
        A stopped publisher stays stopped (make a new one to publish again)."""
        self._stop.set()
        self._notify()
        task, self._task = self._task, None
        if task is None:
            return
        try:
            await asyncio.wait_for(asyncio.shield(task), timeout_s)
        except TimeoutError:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

    async def run(self) -> None:
        """Connect, publish, reconnect with backoff, until :meth:`stop`."""
        self._loop = asyncio.get_running_loop()
        self._loop_thread = threading.get_ident()
        attempt = 0
        while True:  # after stop(): one more connection attempt to flush, none after a failure
            try:
                async with self._client() as client:
                    attempt = 0
                    self._on_connected()
                    await self._publish(client, self._status(topics.STATUS_ONLINE))
                    if self._health is None and self._last_health is not None:
                        self._health = self._last_health  # a restarted broker lost the retained one
                    await self._drain(client)
                    await self._publish(client, self._status(topics.STATUS_OFFLINE))
                self._stats.connected = False
                return
            except aiomqtt.MqttError as exc:
                self._on_disconnected(exc)
            except OSError as exc:  # e.g. TLS files unreadable: keep trying, the loop must live
                self._on_disconnected(exc)
            except Exception as exc:  # a bug here must cost telemetry, never the service
                log.exception("telemetry task failed; reconnecting")
                self._on_disconnected(exc)
            if self._stop.is_set():
                return
            delay_s = backoff_s(attempt, self.config, self._rng)
            attempt += 1
            self._stats.reconnects += 1
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._stop.wait(), delay_s)

    def _client(self) -> aiomqtt.Client:
        cfg = self.config
        status = topics.topic(cfg.topic_prefix, cfg.vehicle, topics.STATUS)
        will = aiomqtt.Will(status, topics.STATUS_OFFLINE, qos=topics.STATUS.qos, retain=True)
        return make_client(cfg, identifier=cfg.client_id, will=will)

    def _status(self, word: bytes) -> _Message:
        name = topics.topic(self.config.topic_prefix, self.config.vehicle, topics.STATUS)
        return _Message(topics.STATUS.name, name, word, topics.STATUS.qos, topics.STATUS.retain)

    async def _drain(self, client: aiomqtt.Client) -> None:
        """Publish until stopped and empty; raises MqttError when the connection breaks."""
        watcher = asyncio.ensure_future(_until_disconnected(client))
        try:
            while True:
                message = self._next()
                if message is None:
                    if self._stop.is_set():
                        return
                    self._wake.clear()
                    waker = asyncio.ensure_future(self._wake.wait())
                    await asyncio.wait((waker, watcher), return_when=asyncio.FIRST_COMPLETED)
                    waker.cancel()
                    if watcher.done():
                        watcher.result()  # raises the disconnection's MqttError
                    continue
                try:
                    await self._publish(client, message)
                except aiomqtt.MqttError:
                    self._requeue(message)
                    raise
        finally:
            watcher.cancel()

    async def _publish(self, client: aiomqtt.Client, message: _Message) -> None:
        await client.publish(
            message.topic, message.payload, qos=message.qos, retain=message.retain,
            timeout=self.config.connect_timeout_s,
        )
        self._stats.published[message.kind] += 1

    def _requeue(self, message: _Message) -> None:
        """QoS-1 messages go back to the head of their buffer; a lost QoS-0 one is a drop."""
        if message.kind == topics.EVENTS.name and len(self._events) < self.config.event_queue_size:
            self._events.appendleft(message)
        elif message.kind == topics.HEALTH.name and self._health is None:
            self._health = message
        elif message.kind != topics.STATUS.name:
            self._stats.dropped[message.kind] += 1

    def _on_connected(self) -> None:
        self._stats.connects += 1
        self._stats.connected = True
        log.info("telemetry connected to %s:%d as %s", self.config.host, self.config.port,
                 self.config.client_id)

    def _on_disconnected(self, exc: Exception) -> None:
        """Log a lost connection or a new reason once (a bad CA file must not be silent), and
        the retries of the same failure at debug level only."""
        error = f"{type(exc).__name__}: {exc}"
        news = self._stats.connected or error != self._stats.last_error
        self._stats.connected = False
        self._stats.last_error = error
        log.log(logging.WARNING if news else logging.DEBUG,
                "telemetry broker %s:%d unavailable (retrying): %s", self.config.host,
                self.config.port, error)


async def _until_disconnected(client: aiomqtt.Client) -> None:
    """Return never; raise MqttError when the broker goes away (even while we are idle)."""
    async for _ in client.messages:  # we subscribe to nothing: this only waits for the end
        pass
