"""MQTT telemetry configuration: a broker URL parser and one validated, frozen section.

The service's ``--mqtt URL`` option goes through :func:`parse_mqtt_url` (a ``ValueError`` naming
the URL); the ``[telemetry.mqtt]`` table of the TOML file goes through
:meth:`MqttConfig.from_dict`, whose ``ConfigError`` names the key within the table, so a typo
fails at start-up instead of silently disabling telemetry in flight. ``MqttConfig`` is a section
of the configuration kit (``companion.config``): every field carries its documentation.
"""

from __future__ import annotations

import math
import re
import socket
import ssl
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, get_type_hints
from urllib.parse import unquote, urlsplit

from companion.config import ConfigError, check_type, option

DEFAULT_PORTS = {"mqtt": 1883, "mqtts": 8883}
# A topic level may not hold the MQTT wildcards or separator (MQTT 3.1.1 section 4.7).
_LEVEL_RE = re.compile(r"^[^/+#\s]+$")


def topic_level(value: str, key: str) -> str:
    """Return ``value`` if it is usable as one MQTT topic level, else raise ConfigError."""
    if not isinstance(value, str) or not _LEVEL_RE.match(value):
        raise ConfigError(key, f"{value!r} must be one non-empty topic level (no / + # space)")
    return value


def default_vehicle_id() -> str:
    """The host name made topic-safe: each companion computer of a fleet is named differently."""
    name = re.sub(r"[^A-Za-z0-9_.-]", "_", socket.gethostname().split(".")[0])
    return name or "vehicle"


@dataclass(frozen=True)
class BrokerUrl:
    """The parts of ``mqtt://[user[:pass]@]host[:port]`` / ``mqtts://...``."""

    host: str
    port: int
    tls: bool
    username: str | None = None
    password: str | None = None


def parse_mqtt_url(url: str) -> BrokerUrl:
    """Parse a broker URL; user and password may be percent-encoded (``%40`` for ``@``)."""
    parts = urlsplit(url.strip())
    if parts.scheme not in DEFAULT_PORTS:
        raise ValueError(f"mqtt url {url!r}: scheme must be mqtt:// or mqtts://")
    if not parts.hostname:
        raise ValueError(f"mqtt url {url!r}: no host")
    if parts.path not in ("", "/") or parts.query or parts.fragment:
        raise ValueError(f"mqtt url {url!r}: a broker URL has no path, query or fragment")
    try:
        port = parts.port or DEFAULT_PORTS[parts.scheme]
    except ValueError as exc:  # urllib raises on a non-numeric or out-of-range port
        raise ValueError(f"mqtt url {url!r}: {exc}") from None
    return BrokerUrl(
        host=parts.hostname,
        port=port,
        tls=parts.scheme == "mqtts",
        username=unquote(parts.username) if parts.username is not None else None,
        password=unquote(parts.password) if parts.password is not None else None,
    )


@dataclass(frozen=True)
class MqttConfig:
    """Where and how the publisher talks to its broker; every field is checked in ``validate``."""

    host: str = option("127.0.0.1", "broker host name or address")
    port: int = option(1883, "broker port (1883 plain, 8883 TLS)")
    tls: bool = option(False, "TLS to the broker (certificate and host name verified)")
    ca_file: str = option("", "CA bundle verifying the broker; empty with tls = the system's")
    cert_file: str = option("", "client certificate for mutual TLS (with key_file)")
    key_file: str = option("", "the client certificate's private key")
    tls_insecure: bool = option(False, "skip the host-name check (test brokers only)")
    username: str = option("", "broker user name")
    password: str = option("", "broker password (password_file keeps it out of this file)")
    password_file: str = option("", "file holding the password, read at each connection "
                                    "(trailing newline stripped)")
    vehicle: str = option("", "topic level companion/<vehicle>/... (no / + # or spaces); "
                              "empty = the host name")
    topic_prefix: str = option("companion", "first topic level(s)")
    client_id: str = option("", "MQTT client id; empty = companion-<vehicle>")
    keepalive_s: int = option(15, "MQTT keepalive (s): a dead link is noticed and the Will "
                                  "fires within 1.5 x this")
    connect_timeout_s: float = option(5.0, "connect and QoS-1 acknowledgement timeout (s)")
    state_rate_hz: float = option(5.0, "rate limit of the state topic")
    health_period_s: float = option(1.0, "unchanged health is republished at most this often (s)")
    queue_size: int = option(256, "state and fix messages buffered while the broker is away "
                                  "(oldest dropped)")
    event_queue_size: int = option(128, "events buffered apart from them, so a state flood never "
                                        "drops one")
    backoff_min_s: float = option(0.5, "reconnection delay after the n-th failure in a row: "
                                       "uniform in [min/2, min(max, min x 2^n)] (s)")
    backoff_max_s: float = option(30.0, "cap of the reconnection delay (s)")

    def __post_init__(self) -> None:
        if not self.vehicle:
            object.__setattr__(self, "vehicle", default_vehicle_id())
        if not self.client_id:
            object.__setattr__(self, "client_id", f"companion-{self.vehicle}")
        self.validate()

    def validate(self) -> None:
        """Raise ConfigError naming the first bad field and why."""
        if not self.host or any(c.isspace() for c in self.host):
            raise ConfigError("host", f"{self.host!r} is not a host name")
        if not 1 <= self.port <= 65535:
            raise ConfigError("port", f"{self.port} is not in 1..65535")
        topic_level(self.vehicle, "vehicle")
        for level in self.topic_prefix.split("/"):
            topic_level(level, "topic_prefix")
        if not 5 <= self.keepalive_s <= 3600:
            raise ConfigError("keepalive_s", f"{self.keepalive_s} is not in 5..3600")
        for name in ("connect_timeout_s", "state_rate_hz", "health_period_s", "backoff_min_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(name, f"{value} must be a finite number > 0")
        if not (math.isfinite(self.backoff_max_s) and self.backoff_max_s >= self.backoff_min_s):
            raise ConfigError("backoff_max_s", f"{self.backoff_max_s} must be >= backoff_min_s")
        for name in ("queue_size", "event_queue_size"):
            if not 1 <= getattr(self, name) <= 100_000:
                raise ConfigError(name, f"{getattr(self, name)} is not in 1..100000")
        if bool(self.cert_file) != bool(self.key_file):
            raise ConfigError("cert_file/key_file",
                              "give both for a client certificate, or neither")
        if (self.ca_file or self.cert_file or self.tls_insecure) and not self.tls:
            raise ConfigError("tls",
                              "ca_file, cert_file and tls_insecure need tls = true (mqtts://)")
        if self.password and self.password_file:
            raise ConfigError("password/password_file", "give one, not both")
        if (self.password or self.password_file) and not self.username:
            raise ConfigError("username", "a password needs a username")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MqttConfig:
        """Build from a TOML table; ``url`` (optional) fills host/port/tls/credentials first.
        Errors are ``ConfigError`` naming the key within the table."""
        data = dict(data)
        hints = get_type_hints(cls)
        merged: dict[str, Any] = {}
        url = data.pop("url", None)
        if url is not None:
            url = check_type("url", url, str)
            try:
                merged.update(_url_fields(parse_mqtt_url(url)))
            except ValueError as exc:  # parse_mqtt_url names the URL, not the key
                raise ConfigError("url", str(exc)) from exc
        for key, value in data.items():
            if key not in hints:
                names = ", ".join(["url", *hints])
                raise ConfigError(key, f"unknown telemetry option (known: {names})")
            merged[key] = check_type(key, value, hints[key])
        return cls(**merged)

    def with_url(self, url: str) -> MqttConfig:
        """This configuration with the broker of ``url`` (the ``--mqtt URL`` option)."""
        return replace(self, **_url_fields(parse_mqtt_url(url)))

    @property
    def topic_root(self) -> str:
        """``<prefix>/<vehicle>``: every topic of this vehicle lives below it."""
        return f"{self.topic_prefix}/{self.vehicle}"

    def read_password(self) -> str | None:
        """The password, from ``password_file`` if one is set (trailing newline stripped)."""
        if self.password_file:
            return Path(self.password_file).read_text(encoding="utf-8").rstrip("\r\n")
        return self.password or None

    def ssl_context(self) -> ssl.SSLContext | None:
        """A verifying TLS client context for ``tls``, or None for plain TCP."""
        if not self.tls:
            return None
        try:
            context = ssl.create_default_context(cafile=self.ca_file or None)
            if self.cert_file:
                context.load_cert_chain(self.cert_file, self.key_file)
        except OSError as exc:  # FileNotFoundError does not name the file by itself
            files = ", ".join(f for f in (self.ca_file, self.cert_file, self.key_file) if f)
            raise OSError(f"TLS files ({files}): {exc.strerror or exc}") from exc
        if self.tls_insecure:
            context.check_hostname = False
        return context


def _url_fields(broker: BrokerUrl) -> dict[str, Any]:
    out: dict[str, Any] = {"host": broker.host, "port": broker.port, "tls": broker.tls}
    if broker.username is not None:
        out["username"] = broker.username
    if broker.password is not None:
        out["password"] = broker.password
    return out

