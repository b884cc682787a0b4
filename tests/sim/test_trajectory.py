"""Truth trajectories: the ideal IMU reproduces truth through nav's strapdown; segment geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.nav import earth
from companion.nav.rotations import euler_to_dcm, euler_to_quat, quat_to_dcm
from companion.nav.strapdown import Strapdown
from companion.sim import trajectory as tr


def _free_inertial(traj: tr.Trajectory) -> tuple[float, float, float]:
    """Max position (m), velocity (m/s), attitude (rad) error of a strapdown fed the ideal IMU."""
    s = Strapdown(traj.lat_rad[0], traj.lon_rad[0], traj.height_m[0], traj.vel_ned_mps[0],
                  traj.q_nb[0])
    dt = traj.dt_s
    worst = np.zeros(3)
    for k in range(len(traj.accel_mps2)):
        s.step(tuple(traj.gyro_radps[k] * dt), tuple(traj.accel_mps2[k] * dt), dt)
        if k % 20 and k != len(traj.accel_mps2) - 1:
            continue
        j = k + 1
        r_n, r_e = earth.radii_m(traj.lat_rad[j])
        dp = [(s.lat - traj.lat_rad[j]) * (r_n + s.h),
              (s.lon - traj.lon_rad[j]) * (r_e + s.h) * math.cos(s.lat), s.h - traj.height_m[j]]
        dv = s.vel_ned() - traj.vel_ned_mps[j]
        dc = quat_to_dcm(traj.q_nb[j]) @ s.c_nb().T - np.eye(3)
        worst = np.maximum(worst, [np.abs(dp).max(), np.abs(dv).max(), np.abs(dc).max()])
    return tuple(worst)


@pytest.mark.parametrize("flight", [tr.short_flight(), tr.takeoff_flight()],
                         ids=["climb+turns", "takeoff"])
def test_perfect_strapdown_follows_truth(flight: tr.Flight) -> None:
    traj = tr.generate(flight, imu_rate_hz=100.0)
    pos_m, vel_mps, att_rad = _free_inertial(traj)
    # measured 2e-3 m / 9e-5 m/s / 2e-8 rad over 70 s; free-inertial with a 1e-3 m/s^2 error
    # would already be ~2.5 m, so these bounds test the IMU to ~1e-6 m/s^2
    assert pos_m < 0.02
    assert vel_mps < 1e-3
    assert att_rad < 1e-6


def test_error_shrinks_with_rate() -> None:
    """Second-order convergence: doubling the IMU rate cuts the residual by ~4."""
    e100 = _free_inertial(tr.generate(tr.short_flight(), 100.0))[0]
    e200 = _free_inertial(tr.generate(tr.short_flight(), 200.0))[0]
    assert e200 < 0.5 * e100


def test_coordinated_turn_and_climb_geometry() -> None:
    flight = tr.Flight((tr.Straight(2.0), tr.Turn(90.0, 30.0), tr.Climb(40.0, 6.0),
                        tr.Turn(-45.0, 20.0)), heading_deg=10.0, height_m=300.0)
    traj = tr.generate(flight, 100.0)
    yaw = np.unwrap(traj.euler_rad[:, 2])
    assert math.degrees(yaw[-1] - yaw[0]) == pytest.approx(45.0, abs=1e-6)
    assert traj.height_m[-1] - traj.height_m[0] == pytest.approx(40.0, abs=1e-6)
    # a coordinated turn (rate G0 tan(bank) / V) has no lateral specific force beyond the
    # (g - G0) sin(bank) of local gravity; vertically it carries g cos(bank) + G0 tan sin
    bank = math.radians(30.0)
    turning = np.abs(np.abs(traj.euler_rad[:-1, 0]) - bank) < 1e-9
    f = traj.accel_mps2[turning]
    assert turning.sum() > 100
    g = earth.gravity_mps2(traj.lat_rad[0], 300.0)
    assert np.abs(f[:, 1]).max() < 0.01
    expected = -(g * math.cos(bank) + tr.G0_MPS2 * math.tan(bank) * math.sin(bank))
    np.testing.assert_allclose(f[:, 2], expected, atol=5e-3)  # + Coriolis 2 w_ie x v


def test_truth_attitude_matches_rotations_module() -> None:
    traj = tr.generate(tr.short_flight(), 50.0)
    for k in range(0, len(traj.t_s), 397):
        np.testing.assert_allclose(traj.q_nb[k], euler_to_quat(*traj.euler_rad[k]), atol=1e-12)
        np.testing.assert_allclose(quat_to_dcm(traj.q_nb[k]), euler_to_dcm(*traj.euler_rad[k]),
                                   atol=1e-12)


def test_velocity_is_derivative_of_position() -> None:
    traj = tr.generate(tr.short_flight(), 100.0)
    k = np.arange(1, len(traj.t_s) - 1, 250)
    r_n, _ = earth.radii_m(traj.lat_rad[0])
    h = traj.height_m[k]
    vn = (traj.lat_rad[k + 1] - traj.lat_rad[k - 1]) / (2 * traj.dt_s) * (r_n + h)
    vd = -(traj.height_m[k + 1] - traj.height_m[k - 1]) / (2 * traj.dt_s)
    np.testing.assert_allclose(vn, traj.vel_ned_mps[k, 0], atol=2e-3)
    np.testing.assert_allclose(vd, traj.vel_ned_mps[k, 2], atol=1e-4)


@pytest.mark.parametrize("segments, speed, match", [
    ((tr.Turn(90.0),), 0.0, "airspeed"),
    ((tr.Turn(1.0, 30.0, ramp_s=5.0),), 20.0, "too small"),
    ((tr.Takeoff(),), 20.0, "at rest"),
    ((tr.Straight(-1.0),), 20.0, "duration_s"),
    ((), 20.0, "no segments"),
])
def test_bad_flights_raise(segments, speed: float, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        tr.generate(tr.Flight(segments, speed_mps=speed))


def test_paper_flight_shape() -> None:
    traj = tr.generate(tr.paper_flight(), 50.0)
    speed = np.linalg.norm(traj.vel_ned_mps, axis=1)
    assert 300.0 < traj.duration_s < 1200.0
    assert np.allclose(speed, 20.0)
    assert 500.0 <= traj.height_m.min() and traj.height_m.max() <= 1000.0
    assert len(traj.accel_mps2) == len(traj.t_s) - 1
    assert np.isfinite(traj.accel_mps2).all() and np.isfinite(traj.gyro_radps).all()
