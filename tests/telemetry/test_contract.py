"""The wire contract: URL parser, validated configuration, schemas and their validator, and
the service bridge's health-to-event mapping."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
import pytest

from companion.telemetry import MqttConfig, TelemetryPublisher, parse_mqtt_url, payloads, topics
from companion.telemetry.bridge import TelemetryObserver, health_events
from companion.telemetry.schema import decode_message, load_schema, validate
from companion.types import NavState, VisionFix


@pytest.mark.parametrize(("url", "expected"), [
    ("mqtt://broker", ("broker", 1883, False, None, None)),
    ("mqtt://10.0.0.5:1884", ("10.0.0.5", 1884, False, None, None)),
    ("mqtts://gs.example.org", ("gs.example.org", 8883, True, None, None)),
    ("mqtts://uav7:s%40cret%3A1@gs:8884/", ("gs", 8884, True, "uav7", "s@cret:1")),
    ("mqtt://user@[::1]:1883", ("::1", 1883, False, "user", None)),
])
def test_parse_mqtt_url(url, expected):
    b = parse_mqtt_url(url)
    assert (b.host, b.port, b.tls, b.username, b.password) == expected


@pytest.mark.parametrize("url", [
    "http://broker", "broker:1883", "mqtt://", "mqtt://host:99999", "mqtt://host:abc",
    "mqtt://host/topic", "mqtt://host?x=1",
])
def test_parse_mqtt_url_rejects(url):
    with pytest.raises(ValueError, match="mqtt url"):
        parse_mqtt_url(url)


def test_config_from_dict_and_url_override(tmp_path):
    secret = tmp_path / "pw"
    secret.write_text("hunter2\n")
    cfg = MqttConfig.from_dict({"url": "mqtts://uav7@gs.local", "vehicle": "uav7",
                                "password_file": str(secret), "state_rate_hz": 2,
                                "ca_file": ""})
    assert (cfg.host, cfg.port, cfg.tls, cfg.username) == ("gs.local", 8883, True, "uav7")
    assert cfg.read_password() == "hunter2" and cfg.state_rate_hz == 2.0
    assert cfg.topic_root == "companion/uav7" and cfg.client_id == "companion-uav7"
    assert cfg.ssl_context() is not None
    plain = cfg.with_url("mqtt://127.0.0.1:1999")
    assert (plain.host, plain.port, plain.tls) == ("127.0.0.1", 1999, False)
    assert MqttConfig().vehicle  # the host name when not configured
    missing = MqttConfig.from_dict({"url": "mqtts://h", "vehicle": "v", "ca_file": "/nope.pem"})
    with pytest.raises(OSError, match=r"/nope\.pem"):
        missing.ssl_context()


@pytest.mark.parametrize(("table", "message"), [
    ({"port": 0}, "port"),
    ({"port": "1883"}, "port"),
    ({"vehicle": "a/b"}, "vehicle"),
    ({"vehicle": "uav+"}, "vehicle"),
    ({"topic_prefix": "fleet/#"}, "topic_prefix"),
    ({"state_rate_hz": 0}, "state_rate_hz"),
    ({"state_rate_hz": math.nan}, "state_rate_hz"),
    ({"backoff_min_s": 5, "backoff_max_s": 1}, "backoff_max_s"),
    ({"queue_size": 0}, "queue_size"),
    ({"tls": False, "ca_file": "/etc/ca.pem"}, "tls"),
    ({"cert_file": "c.pem", "tls": True}, "cert_file"),
    ({"password": "x"}, "username"),
    ({"keepalive_s": True}, "keepalive_s"),
    ({"brokr": "x"}, "unknown telemetry option"),
    ({"url": 5}, "url"),
])
def test_config_rejects(table, message):
    with pytest.raises(ValueError, match=message):
        MqttConfig.from_dict({"vehicle": "v", **table})


def test_event_vocabulary_and_qos_match_the_shipped_schemas():
    assert load_schema("events")["properties"]["kind"]["enum"] == list(topics.EVENT_KINDS)
    assert load_schema("events")["properties"]["severity"]["enum"] == list(topics.SEVERITIES)
    for name, spec in topics.TOPICS.items():
        schema = load_schema(name)
        assert f"QoS {spec.qos}" in schema["description"]
        assert ("not retained" not in schema["description"]) == spec.retain
        if name != "status":
            assert schema["properties"]["schema"]["const"] == spec.schema


def _state() -> NavState:
    return NavState(t_s=1.0, lat_deg=47.0, lon_deg=-99.0, height_m=600.0,
                    vel_ned_mps=np.zeros(3), q_nb=np.array([1.0, 0, 0, 0]), euler_rad=np.zeros(3),
                    accel_bias_mps2=np.zeros(3), gyro_bias_radps=np.zeros(3), cov=np.eye(15))


def test_validator_catches_what_the_schema_forbids():
    good = payloads.state_payload(_state(), "uav1", 0, 1.7e9)
    schema = load_schema("state")
    assert validate(good, schema) == []
    cases = {
        "lat_deg": (91.0, "maximum"),
        "vel_ned_mps": ([1.0, 2.0], "fewer than 3"),
        "seq": (1.5, "not of type integer"),
        "schema": ("companion/state/2", "is not"),
        "vehicle": ("a b", "does not match"),
        "health": ({"gnss": 3}, "not of type string"),
        "extra": (1, "unexpected property"),
    }
    for key, (value, why) in cases.items():
        errors = validate({**good, key: value}, schema)
        assert any(why in e for e in errors), (key, errors)
    assert any("missing 'lat_deg'" in e for e in validate(
        {k: v for k, v in good.items() if k != "lat_deg"}, schema))
    assert validate(True, {"type": "integer"})  # a bool is not a JSON integer
    with pytest.raises(ValueError, match="unsupported"):
        validate(1, {"oneOf": []})


def test_decode_message_rejects_non_json_constants():
    good = payloads.encode(payloads.state_payload(_state(), "uav1", 0, 1.7e9))
    assert decode_message("state", good)[1] == []
    assert decode_message("state", good.replace(b'"height_m":600.0', b'"height_m":NaN'))[1]
    assert decode_message("status", b"online") == ("online", [])
    assert decode_message("status", b"\xff")[1] == ["payload is not UTF-8"]
    assert decode_message("nope", b"{}")[1]


def test_health_events_for_transitions():
    kinds = lambda old, new: [k for k, _, _ in health_events(old, new)]  # noqa: E731
    good = {"gnss": "good", "vision": "ok", "filter": "ok"}
    assert kinds(None, good) == []
    assert kinds(good, {**good, "gnss": "lost"}) == ["gnss_lost"]
    assert kinds(good, {**good, "gnss": "spoof_suspected"}) == ["spoofing_suspected"]
    assert kinds({**good, "gnss": "spoof_suspected"}, good) == ["spoofing_cleared", "gnss_restored"]
    assert kinds({**good, "gnss": "lost"}, {**good, "gnss": "degraded"}) == ["gnss_restored"]
    assert kinds(good, {**good, "vision": "stale"}) == ["vision_lost"]
    assert kinds({**good, "vision": "stale"}, good) == ["vision_restored"]
    assert kinds(good, {**good, "filter": "diverged"}) == ["filter_diverged"]
    start = {"gnss": "lost", "vision": "off", "filter": "initialising"}
    assert kinds(None, start) == ["gnss_lost"]  # GNSS had been good: a loss
    # a start before the first fix is no loss, and the first fix no restoration
    first = [k for k, _, _ in health_events(None, start, gnss_seen=False)]
    first += [k for k, _, _ in health_events(start, {**start, "gnss": "good"}, False)]
    assert first == []
    assert [k for k, _, _ in health_events(start, {**start, "gnss": "spoof_suspected"},
                                           False)] == ["spoofing_suspected"]

    # an observer that saw a spoofing verdict first reports the loss and the recovery after it
    events = []

    class _Pub:
        def publish_event(self, kind, message, severity, t_s):
            events.append(kind)

        def publish_health(self, components, t_s):
            pass

    obs = TelemetryObserver(_Pub())
    for gnss in ("lost", "spoof_suspected", "lost", "good"):
        obs.health(0.0, {**start, "gnss": gnss})
    assert events == ["spoofing_suspected", "gnss_lost", "gnss_restored"]


@dataclass(frozen=True, slots=True)
class _Health:  # the shape of companion.service.health.Health
    gnss: str
    vision: str
    filter: str


def test_observer_feeds_the_publisher():
    now = [0.0]
    pub = TelemetryPublisher(MqttConfig.from_dict({"vehicle": "v"}), clock=lambda: now[0])
    obs = TelemetryObserver(pub)
    obs.health(0.0, _Health("good", "ok", "ok"))
    obs.output(_state(), True)
    obs.vision(VisionFix(t_s=1.0, ok=True, lat_deg=47.0, lon_deg=-99.0), accepted=False)
    obs.health(2.0, _Health("spoof_suspected", "ok", "ok"))
    queued = [json.loads(m.payload) for m in pub._events]
    assert [e["kind"] for e in queued] == ["spoofing_suspected"]
    assert queued[0]["severity"] == "critical"
    fix = json.loads(pub._stream[-1].payload)
    assert fix["ok"] is True and fix["accepted"] is False
    assert json.loads(pub._health.payload)["components"]["gnss"] == "spoof_suspected"
