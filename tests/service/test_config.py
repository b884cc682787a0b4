"""Configuration: defaults round-trip through TOML, and every error names its key."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from dataclasses import asdict
from pathlib import Path

import pytest

from companion.config import ConfigError
from companion.service.config import ServiceConfig, config_from_dict, default_toml, load_config


def test_print_default_round_trips(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "companion", "config", "--print-default"],
        capture_output=True, text=True, check=True,
    ).stdout
    assert out == default_toml()
    path = tmp_path / "default.toml"
    path.write_text(out)
    cfg = load_config(path)
    # repr compares NaN defaults (e.g. init.heading_deg) as equal text
    assert repr(asdict(cfg)) == repr(asdict(ServiceConfig()))
    # every option of every section is present and documented in the printed file
    doc = tomllib.loads(out)
    for section, values in asdict(ServiceConfig()).items():
        assert set(doc[section]) == set(values), section


@pytest.mark.parametrize(
    ("doc", "key"),
    [
        ({"link": {"imu_rate_hz": -5}}, "link.imu_rate_hz"),
        ({"link": {"imu_rate": 5}}, "link.imu_rate"),
        ({"link": {"component_id": 300}}, "link.component_id"),
        ({"link": {"connect": 14550}}, "link.connect"),
        ({"output": {"message": "smoke_signals"}}, "output.message"),
        ({"output": {"rate_hz": True}}, "output.rate_hz"),
        ({"camera": {"mount_rpy_deg": [0, 1]}}, "camera.mount_rpy_deg"),
        ({"nav": {"gate_probability": 2.0}}, "nav.gate_probability"),
        ({"nav": {"no_such_param": 1.0}}, "nav.no_such_param"),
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
