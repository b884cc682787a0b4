"""MQTT telemetry configuration: a broker URL parser and one validated, frozen dataclass.

The service's ``--mqtt URL`` option goes through :func:`parse_mqtt_url`; the ``[telemetry]``
table of the TOML file goes through :meth:`MqttConfig.from_dict`. Both reject bad input with a
``ValueError`` naming the key, so a typo fails at start-up instead of silently disabling
telemetry in flight.
"""

from __future__ import annotations

import math
import re
import socket
import ssl
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any
from urllib.parse import unquote, urlsplit

DEFAULT_PORTS = {"mqtt": 1883, "mqtts": 8883}
# A topic level may not hold the MQTT wildcards or separator (MQTT 3.1.1 section 4.7).
_LEVEL_RE = re.compile(r"^[^/+#\s]+$")


def topic_level(value: str, key: str) -> str:
    """Return ``value`` if it is usable as one MQTT topic level, else raise ValueError."""
    if not isinstance(value, str) or not _LEVEL_RE.match(value):
        raise ValueError(f"{key}: {value!r} must be one non-empty topic level (no / + # space)")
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

    host: str = "127.0.0.1"
    port: int = 1883
    tls: bool = False
    ca_file: str = ""  # empty with tls = the system trust store
    cert_file: str = ""  # client certificate (mutual TLS), with key_file
    key_file: str = ""
    tls_insecure: bool = False  # skip host-name verification (test brokers only)
    username: str = ""
    password: str = ""
    password_file: str = ""  # read at connect time; keeps the secret out of the TOML file
    vehicle: str = ""  # topic level companion/<vehicle>/...; empty = the host name
    topic_prefix: str = "companion"
    client_id: str = ""  # empty = "companion-<vehicle>"
    keepalive_s: int = 15
    connect_timeout_s: float = 5.0
    state_rate_hz: float = 5.0  # the state topic is limited to this rate inside the publisher
    health_period_s: float = 1.0  # unchanged health is republished at most this often
    queue_size: int = 256  # state+fix messages buffered while the broker is away
    event_queue_size: int = 128  # events are buffered separately so a state flood never drops them
    backoff_min_s: float = 0.5
    backoff_max_s: float = 30.0

    def __post_init__(self) -> None:
        if not self.vehicle:
            object.__setattr__(self, "vehicle", default_vehicle_id())
        if not self.client_id:
            object.__setattr__(self, "client_id", f"companion-{self.vehicle}")
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first bad field and why."""
        if not self.host or any(c.isspace() for c in self.host):
            raise ValueError(f"host: {self.host!r} is not a host name")
        if not 1 <= self.port <= 65535:
            raise ValueError(f"port: {self.port} is not in 1..65535")
        topic_level(self.vehicle, "vehicle")
        for level in self.topic_prefix.split("/"):
            topic_level(level, "topic_prefix")
        if not 5 <= self.keepalive_s <= 3600:
            raise ValueError(f"keepalive_s: {self.keepalive_s} is not in 5..3600")
        for name in ("connect_timeout_s", "state_rate_hz", "health_period_s", "backoff_min_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: {value} must be a finite number > 0")
        if not (math.isfinite(self.backoff_max_s) and self.backoff_max_s >= self.backoff_min_s):
            raise ValueError(f"backoff_max_s: {self.backoff_max_s} must be >= backoff_min_s")
        for name in ("queue_size", "event_queue_size"):
            if not 1 <= getattr(self, name) <= 100_000:
                raise ValueError(f"{name}: {getattr(self, name)} is not in 1..100000")
        if bool(self.cert_file) != bool(self.key_file):
            raise ValueError("cert_file/key_file: give both for a client certificate, or neither")
        if (self.ca_file or self.cert_file or self.tls_insecure) and not self.tls:
            raise ValueError("tls: ca_file, cert_file and tls_insecure need tls = true (mqtts://)")
        if self.password and self.password_file:
            raise ValueError("password/password_file: give one, not both")
        if (self.password or self.password_file) and not self.username:
            raise ValueError("username: a password needs a username")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MqttConfig:
        """Build from a TOML table; ``url`` (optional) fills host/port/tls/credentials first."""
        data = dict(data)
        known = {f.name: f for f in fields(cls)}
        merged: dict[str, Any] = {}
        url = data.pop("url", None)
        if url is not None:
            if not isinstance(url, str):
                raise ValueError(f"url: {url!r} is not a string")
            merged.update(_url_fields(parse_mqtt_url(url)))
        for key, value in data.items():
            if key not in known:
                names = ", ".join(["url", *known])
                raise ValueError(f"{key}: unknown telemetry option (known: {names})")
            merged[key] = _check_type(key, value, type(getattr(cls, key)))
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


def _check_type(key: str, value: Any, kind: type) -> Any:
    """TOML values arrive typed; accept ints for floats, refuse everything else that differs."""
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if kind is int and isinstance(value, bool):
        raise ValueError(f"{key}: {value!r} is not an integer")
    if not isinstance(value, kind):
        raise ValueError(f"{key}: {value!r} is not of type {kind.__name__}")
    return value
