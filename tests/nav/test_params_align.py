"""NavParams defaults and validation; initial alignment."""

import math

import numpy as np
import pytest

from companion.config import ConfigError
from companion.nav.align import (
    align_from_gnss,
    align_static,
    heading_from_course,
    level_from_accel,
)
from companion.nav.filter import NavFilter
from companion.nav.params import NavParams
from companion.nav.rotations import euler_to_dcm
from companion.types import GnssFix


def test_defaults_are_table_1_in_si() -> None:
    p = NavParams()
    assert p.gnss_pos_var_ned_m2 == (25.0, 36.0, 100.0)
    assert p.gnss_vel_var_m2ps2 == 2.5e-3
    assert p.optical_heading_var_rad2 == 1.225e-5
    assert (p.accel_noise_psd, p.gyro_noise_psd) == (9e-6, 6e-8)
    assert (p.accel_bias_var_m2ps4, p.accel_bias_tau_s) == (1e-4, 1e4)
    # 1.3e5 (deg/h)^2 -> (rad/s)^2; sigma 360.6 deg/h
    assert math.degrees(math.sqrt(p.gyro_bias_var_rad2ps2)) * 3600 == pytest.approx(360.555, 1e-5)
    assert p.gyro_bias_tau_s == 2000.0


def test_dict_round_trip() -> None:
    p = NavParams(lever_arm_gnss_body_m=(0.1, 0.0, -0.2), gate_probability=0.999)
    d = p.to_dict()
    assert d["lever_arm_gnss_body_m"] == [0.1, 0.0, -0.2]
    assert NavParams.from_dict(d) == p


@pytest.mark.parametrize(
    ("d", "key"),
    [
        ({"gnss_vel_var_m2ps2": -1.0}, "gnss_vel_var_m2ps2"),
        ({"gate_probability": 1.5}, "gate_probability"),
        ({"discretization": "rk4"}, "discretization"),
        ({"gnss_pos_var_ned_m2": [1.0, 2.0]}, "gnss_pos_var_ned_m2"),
        ({"lever_arm_camera_body_m": "abc"}, "lever_arm_camera_body_m"),
        ({"lever_arm_gnss_body_m": ["0.1", 0, 0]}, "lever_arm_gnss_body_m"),  # a TOML string
        ({"init_pos_sigma_ned_m": [True, 1, 1]}, "init_pos_sigma_ned_m"),
        ({"accel_noise_psd": float("nan")}, "accel_noise_psd"),
        ({"max_imu_gap_s": "0.1"}, "max_imu_gap_s"),
        ({"integrity_window": 2.5}, "integrity_window"),
        ({"no_such_key": 1}, "no_such_key"),
    ],
)
def test_from_dict_error_names_the_key(d: dict, key: str) -> None:
    with pytest.raises(ValueError, match=rf"^{key}: ") as info:
        NavParams.from_dict(d)
    assert isinstance(info.value, ConfigError) and info.value.key == key  # relative to [nav]


def test_level_from_accel_recovers_roll_pitch() -> None:
    rng = np.random.default_rng(0)
    roll, pitch = 0.05, -0.12
    f_b = euler_to_dcm(roll, pitch, 1.0).T @ np.array([0.0, 0.0, -9.81])
    samples = f_b + rng.normal(0.0, 0.03, (500, 3))
    r, p = level_from_accel(samples)
    assert abs(r - roll) < 1e-3 and abs(p - pitch) < 1e-3
    with pytest.raises(ValueError, match="not stationary"):
        level_from_accel(np.array([0.0, 0.0, -2.0]))
    with pytest.raises(ValueError, match="finite"):
        level_from_accel(np.array([0.0, np.nan, -9.8]))


def test_heading_from_course() -> None:
    assert heading_from_course(np.array([10.0, 10.0, 0.0])) == pytest.approx(math.pi / 4)
    assert heading_from_course(np.array([1.0, 1.0, 0.0])) is None
    assert heading_from_course(np.array([np.nan, 1.0, 0.0])) is None


def test_align_static_and_from_gnss() -> None:
    f = NavFilter()
    f_b = euler_to_dcm(0.02, 0.01, 0.0).T @ np.array([0.0, 0.0, -9.81])
    align_static(f, 1.0, 0.88, 0.53, 120.0, f_b, heading_rad=0.7)
    e = f.state().euler_rad
    assert np.allclose(e, [0.02, 0.01, 0.7], atol=1e-9)
    g = NavFilter()
    slow = GnssFix(2.0, 50.0, 30.0, 200.0, np.array([0.5, 0.0, 0.0]), sigma_h_m=1.5)
    assert not align_from_gnss(g, slow)
    fix = GnssFix(2.0, 50.0, 30.0, 200.0, np.array([0.0, -15.0, 1.0]), sigma_h_m=1.5)
    assert align_from_gnss(g, fix)
    s = g.state()
    assert s.euler_rad[2] == pytest.approx(-math.pi / 2)
    assert s.cov[0, 0] == pytest.approx(2.25) and s.cov[2, 2] == pytest.approx(100.0)
    assert np.allclose(s.vel_ned_mps, [0.0, -15.0, 1.0])


def test_initialize_rejects_bad_input() -> None:
    f = NavFilter()
    with pytest.raises(ValueError, match="finite"):
        f.initialize(0.0, math.nan, 0.5, 0.0, np.zeros(3), np.array([1.0, 0, 0, 0]))
    with pytest.raises(ValueError, match="pole"):
        f.initialize(0.0, math.pi / 2, 0.5, 0.0, np.zeros(3), np.array([1.0, 0, 0, 0]))
    with pytest.raises(ValueError, match="zero norm"):
        f.initialize(0.0, 0.8, 0.5, 0.0, np.zeros(3), np.zeros(4))
