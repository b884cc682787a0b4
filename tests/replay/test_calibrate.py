"""Installation calibration helpers on synthetic data with known answers, and on the drive."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import cumulative_trapezoid
from scipy.spatial.transform import Rotation

from companion.replay.calibrate import (
    allan_deviation,
    mount_rotation,
    no_slip_offset_m,
    regular_sample_times,
    time_offset_s,
    vehicle_specific_force,
)


def test_allan_deviation_of_white_noise() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(0.0, 0.5, (200_000, 2))
    for tau in (0.01, 0.1, 1.0):
        density = allan_deviation(x, 0.01, tau) * math.sqrt(tau)
        assert density == pytest.approx(0.5 * math.sqrt(0.01), rel=0.08)
    with pytest.raises(ValueError, match="clusters"):
        allan_deviation(x[:100], 0.01, 1.0)


def test_time_offset_recovers_a_known_lag() -> None:
    t = np.arange(0.0, 60.0, 0.01)
    sig = np.sin(0.7 * t) + 0.5 * np.sin(2.3 * t + 1.0)
    lag, corr = time_offset_s(t - 0.12, sig, t[::25], sig[::25], max_lag_s=0.5, step_s=0.001)
    assert lag == pytest.approx(0.12, abs=0.002) and corr > 0.999


def test_mount_rotation_recovers_a_known_rotation() -> None:
    rng = np.random.default_rng(1)
    c_sv = Rotation.from_euler("xyz", [180.0, 0.0, 180.0], degrees=True) * \
        Rotation.from_euler("ZYX", [5.35, -6.79, 0.0], degrees=True).inv()
    f_v = np.column_stack([rng.normal(0, 1.5, 500), rng.normal(0, 2.0, 500),
                           -9.8 + rng.normal(0, 0.3, 500)])
    f_s = c_sv.apply(f_v) + rng.normal(0, 0.05, (500, 3))
    c, resid = mount_rotation(f_s, f_v)
    err = Rotation.from_matrix(c) * c_sv.inv()
    assert np.degrees(err.magnitude()) < 0.1 and resid < 0.1


def test_vehicle_specific_force_of_a_turn() -> None:
    t = np.arange(0.0, 20.0, 0.25)
    w, v = 0.1, 10.0  # rad/s, m/s: centripetal 1 m/s^2 to the right for a right turn
    vel = np.column_stack([v * np.cos(w * t), v * np.sin(w * t), np.zeros_like(t)])
    f_v, course = vehicle_specific_force(vel, t, 9.8)
    mid = slice(2, -2)
    assert f_v[mid, 0] == pytest.approx(0.0, abs=0.02)
    assert f_v[mid, 1] == pytest.approx(1.0, abs=0.02)
    assert f_v[mid, 2] == pytest.approx(-9.8, abs=1e-6)
    assert course[4] == pytest.approx(w * t[4])


def test_regular_sample_times_remove_stamp_jitter_but_keep_gaps() -> None:
    rng = np.random.default_rng(2)
    true = np.concatenate([np.arange(0, 1000) * 0.01, 10.5 + np.arange(0, 500) * 0.01])
    stamps = np.round((true + rng.uniform(-0.0015, 0.0015, len(true))) * 1000) / 1000
    t = regular_sample_times(stamps)
    assert np.max(np.abs(t - true)) < 3e-4
    assert t[1000] - t[999] == pytest.approx(0.51, abs=1e-3)


@pytest.fixture(scope="module")
def bench():
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools"))
    try:
        import bench_real
    finally:
        sys.path.pop(0)
    return bench_real


@pytest.fixture(scope="module")
def drive(bench):
    folder = bench.DATA
    if not (folder / "imu_1934.csv").exists():
        pytest.skip(f"{folder} absent (shared data not available)")
    return bench.load_drive(folder)


def test_drive_installation_matches_upstream(drive) -> None:
    """The real drive: time offset and mounting worked out from the data land near upstream's
    stated values (-0.125 s; 0/-6.79/5.35 deg)."""
    c = drive.calib
    assert c["time_offset_s"] == pytest.approx(-0.125, abs=0.02) and c["time_offset_corr"] > 0.99
    roll, pitch, yaw = c["mount_rpy_deg"]
    assert abs(roll) < 1.0 and pitch == pytest.approx(-6.79, abs=1.0)
    assert yaw == pytest.approx(5.35, abs=1.0)
    assert c["clock_rate_ppm"] == pytest.approx(12.7, abs=2.0)


def test_degraded_gnss_is_seeded_with_outages_and_stated_errors(bench, drive) -> None:
    fixes = bench.degraded_gnss(drive, bench.Degradation(), seed=5)
    again = bench.degraded_gnss(drive, bench.Degradation(), seed=5)
    assert [f.lat_deg for f in fixes] == [f.lat_deg for f in again]
    t = np.array([f.t_s for f in fixes])
    assert np.all(np.diff(t) >= 1.0 - 1e-6)
    for a, b in bench.OUTAGES_S:
        assert not np.any((t >= a) & (t < b))
    truth = bench.truth_reference(drive)
    idx = np.searchsorted(truth.t_s, t - 1e-6)
    d_north = np.radians(np.array([f.lat_deg for f in fixes]) - truth.lat_deg[idx]) * 6.37e6
    assert 1.5 < float(np.std(d_north)) < 3.5  # Gauss-Markov sigma 2.5 m


def test_no_slip_offset_of_a_bicycle_model() -> None:
    """A point 1.3 m ahead of a non-slipping rear axle: course = heading + atan(d w / v); the
    fit recovers d from the course and a noisy, biased yaw rate."""
    rng = np.random.default_rng(4)
    t = np.arange(0.0, 300.0, 0.25)
    w = 0.3 * np.sin(2 * np.pi * t / 17.0) * np.sin(2 * np.pi * t / 5.0)
    v = 9.0 + 4.0 * np.sin(2 * np.pi * t / 41.0)
    heading = cumulative_trapezoid(w, t, initial=0.0)  # centred, as the fit's gradients
    course = heading + np.arctan(1.3 * w / v)
    d, sd = no_slip_offset_m(t, course, v, w + 0.002 + rng.normal(0, 0.005, len(t)),
                             np.ones(len(t), dtype=bool))
    assert d == pytest.approx(1.3, abs=3 * sd) and sd < 0.1


def test_drive_imu_sits_over_its_no_slip_point(drive) -> None:
    """The real drive: the IMU/antenna course follows the yaw rate without a slip term, so its
    point is the no-slip point to a few cm (the NHC lever arm of bench_real is zero)."""
    c = drive.calib
    assert abs(c["nhc_lever_x_m"]) < 3 * c["nhc_lever_x_sigma_m"] + 0.05
    assert c["nhc_lever_x_sigma_m"] < 0.05 and c["nhc_roll_lever_rms_mps"] < 0.05


def test_drive_zaru_noise_is_measured_per_axis(drive) -> None:
    """The real drive: the 0.1 s gyro means at rest spread least about the vertical axis (the
    idling engine rocks the roof in roll and pitch), so ZARU's noise is per axis, not one
    number (0.13, 0.21, 0.04 deg/s here)."""
    x, y, z = drive.calib["zaru_sigma_body_dps"]
    assert 0.0 < z < 0.1 and z < x / 2 and z < y / 2
