"""Unit scaling of autopilot messages against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.mavlink._pymavlink import mavlink
from companion.mavlink.decode import (
    GnssOptions,
    Rejected,
    decode_attitude,
    decode_global_origin,
    decode_gps_raw_int,
    decode_imu,
    gps_time_boot_s,
)


def test_raw_imu_milli_g_and_milliradians():
    msg = mavlink.MAVLink_raw_imu_message(1_234_567, 100, -200, -1000, 10, -20, 500, 0, 0, 0)
    r = decode_imu(msg)
    assert r.source == "RAW_IMU"
    assert r.time_boot_s == pytest.approx(1.234567)
    # 100 mG = 0.1 × 9.80665 m/s², -1000 mG = -9.80665 m/s²
    np.testing.assert_allclose(r.accel_body_mps2, [0.980665, -1.96133, -9.80665], rtol=1e-12)
    np.testing.assert_allclose(r.gyro_radps, [0.010, -0.020, 0.500], rtol=1e-12)


def test_scaled_imu_same_units_with_time_boot_ms():
    msg = mavlink.MAVLink_scaled_imu_message(4321, 0, 0, -1000, 0, 1000, 0, 0, 0, 0)
    r = decode_imu(msg)
    assert r.time_boot_s == pytest.approx(4.321)
    np.testing.assert_allclose(r.accel_body_mps2, [0, 0, -9.80665])
    np.testing.assert_allclose(r.gyro_radps, [0, 1.0, 0])


def test_highres_imu_is_si():
    msg = mavlink.MAVLink_highres_imu_message(
        2_000_000, 0.5, -0.25, -9.8, 0.01, 0.02, -0.03, 0, 0, 0, 1000, 0, 0, 20, 0x3F)
    r = decode_imu(msg)
    assert r.time_boot_s == pytest.approx(2.0)
    np.testing.assert_allclose(r.accel_body_mps2, [0.5, -0.25, -9.8], rtol=1e-6)
    np.testing.assert_allclose(r.gyro_radps, [0.01, 0.02, -0.03], rtol=1e-6)


@pytest.mark.parametrize("accel, gyro, reason", [
    ((17.0 * 9.80665, 0, 0), (0, 0, 0), "imu_accel_out_of_range"),
    ((0, 0, -9.8), (0, 40.0, 0), "imu_gyro_out_of_range"),
    ((math.nan, 0, -9.8), (0, 0, 0), "imu_not_finite"),
])
def test_imu_sanity_bounds(accel, gyro, reason):
    msg = mavlink.MAVLink_highres_imu_message(1, *accel, *gyro, 0, 0, 0, 0, 0, 0, 0, 0x3F)
    with pytest.raises(Rejected) as exc:
        decode_imu(msg)
    assert exc.value.reason == reason


def _gps(**kw):
    fields = dict(time_usec=5_000_000, fix_type=3, lat=473_977_418, lon=85_455_939,
                  alt=488_123, eph=121, epv=200, vel=250, cog=9000, satellites_visible=14,
                  alt_ellipsoid=0, h_acc=1500, v_acc=2500, vel_acc=300, hdg_acc=0, yaw=0)
    fields.update(kw)
    return mavlink.MAVLink_gps_raw_int_message(**fields)


def test_gps_raw_int_units():
    fix = decode_gps_raw_int(_gps(), GnssOptions(geoid_undulation_m=47.5))
    assert fix.lat_deg == pytest.approx(47.3977418, abs=1e-12)
    assert fix.lon_deg == pytest.approx(8.5455939, abs=1e-12)
    assert fix.height_m == pytest.approx(488.123 + 47.5)  # MSL mm + N
    # 2.5 m/s course 90° → east
    np.testing.assert_allclose(fix.vel_ned_mps[:2], [0.0, 2.5], atol=1e-12)
    assert math.isnan(fix.vel_ned_mps[2])  # GPS_RAW_INT has no vertical velocity
    assert (fix.sigma_h_m, fix.sigma_v_m, fix.sigma_vel_mps) == pytest.approx((1.5, 2.5, 0.3))
    assert (fix.fix_type, fix.satellites) == (3, 14)


def test_gps_course_southwest_and_unknown_markers():
    fix = decode_gps_raw_int(_gps(vel=100, cog=22500))
    np.testing.assert_allclose(fix.vel_ned_mps[:2], [-math.sqrt(0.5), -math.sqrt(0.5)])
    fix = decode_gps_raw_int(_gps(vel=65535, cog=65535, h_acc=0, v_acc=0, vel_acc=0))
    assert np.all(np.isnan(fix.vel_ned_mps))
    # no receiver accuracy: HDOP 1.21 × UERE 3 m, VDOP 2.00 × 3 m
    assert fix.sigma_h_m == pytest.approx(3.63)
    assert fix.sigma_v_m == pytest.approx(6.0)
    assert math.isnan(fix.sigma_vel_mps)
    fix = decode_gps_raw_int(_gps(h_acc=0, eph=65535))
    assert math.isnan(fix.sigma_h_m)


@pytest.mark.parametrize("kw, reason", [
    ({"fix_type": 2}, "gnss_no_fix"),
    ({"lat": 0, "lon": 0}, "gnss_bad_position"),
    ({"lat": 910_000_000}, "gnss_bad_position"),
])
def test_gps_rejections(kw, reason):
    with pytest.raises(Rejected) as exc:
        decode_gps_raw_int(_gps(**kw))
    assert exc.value.reason == reason


def test_gps_time_boot_or_unix():
    assert gps_time_boot_s(5_000_000, None) == pytest.approx(5.0)
    unix_us = 1_765_000_000_000_000
    assert gps_time_boot_s(unix_us, None) is None
    assert gps_time_boot_s(unix_us, unix_us - 7_000_000) == pytest.approx(7.0)
    assert gps_time_boot_s(0, unix_us - 7_000_000) is None  # PX4 SIH: no time for the fix


def test_attitude_and_origin():
    t, euler = decode_attitude(mavlink.MAVLink_attitude_message(1500, 0.1, -0.2, 3.0,
                                                                       0.0, 0.0, 0.5))
    assert t == pytest.approx(1.5)
    np.testing.assert_allclose(euler, [0.1, -0.2, 3.0], rtol=1e-6)
    o = decode_global_origin(mavlink.MAVLink_gps_global_origin_message(-353_632_610, 1_491_652_300,
                                                                       584_000), 10.0)
    assert (o.lat_deg, o.lon_deg, o.height_m) == pytest.approx((-35.363261, 149.16523, 594.0))
    with pytest.raises(Rejected):
        decode_attitude(mavlink.MAVLink_attitude_message(1, math.nan, 0, 0, 0, 0, 0))
