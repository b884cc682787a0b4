"""Configuration: defaults round-trip through TOML, and every error names its key."""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tomllib
from dataclasses import asdict, fields
from pathlib import Path

import pytest

from companion.cli.run import apply_overrides
from companion.config import ConfigError
from companion.mavlink.options import LinkOptions
from companion.service.config import ServiceConfig, config_from_dict, default_toml, load_config
from companion.telemetry.config import MqttConfig


def _options(cls: type, table: str = "") -> tuple[set[str], set[str]]:
    """The dotted keys of every option the file may hold, and the tables printed commented out."""
    keys: set[str] = set()
    commented: set[str] = set()
    for f in fields(cls):
        name = f"{table}.{f.name}" if table else f.name
        if "table" in f.metadata:
            sub_keys, sub_commented = _options(f.metadata["table"], name)
            keys |= sub_keys
            commented |= sub_commented | ({name} if f.metadata["commented"] else set())
        elif not f.metadata.get("internal"):
            keys.add(name)
    return keys, commented


def test_print_default_round_trips(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "companion", "config", "--print-default"],
        capture_output=True, text=True, check=True,
    ).stdout
    assert out == default_toml()
    path = tmp_path / "default.toml"
    path.write_text(out)
    # repr compares NaN defaults (e.g. init.heading_deg) as equal text
    assert repr(asdict(load_config(path))) == repr(asdict(ServiceConfig()))


KEY_LINE = re.compile(r"^(# )?([a-z][a-z0-9_]*) = ")


def test_every_printed_key_is_documented():
    """Every option of every section and nested table is printed, each under a comment line;
    the keys of a commented-out table ([telemetry.mqtt]) too, their docs above them."""
    expected, commented = _options(ServiceConfig)
    lines = default_toml().splitlines()
    printed, table = set(), ""
    for i, line in enumerate(lines):
        if line.startswith("["):
            table = line.strip("[]")
            continue
        match = KEY_LINE.match(line)
        if match is None or bool(match.group(1)) != (table in commented):
            continue  # a doc line of a live table that happens to read "word = ..."
        printed.add(f"{table}.{match.group(2)}")
        doc = lines[i - 1]
        assert doc.startswith("# ") and not (table in commented and KEY_LINE.match(doc)), line
    assert printed == expected
    assert {"link.connect", "nav.gate_probability", "vision.matcher.min_peak",
            "telemetry.mqtt.host"} <= printed
    assert "link.imu_gap_s" not in printed  # internal: set in code only


def test_commented_out_defaults_are_the_defaults(tmp_path):
    """Uncommenting the keys of [telemetry.mqtt] changes nothing: they print the defaults."""
    _, commented = _options(ServiceConfig)
    lines, table = [], ""
    for line in default_toml().splitlines():
        if line.startswith("["):
            table = line.strip("[]")
        match = KEY_LINE.match(line)
        lines.append(line[2:] if table in commented and match and match.group(1) else line)
    doc = tomllib.loads("\n".join(lines))
    assert set(doc["telemetry"]["mqtt"]) == {f.name for f in fields(MqttConfig)}
    assert config_from_dict(doc).telemetry == ServiceConfig().telemetry


@pytest.mark.parametrize(
    ("doc", "key"),
    [
        ({"link": {"imu_rate_hz": -5}}, "link.imu_rate_hz"),
        ({"link": {"imu_rate": 5}}, "link.imu_rate"),
        ({"link": {"component_id": 300}}, "link.component_id"),
        ({"link": {"connect": 14550}}, "link.connect"),
        ({"link": {"connect": "udp-in:1.2.3.4"}}, "link.connect"),
        ({"link": {"timeout_s": 0}}, "link.timeout_s"),
        ({"link": {"imu_gap_s": 0.2}}, "link.imu_gap_s"),  # internal: not a file option
        ({"output": {"message": "smoke_signals"}}, "output.message"),
        ({"output": {"rate_hz": True}}, "output.rate_hz"),
        ({"camera": {"mount_rpy_deg": [0, 1]}}, "camera.mount_rpy_deg"),
        ({"nav": {"gate_probability": 2.0}}, "nav.gate_probability"),
        ({"nav": {"no_such_param": 1.0}}, "nav.no_such_param"),
        ({"nav": {"vehicle_nhc": 1}}, "nav.vehicle_nhc"),
        ({"nav": {"lever_arm_gnss_body_m": [0.0, 1.0]}}, "nav.lever_arm_gnss_body_m"),
        ({"nav": {"vehicle_rest_window_s": 0.15}}, "nav.vehicle_rest_window_s"),
        ({"nav": []}, "nav"),
        ({"vision": {"matcher": {"min_peak": 1.5}}}, "vision.matcher.min_peak"),
        ({"vision": {"matcher": {"min_peak": 0.1, "min_verified_peak": 0.12}}},
         "vision.matcher.min_verified_peak"),
        ({"telemetry": {"mqtt": {"keepalive_s": 1}}}, "telemetry.mqtt.keepalive_s"),
        ({"health": {"ekf_source_set_vision": 1}}, "health.ekf_source_set_vision"),
        ({"vision": {"stale_s": float("nan")}}, "vision.stale_s"),
        ({"videos": {}}, "videos"),
        ({"init": {"mode": "magic"}}, "init.mode"),
    ],
)
def test_errors_name_the_key(doc, key):
    with pytest.raises(ConfigError) as info:
        config_from_dict(doc)
    assert info.value.key == key
    assert str(info.value).startswith(f"{key}: ")
    assert info.value.reason


def test_link_options_built_in_code_name_the_key():
    with pytest.raises(ConfigError) as info:
        LinkOptions(system_id=300)
    assert info.value.key == "link.system_id"
    with pytest.raises(ConfigError) as info:
        LinkOptions(connect="udpin:127.0.0.1:notaport")
    assert info.value.key == "link.connect" and "HOST:PORT" in info.value.reason


def test_connect_flag_is_checked_as_link_connect():
    args = argparse.Namespace(connect="udp-in:1.2.3.4", camera=None, map=None, record=None)
    with pytest.raises(ConfigError) as info:
        apply_overrides(ServiceConfig(), args)
    assert info.value.key == "link.connect"


def test_partial_file_keeps_other_defaults(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('[link]\nconnect = "udpin:127.0.0.1:14560"\n[nav]\nmax_imu_gap_s = 0.2\n')
    cfg = load_config(path)
    assert cfg.link.connect == "udpin:127.0.0.1:14560"
    assert cfg.nav.max_imu_gap_s == 0.2
    assert cfg.output.rate_hz == ServiceConfig().output.rate_hz


def test_unreadable_and_invalid_files(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[link\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_cli_check_reports_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[output]\nrate_hz = 0\n")
    proc = subprocess.run(
        [sys.executable, "-m", "companion", "config", "--check", str(bad)],
        capture_output=True, text=True,
    )
    assert proc.returncode == 2
    assert "output.rate_hz" in proc.stderr


@pytest.mark.parametrize("name", ["companion.toml", "px4.toml"])
def test_shipped_examples_validate(name):
    path = Path(__file__).resolve().parents[2] / "config" / name
    cfg = load_config(path)
    assert cfg.link.connect
