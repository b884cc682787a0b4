"""Strapdown mechanization on perfect IMU data: stationary, and a closed-form climbing circle."""

import math

import numpy as np
import pytest

from companion.nav import earth
from companion.nav.earth import geodetic_offset_ned_m
from companion.nav.filter import NavFilter
from companion.nav.rotations import euler_to_quat, quat_to_euler, wrap_pi
from companion.types import ImuSample

LAT0, LON0, H0 = math.radians(50.45), math.radians(30.52), 300.0


def test_stationary_perfect_imu_stays_put() -> None:
    """Perfect IMU (gravity reaction + Earth rate) for 120 s at 100 Hz.

    With exact inputs only rounding drives the errors (~1e-16 relative per step); the
    unstable vertical channel amplifies them by cosh(t / 570 s) ~ 1.02, so 1 mm and 1e-6 m/s
    are generous bounds that still catch any missing Coriolis/Earth-rate term (a missing
    2 w_ie x v or Earth-rate compensation gives metres in 120 s).
    """
    f = NavFilter()
    q0 = euler_to_quat(0.02, -0.01, 1.0)
    f.initialize(0.0, LAT0, LON0, H0, np.zeros(3), q0)
    c_bn = f.ins.c_nb().T
    accel = c_bn @ np.array([0.0, 0.0, -earth.gravity_mps2(LAT0, H0)])
    gyro = c_bn @ earth.earth_rate_ned_radps(LAT0)
    dt = 0.01
    for k in range(1, 12001):
        assert f.predict(ImuSample(k * dt, accel, gyro, dt))
    s = f.state()
    pos = geodetic_offset_ned_m(math.radians(s.lat_deg), math.radians(s.lon_deg), s.height_m,
                                (LAT0, LON0, H0))
    assert np.abs(pos).max() < 1e-3
    assert np.abs(s.vel_ned_mps).max() < 1e-6
    assert np.abs(s.euler_rad - quat_to_euler(q0)).max() < 1e-9


@pytest.mark.parametrize("entry", ["increments", "rates"])
def test_climbing_circle_perfect_imu(entry: str, circle) -> None:
    """60 s of a 200 m radius turn at 20 m/s climbing 2 m/s, IMU at 200 Hz.

    Increments are exact integrals (4-point Gauss-Legendre of the closed-form rates), so the
    residual is the mechanization's own algorithm error: the coning/sculling and
    frame-rotation terms are correct to second order in dt, leaving O(dt^2) per second.
    Rates (= increment / dt) are exact too; tolerances are ~5x the errors measured.
    """
    speed, turn, climb, psi0, dur, dt = 20.0, 0.1, 2.0, 0.3, 60.0, 0.005
    sol, vel, dth, dv = circle(speed, turn, climb, psi0, dur, dt)
    f = NavFilter()
    f.initialize(0.0, LAT0, LON0, H0, vel(0.0), euler_to_quat(0.0, 0.0, psi0))
    n = len(dth)
    for k in range(n):
        tb = (k + 1) * dt
        if entry == "increments":
            assert f.predict_increments(tb, dth[k], dv[k])
        else:
            assert f.predict(ImuSample(tb, dv[k] / dt, dth[k] / dt, dt))
    s = f.state()
    lat, lon, h = sol.sol(dur)
    pos_err = geodetic_offset_ned_m(math.radians(s.lat_deg), math.radians(s.lon_deg), s.height_m,
                                    (lat, lon, h))
    assert np.abs(pos_err).max() < 2e-3  # measured 0.35 mm
    assert np.abs(s.vel_ned_mps - vel(dur)).max() < 3e-5  # measured 6e-6 m/s
    assert abs(wrap_pi(s.euler_rad[2] - (psi0 + turn * dur))) < 1e-7
    assert np.abs(s.euler_rad[:2]).max() < 1e-8  # measured 2e-9 rad
