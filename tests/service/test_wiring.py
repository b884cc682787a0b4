"""Telemetry and recorder configuration as the service and its commands read them."""

from __future__ import annotations

import subprocess
import sys

import pytest

from companion.config import ConfigError
from companion.service.config import ServiceConfig, config_from_dict, mqtt_config
from companion.service.observers import FanOut
from companion.telemetry import topics


def test_telemetry_table_is_validated_at_load():
    with pytest.raises(ConfigError) as err:
        config_from_dict({"telemetry": {"mqtt": {"prot": 1883}}})
    assert err.value.key == "telemetry.mqtt.prot"
    with pytest.raises(ConfigError) as err:
        config_from_dict({"telemetry": {"mqtt": {"url": "http://ground"}}})
    assert err.value.key == "telemetry.mqtt.url"
    assert "scheme" in str(err.value)


def test_mqtt_config_from_table_and_flag():
    assert mqtt_config(ServiceConfig()) is None  # off, no flag
    table = {"url": "mqtt://ground:1999", "vehicle": "uav7"}
    cfg = config_from_dict({"telemetry": {"enabled": True, "mqtt": table}})
    mqtt = mqtt_config(cfg)
    assert (mqtt.host, mqtt.port, mqtt.vehicle) == ("ground", 1999, "uav7")
    flagged = mqtt_config(cfg, "mqtts://pilot@other")  # the flag's broker, the table's vehicle
    assert (flagged.host, flagged.port, flagged.tls, flagged.username, flagged.vehicle) == (
        "other", 8883, True, "pilot", "uav7")
    with pytest.raises(ConfigError) as err:
        mqtt_config(ServiceConfig(), "mqtt://host:99999")
    assert err.value.key == "--mqtt"


def test_recorder_section_is_the_recorders_own():
    cfg = config_from_dict({"recorder": {"enabled": True, "directory": "/tmp/r",
                                         "segment_mb": 8}})
    assert cfg.recorder.segment_bytes == 8 * 1024 * 1024
    with pytest.raises(ConfigError) as err:
        config_from_dict({"recorder": {"segment_mb": 100, "budget_mb": 150}})
    assert err.value.key == "recorder.budget_mb"


def test_config_check_names_a_telemetry_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[telemetry]\nenabled = true\n[telemetry.mqtt]\nkeepalive_s = 1\n')
    proc = subprocess.run([sys.executable, "-m", "companion", "config", "--check", str(bad)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert "telemetry.mqtt.keepalive_s" in proc.stderr


@pytest.mark.parametrize("command", ["run", "sim"])
def test_bad_mqtt_flag_exits_2(command):
    proc = subprocess.run([sys.executable, "-m", "companion", command, "--mqtt", "ftp://x"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "--mqtt" in proc.stderr and "scheme" in proc.stderr


def test_recording_event_kinds_are_in_the_vocabulary():
    assert {"recording_started", "recording_stopped"} <= set(topics.EVENT_KINDS)


class _Broken:
    def output(self, state, sent):
        raise RuntimeError("boom")


class _Counting:
    def __init__(self) -> None:
        self.n = 0

    def output(self, state, sent):
        self.n += 1


def test_fan_out_survives_a_failing_observer():
    counting = _Counting()
    fan = FanOut(_Broken(), counting)
    for _ in range(3):
        fan.output(None, True)
    assert counting.n == 3
    assert fan.errors["_Broken.output"] == 3
