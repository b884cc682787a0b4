"""A compass-less autopilot's yaw offset measured from GNSS against the specific force; a log
whose MAG reads zero has its ATT yaw turned by it, or says it could not be measured."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from companion.logs import read_log
from companion.logs.heading import measure_heading_offset
from companion.nav.rotations import euler_to_dcm
from tests.support.logfiles import write_dataflash

G_MPS2 = 9.81


def _flight(offset_deg: float, seed: int = 1, accel_mps2: float = 1.5):
    """A vehicle swinging N and E (sinusoidal accelerations), yawing slowly, tilted a little;
    its autopilot's yaw is the true one minus ``offset_deg``."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 60.0, 0.02)
    acc_n = np.stack([accel_mps2 * np.sin(0.7 * t), accel_mps2 * np.cos(0.45 * t),
                      np.zeros_like(t)], axis=1)
    euler = np.stack([0.05 * np.sin(0.3 * t), 0.04 * np.cos(0.2 * t), 0.4 + 0.01 * t], axis=1)
    f_body = np.array([euler_to_dcm(*e).T @ (a - [0.0, 0.0, G_MPS2])
                       for e, a in zip(euler, acc_n, strict=True)])
    f_body += rng.normal(0.0, 0.3, f_body.shape)  # vibration
    vel = np.cumsum(acc_n * 0.02, axis=0)
    gi = np.arange(0, len(t), 10)  # 5 Hz GNSS
    gvel = vel[gi] + rng.normal(0.0, 0.1, (len(gi), 3))
    att_i = np.arange(0, len(t), 5)
    att = euler[att_i] - [0.0, 0.0, math.radians(offset_deg)]
    return t, f_body, t[att_i], att, t[gi], gvel


@pytest.mark.parametrize("offset_deg", [75.0, -120.0, 5.0])
def test_offset_is_measured_from_motion(offset_deg: float) -> None:
    found = measure_heading_offset(*_flight(offset_deg))
    assert found is not None and found.windows >= 5 and found.agreement > 0.9
    error = math.remainder(found.offset_rad - math.radians(offset_deg), 2 * math.pi)
    assert abs(math.degrees(error)) < 3.0


def test_no_motion_no_offset() -> None:
    assert measure_heading_offset(*_flight(75.0, accel_mps2=0.0)) is None


def test_zero_compass_log_says_its_yaw_is_not_a_heading(tmp_path: Path) -> None:
    d = read_log(write_dataflash(tmp_path / "nomag.BIN", era=3, seconds=10.0, zero_mag=True))
    issues = [i.what for i in d.issues if i.where == "MAG"]
    assert issues and "the autopilot's yaw is not a heading" in issues[0]
    assert "too little motion" in issues[0] and "yaw_offset_rad" not in d.meta
    with_mag = read_log(write_dataflash(tmp_path / "mag.BIN", era=3, seconds=10.0))
    assert not [i for i in with_mag.issues if i.where == "MAG"]
