"""What the vehicle's publisher and the ground's subscriber share: the aiomqtt client built
from an :class:`MqttConfig`, and the reconnection backoff."""

from __future__ import annotations

import random

import aiomqtt

from companion.telemetry.config import MqttConfig


def make_client(
    config: MqttConfig, *, identifier: str | None, will: aiomqtt.Will | None = None
) -> aiomqtt.Client:
    """An unconnected client (TLS, credentials, keepalive from ``config``); ``async with`` it."""
    return aiomqtt.Client(
        config.host,
        config.port,
        username=config.username or None,
        password=config.read_password(),
        identifier=identifier,
        will=will,
        keepalive=config.keepalive_s,
        timeout=config.connect_timeout_s,
        tls_context=config.ssl_context(),
        # paho's own outgoing queue stays small: the publisher's buffers drop and count
        max_queued_outgoing_messages=64,
    )


def backoff_s(attempt: int, config: MqttConfig, rng: random.Random) -> float:
    """Capped exponential backoff with jitter: uniform in [min/2, min(max, min * 2**attempt)].

    The jitter spreads a fleet's reconnections after a ground-broker restart (AWS Architecture
    Blog, "Exponential Backoff and Jitter", 2015); the floor keeps a tight loop impossible.
    """
    cap = min(config.backoff_max_s, config.backoff_min_s * 2.0 ** min(attempt, 30))
    return rng.uniform(config.backoff_min_s / 2.0, cap)
