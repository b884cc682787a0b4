"""Output encoders: covariance encoding, ArduPilot's lat/lon convention, VPE invariants."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from companion.mavlink import apgeo
from companion.mavlink._pymavlink import mavlink
from companion.mavlink.decode import GlobalOrigin
from companion.mavlink.output import (
    VpeEncoder,
    ardupilot_errors,
    ardupilot_variance_for_sigma,
    ekf_source_set_command,
    encode_covariance,
    external_position_command,
    gps_input_message,
    gps_week_ms,
    named_value_float_message,
    px4_gps_ctrl_message,
    statustext_messages,
)
from companion.nav.rotations import euler_to_quat
from companion.types import NavState

ORIGIN = GlobalOrigin(-35.3632621, 149.1652374, 584.0)


def _state(t_s=1.0, north_m=10.0, east_m=-20.0, down_m=-30.0, sigma_m=(2.0, 1.0, 3.0),
           euler=(0.05, -0.02, 1.2)) -> NavState:
    lat, lon, h = apgeo.geodetic_from_ned(ORIGIN.lat_deg, ORIGIN.lon_deg, ORIGIN.height_m,
                                          np.array([north_m, east_m, down_m]))
    cov = np.diag([sigma_m[0] ** 2, sigma_m[1] ** 2, sigma_m[2] ** 2, 0.01, 0.01, 0.01,
                   1e-4, 4e-4, 9e-4, *([1e-6] * 6)])
    return NavState(t_s, lat, lon, h, np.array([1.0, 2.0, -0.5]), euler_to_quat(*euler),
                    np.array(euler), np.zeros(3), np.zeros(3), cov)


@pytest.mark.parametrize("sigma", [0.2, 1.0, 3.7, 50.0])
def test_ardupilot_formula_gives_back_the_intended_sigma(sigma):
    v = ardupilot_variance_for_sigma(sigma)
    assert np.cbrt(3 * v * v) == pytest.approx(sigma, rel=1e-12)
    cov = encode_covariance(np.diag([sigma**2] * 3), np.diag([0.01] * 3), "ardupilot", 0.0)
    pos_err, ang_err = ardupilot_errors(cov)
    assert pos_err == pytest.approx(sigma, rel=1e-12)
    assert ang_err == pytest.approx(0.1, rel=1e-12)


def test_ardupilot_encoding_uses_worst_horizontal_sigma_and_floor():
    # correlated N/E: largest eigenvalue of [[4, 1.5], [1.5, 1]] is 4.6213
    pos = np.array([[4.0, 1.5, 0.0], [1.5, 1.0, 0.0], [0.0, 0.0, 1e4]])
    pos_err, _ = ardupilot_errors(encode_covariance(pos, np.eye(3) * 1e-4, "ardupilot", 0.2))
    assert pos_err == pytest.approx(math.sqrt(2.5 + math.sqrt(1.5**2 + 1.5**2)), rel=1e-9)
    small = encode_covariance(np.eye(3) * 1e-6, np.eye(3) * 1e-4, "ardupilot", 0.2)
    assert ardupilot_errors(small)[0] == pytest.approx(0.2)


def test_variance_encoding_is_the_upper_triangle():
    pos = np.array([[4.0, 0.5, 0.1], [0.5, 1.0, 0.2], [0.1, 0.2, 9.0]])
    cov = encode_covariance(pos, np.diag([1e-4, 2e-4, 3e-4]), "variance", 0.2)
    assert len(cov) == 21
    assert cov[:3] == pytest.approx([4.0, 0.5, 0.1])
    assert (cov[6], cov[7], cov[11]) == pytest.approx((1.0, 0.2, 9.0))
    assert (cov[15], cov[18], cov[20]) == pytest.approx((1e-4, 2e-4, 3e-4))
    assert cov[3] == cov[16] == 0.0


def test_apgeo_matches_ardupilot_scaling_by_hand():
    # 1e-7 deg of latitude = 0.011131884502 m; longitude × cos(mean latitude)
    ned = apgeo.ned_from_geodetic(-35.0, 149.0, 100.0, -35.0 + 1e-4, 149.0 + 1e-4, 90.0)
    assert ned[0] == pytest.approx(1000 * 0.011131884502, rel=1e-9)
    assert ned[1] == pytest.approx(
        1000 * 0.011131884502 * math.cos(math.radians(-35.0 + 0.5e-4)), rel=1e-9)
    assert ned[2] == pytest.approx(10.0)
    ned = apgeo.ned_from_geodetic(0.0, 179.9999, 0.0, 0.0, -179.9999, 0.0)  # across ±180°
    assert ned[1] == pytest.approx(2000 * 0.011131884502, rel=1e-6)


@pytest.mark.parametrize("ned", [(0.0, 0.0, 0.0), (1234.5, -987.6, 12.0), (-5e4, 8e4, -300.0)])
def test_apgeo_inverse_round_trip(ned):
    lat, lon, h = apgeo.geodetic_from_ned(47.0, 8.0, 400.0, np.array(ned))
    np.testing.assert_allclose(apgeo.ned_from_geodetic(47.0, 8.0, 400.0, lat, lon, h), ned,
                               atol=1e-6)


def test_vpe_fields_and_ardupilot_sigma():
    enc = VpeEncoder(ORIGIN, "ardupilot", min_sigma_m=0.2)
    msg = enc.encode(_state())
    assert msg.usec == 1_000_000
    assert (msg.x, msg.y, msg.z) == pytest.approx((10.0, -20.0, -30.0), abs=1e-6)
    assert (msg.roll, msg.pitch, msg.yaw) == pytest.approx((0.05, -0.02, 1.2))
    assert ardupilot_errors(msg.covariance) == pytest.approx((2.0, 0.03))
    assert msg.reset_counter == 0
    assert np.all(np.isfinite(msg.covariance))


def test_vpe_rejects_nan_and_non_increasing_time():
    enc = VpeEncoder(ORIGIN)
    bad = _state()
    bad.lat_deg = math.nan
    with pytest.raises(ValueError, match="state_not_finite"):
        enc.encode(bad)
    enc.encode(_state(t_s=2.0))
    with pytest.raises(ValueError, match="output_time_not_increasing"):
        enc.encode(_state(t_s=2.0))


def test_reset_counter_on_jump_not_on_motion():
    enc = VpeEncoder(ORIGIN, jump_m=2.0)
    # moving at (1, 2) m/s: dead-reckoned motion is not a jump
    assert enc.encode(_state(t_s=1.0, north_m=10.0, east_m=-20.0)).reset_counter == 0
    assert enc.encode(_state(t_s=2.0, north_m=11.0, east_m=-18.0)).reset_counter == 0
    assert enc.encode(_state(t_s=3.0, north_m=30.0, east_m=-16.0)).reset_counter == 1
    enc.reset_counter.bump()
    assert enc.encode(_state(t_s=4.0, north_m=31.0, east_m=-14.0)).reset_counter == 2


def test_odometry_frames_and_body_velocity():
    enc = VpeEncoder(ORIGIN, "variance")
    st = _state(euler=(0.0, 0.0, math.pi / 2))
    msg = enc.encode_odometry(st)
    assert (msg.frame_id, msg.child_frame_id) == (mavlink.MAV_FRAME_LOCAL_FRD,
                                                  mavlink.MAV_FRAME_BODY_FRD)
    # heading east: north velocity 1 is body -right (y = -1), east velocity 2 is forward
    assert (msg.vx, msg.vy, msg.vz) == pytest.approx((2.0, -1.0, -0.5), abs=1e-9)
    assert msg.pose_covariance[0] == pytest.approx(4.0)


def test_external_position_and_gps_input():
    st = _state(t_s=10.0)
    cmd = external_position_command(st, now_s=10.25, target=(1, 1))
    assert cmd.command == mavlink.MAV_CMD_EXTERNAL_POSITION_ESTIMATE == 43003
    assert (cmd.x, cmd.y) == (round(st.lat_deg * 1e7), round(st.lon_deg * 1e7))
    assert (cmd.param2, cmd.param3) == pytest.approx((0.25, 2.0))
    # 2026-01-01T00:00:00Z is GPS week 2399, Thursday 00:00:18 GPS time
    week, week_ms = gps_week_ms(1_767_225_600.0)
    assert (week, week_ms) == (2399, 4 * 86_400_000 + 18_000)
    gi = gps_input_message(st, 1_767_225_600.0, geoid_undulation_m=20.0)
    assert gi.alt == pytest.approx(st.height_m - 20.0, abs=1e-3)
    assert (gi.vn, gi.ve, gi.vd) == pytest.approx((1.0, 2.0, -0.5))
    assert gi.horiz_accuracy == pytest.approx(2.0)


def test_small_senders():
    assert ekf_source_set_command(2, (1, 1)).param1 == 2
    with pytest.raises(ValueError):
        ekf_source_set_command(4, (1, 1))
    px4 = px4_gps_ctrl_message(7, (1, 1))
    assert px4.param_id == "EKF2_GPS_CTRL" and px4.param_type == mavlink.MAV_PARAM_TYPE_INT32
    assert struct.pack("<f", px4.param_value) == struct.pack("<i", 7)  # bytewise, not 7.0
    with pytest.raises(ValueError):
        px4_gps_ctrl_message(16, (1, 1))
    text = "x" * 120
    chunks = statustext_messages(text, mavlink.MAV_SEVERITY_WARNING, 7)
    assert [c.chunk_seq for c in chunks] == [0, 1, 2] and {c.id for c in chunks} == {7}
    assert b"".join(c.text.encode() if isinstance(c.text, str) else c.text
                    for c in chunks).rstrip(b"\0") == text.encode()
    assert statustext_messages("ok", 6, 7)[0].id == 0
    assert named_value_float_message("nav_sig", 1.5, 1000).value == 1.5
    with pytest.raises(ValueError):
        named_value_float_message("much_too_long", 1.0, 0)
