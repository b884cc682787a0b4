"""Ground-vehicle constraints: H against finite differences, the rest detector, NHC bounding the
drift of a straight drive through a GNSS outage, and everything off by default."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import scipy.stats

from companion.core.initializer import InitConfig
from companion.core.pipeline import Pipeline
from companion.nav import earth
from companion.nav.aiding import Measurement, Nominal
from companion.nav.aiding.vehicle import (
    ConstraintScheduler,
    VehicleDecision,
    mount_dcm,
    nhc_model,
    speed_model,
    zaru_model,
    zupt_model,
)
from companion.nav.earth import geodetic_offset_ned_m
from companion.nav.filter import NavFilter
from companion.nav.params import NavParams
from companion.nav.rotations import euler_to_quat, quat_mult, quat_normalize, rotvec_to_quat
from companion.nav.strapdown import Strapdown
from companion.types import ImuSample, SpeedSample

PARAMS = NavParams(vehicle_nhc=True, vehicle_zupt=True, vehicle_zaru=True,
                   vehicle_imu_mount_rpy_rad=(0.02, -0.1, 0.05),
                   lever_arm_nhc_body_m=(-1.2, 0.3, 0.7))


def _ins(vel=(9.0, -4.0, 0.5), rpy=(0.05, -0.08, 2.0), w=(0.02, -0.03, 0.4)) -> Strapdown:
    ins = Strapdown(0.9, 0.5, 100.0, vel, euler_to_quat(*rpy))
    ins.w_body = w
    return ins


def _perturbed(ins: Strapdown, dx: np.ndarray) -> tuple[Strapdown, tuple]:
    """The true state for error dx (true minus estimate): velocity, attitude and gyro bias,
    the gyro bias error lowering the true rate (w_true = w_meas - b_g,true)."""
    true = Strapdown(ins.lat, ins.lon, ins.h, np.array(ins.v) + dx[3:6],
                     quat_normalize(quat_mult(rotvec_to_quat(dx[6:9]), ins.q_nb())))
    true.w_body = tuple(np.array(ins.w_body) - dx[12:15])
    return true, tuple(dx[12:15])


@pytest.mark.parametrize("model", ["nhc", "zupt", "zaru", "speed"])
def test_h_matches_finite_differences(model: str) -> None:
    ins = _ins()
    gyro = (0.01, -0.02, 0.03)
    decision = VehicleDecision(0.0, True, gyro)
    speed = SpeedSample(0.0, 0.0, 0.1)

    def build(x: Strapdown, bg: tuple) -> Measurement:
        nominal = Nominal(x, bg, speed_scale=0.02)  # a 2 % wheel-speed scale error
        if model == "speed":
            return speed_model(nominal, speed, PARAMS)
        return {"nhc": nhc_model, "zupt": zupt_model, "zaru": zaru_model}[model](
            nominal, decision, PARAMS)

    def predicted(x: Strapdown, bg: tuple) -> np.ndarray:
        # innovation = measured - predicted; the ZARU's measurement is the mean gyro
        return (np.asarray(gyro) if model == "zaru" else 0.0) - build(x, bg).innovation

    m = build(ins, (0.0, 0.0, 0.0))
    base = predicted(ins, (0.0, 0.0, 0.0))
    for i in (*range(3, 9), *range(12, 15)):
        eps = 1e-6 if i < 6 else 1e-7
        dx = np.zeros(15)
        dx[i] = eps
        numeric = (predicted(*_perturbed(ins, dx)) - base) / eps
        np.testing.assert_allclose(numeric, m.h[:, i], atol=1e-4, err_msg=f"{model} column {i}")
    assert not m.h[:, :3].any() and not m.h[:, 9:12].any()  # no position or accel-bias terms


def test_nhc_of_a_vehicle_moving_along_its_axis_is_zero() -> None:
    """Body velocity along the vehicle's x through the mount rotation: no lateral/vertical part;
    a sideways slip appears in the lateral row with the sign of the vehicle's y."""
    c_vb = mount_dcm(PARAMS)
    c_nb = euler_to_quat(0.0, 0.0, 1.0)
    ins = Strapdown(0.9, 0.5, 100.0, (0.0, 0.0, 0.0), c_nb)
    v_body = c_vb.T @ np.array([12.0, 0.0, 0.0])
    ins.v = list(ins.c_nb() @ v_body)
    p = replace(PARAMS, lever_arm_nhc_body_m=(0.0, 0.0, 0.0))
    d = VehicleDecision(0.0, False, (0.0, 0.0, 0.0))
    np.testing.assert_allclose(nhc_model(Nominal(ins), d, p).innovation, 0.0, atol=1e-12)
    ins.v = list(ins.c_nb() @ (c_vb.T @ np.array([12.0, 0.4, 0.0])))
    np.testing.assert_allclose(nhc_model(Nominal(ins), d, p).innovation, [-0.4, 0.0],
                               atol=1e-12)


def _imu(t: float, accel, gyro) -> ImuSample:
    return ImuSample(t, np.asarray(accel, dtype=float), np.asarray(gyro, dtype=float), 0.01)


def test_rest_detector_tells_idling_from_driving() -> None:
    """Idle: a large engine vibration (0.3 m/s^2 and 1 deg/s at 50 Hz, plus white noise) but
    steady 0.1 s means: at rest once the window is full. Driving: a 0.5 Hz, 0.5 m/s^2 surge and
    a slow yaw swing move the means: never at rest."""
    rng = np.random.default_rng(3)
    g = np.array([0.0, 0.0, -9.8])
    sched = ConstraintScheduler(NavParams())
    idle = [sched.push(_imu(k * 0.01, g + 0.3 * (-1) ** k + rng.normal(0, 0.03, 3),
                            0.0175 * (-1) ** k + rng.normal(0, 0.0017, 3)))
            for k in range(1, 301)]
    idle = [d for d in idle if d is not None]
    assert len(idle) == 30  # one decision per 0.1 s
    assert not any(d.stationary for d in idle[:9])  # window (1 s) not yet full
    assert all(d.stationary for d in idle[10:])
    sched.reset()
    drive = []
    for k in range(1, 1001):
        t = k * 0.01
        surge = np.array([0.5 * math.sin(math.pi * t), 0.0, 0.0])
        yaw = np.array([0.0, 0.0, 0.05 * math.sin(0.5 * t)])
        d = sched.push(_imu(t, g + surge + rng.normal(0, 0.05, 3), yaw + rng.normal(0, 0.002, 3)))
        if d is not None:
            drive.append(d)
    assert drive and not any(d.stationary for d in drive)
    np.testing.assert_allclose(idle[-1].gyro_mean_body_radps, 0.0, atol=0.01)


def _straight_drive(flight, params: NavParams, outage=(60.0, 120.0),
                    speed_sigma_mps: float | None = None, speed_scale: float = 1.0,
                    seed: int = 11) -> tuple[np.ndarray, NavFilter]:
    """GNSS at 5 Hz outside the outage, constraints (if enabled) as the pipeline applies them,
    and with ``speed_sigma_mps`` a 10 Hz wheel speed (truth x ``speed_scale`` + that noise);
    the position error (N, E, D) at the end of the outage and the filter."""
    rng = np.random.default_rng(seed)
    f = NavFilter(params)
    llh, vel = flight.truth_at(0.0)
    f.initialize(0.0, llh[0], llh[1], llh[2], vel, flight.q_nb)
    sched = ConstraintScheduler(params)
    on = params.vehicle_nhc or params.vehicle_zupt
    for k, imu in enumerate(flight.imu):
        assert f.predict(imu)
        if (k + 1) % 20 == 0 and not outage[0] <= imu.t_s < outage[1]:
            f.update_gnss(flight.gnss(imu.t_s, rng, params))
        decision = sched.push(imu) if on else None
        if decision is not None:
            f.update_vehicle(decision)
        if speed_sigma_mps is not None and (k + 1) % 10 == 0:
            _, v = flight.truth_at(imu.t_s)
            f.update_speed(imu.t_s, speed_scale * float(np.linalg.norm(v))
                           + rng.normal(0.0, speed_sigma_mps), speed_sigma_mps)
    s = f.state()
    llh, _ = flight.truth_at(s.t_s)
    return geodetic_offset_ned_m(math.radians(s.lat_deg), math.radians(s.lon_deg), s.height_m,
                                 tuple(llh)), f


def test_nhc_bounds_the_drift_of_a_straight_drive_in_an_outage(flight_120s) -> None:
    """The shared test flight is straight and level with a 1.25 deg crab (heading 0.3 rad,
    course atan(5/15)): the mounting yaw makes its velocity the vehicle's x. Over a 60 s outage
    NHC holds the vertical and body-lateral velocity: the height stays, the cross-track drift
    left is the heading error's (v dpsi, which NHC cannot see on a straight line)."""
    course = math.atan2(5.0, 15.0)
    free = NavParams()
    nhc = replace(free, vehicle_nhc=True, vehicle_imu_mount_rpy_rad=(0.0, 0.0, 0.3 - course))
    err_free, _ = _straight_drive(flight_120s, free)
    err_nhc, f = _straight_drive(flight_120s, nhc)
    assert f.counters["nhc_accepted"] == 1200 and "nhc_gate" not in f.counters

    def cross_track(e: np.ndarray) -> float:
        return abs(math.cos(course) * e[1] - math.sin(course) * e[0])

    assert cross_track(err_free) > 5.0  # the outage matters without the constraint
    assert cross_track(err_nhc) < 0.5 * cross_track(err_free)
    assert np.hypot(*err_nhc[:2]) < 0.6 * np.hypot(*err_free[:2])
    assert abs(err_nhc[2]) < 0.5 * abs(err_free[2])


def test_wheel_speed_bounds_the_drift_along_the_track(flight_120s) -> None:
    """NHC leaves the along-track drift of a 60 s outage (accelerometer bias and tilt
    integrated twice); a calibrated wheel speed removes most of it. An uncalibrated one (1 %
    scale) drifts by 1 % of the distance (950 m) however small its noise: there is no
    scale-factor state, so its sigma must carry the scale error, or GNSS and the wheel speed
    disagree before the outage (the integrity monitor then flags GNSS)."""
    course = math.atan2(5.0, 15.0)
    nhc = NavParams(vehicle_nhc=True, vehicle_imu_mount_rpy_rad=(0.0, 0.0, 0.3 - course))

    def along_track(e: np.ndarray) -> float:
        return abs(math.cos(course) * e[0] + math.sin(course) * e[1])

    err_nhc, _ = _straight_drive(flight_120s, nhc)
    err_speed, f = _straight_drive(flight_120s, nhc, speed_sigma_mps=0.05)
    assert f.counters["speed_accepted"] >= 1150 and f.counters.get("speed_gate", 0) <= 10
    assert along_track(err_speed) < 0.5 * along_track(err_nhc)
    err_scaled, _ = _straight_drive(flight_120s, nhc, speed_sigma_mps=0.05, speed_scale=1.01)
    assert along_track(err_scaled) > 0.7 * 0.01 * 60.0 * math.hypot(15.0, 5.0)
    # the scale as a filter state: learnt while GNSS is there, so the outage drift is the INS's
    # again, not 1 % of the distance
    with_state = replace(nhc, vehicle_speed_scale_state=True)
    err_state, f = _straight_drive(flight_120s, with_state, speed_sigma_mps=0.05,
                                   speed_scale=1.01)
    sigma_k = math.sqrt(f.p[-1, -1])
    assert abs(f.speed_scale - 0.01) < 3.0 * sigma_k and sigma_k < 0.002
    assert along_track(err_state) < 0.3 * along_track(err_scaled)
    assert along_track(err_state) < along_track(err_nhc)


def test_speed_scale_state_is_consistent_over_monte_carlo(flight_120s) -> None:
    """8 runs, each with a scale error drawn from the state's own prior (1 %) and its own GNSS
    and wheel noise: the mean NEES of k (1 dof) lies inside the two-sided 95 % chi-square
    bounds, chi2(8) / 8 in [0.27, 2.19]. The truth is a constant, so the model's correlation
    time is made long to match it (the default hour lets k wander 0.2 % a minute, which the
    constant truth then never uses: NEES 0.24, conservative)."""
    course = math.atan2(5.0, 15.0)
    params = NavParams(vehicle_nhc=True, vehicle_imu_mount_rpy_rad=(0.0, 0.0, 0.3 - course),
                       vehicle_speed_scale_state=True, vehicle_speed_scale_tau_s=1e7)
    draws = np.random.default_rng(5).normal(0.0, params.vehicle_speed_scale_sigma, 8)
    nees = []
    for run, k_true in enumerate(draws):
        _, f = _straight_drive(flight_120s, params, speed_sigma_mps=0.05,
                               speed_scale=1.0 + k_true, seed=100 + run)
        nees.append((f.speed_scale - k_true) ** 2 / f.p[-1, -1])
    lo, hi = (scipy.stats.chi2.ppf(q, 8) / 8 for q in (0.025, 0.975))
    assert lo < np.mean(nees) < hi, nees


def test_speed_scale_column_is_the_forward_speed() -> None:
    """d(predicted speed)/dk of s = (1 + k) v_x is v_x, what speed_model returns for it."""
    ins, z = _ins(), SpeedSample(0.0, 3.0, 0.1)
    k, eps = 0.02, 1e-7
    m0 = speed_model(Nominal(ins, speed_scale=k), z, PARAMS)
    m1 = speed_model(Nominal(ins, speed_scale=k + eps), z, PARAMS)
    v_x = m0.v_forward_mps
    assert (m0.innovation[0] - m1.innovation[0]) / eps == pytest.approx(v_x, rel=1e-6)
    assert m0.innovation[0] == pytest.approx(3.0 - 1.02 * v_x, rel=1e-12)


def test_both_augmentations_together() -> None:
    """GNSS error states and the speed scale side by side: 19 states, each at its index."""
    params = NavParams(gnss_error_states=True, gnss_error_tau_s=10.0,
                       vehicle_speed_scale_state=True)
    f = NavFilter(params)
    f.initialize(0.0, 0.9, 0.5, 100.0, np.array([10.0, 0.0, 0.0]), euler_to_quat(0, 0, 0))
    assert f.p.shape == (19, 19) and f.p[18, 18] == pytest.approx(0.01**2)
    assert f.gnss_error_covariance().shape == (3, 3)
    assert f.update_speed(0.0, 10.2, 0.05).accepted  # 2 % fast: shared by v and k
    assert 0.0 < f.speed_scale < 0.02 and np.isfinite(f.p).all()


def test_wheel_speed_bad_input_is_a_counted_rejection() -> None:
    f = NavFilter(NavParams())
    assert f.update_speed(0.0, 5.0, 0.1).reason == "not_initialized"
    f.initialize(0.0, 0.9, 0.5, 100.0, np.zeros(3), euler_to_quat(0.0, 0.0, 0.0))
    for speed, sigma, reason in ((math.nan, 0.1, "speed_out_of_range"),
                                 (250.0, 0.1, "speed_out_of_range"),
                                 (5.0, 0.0, "speed_bad_sigma"), (5.0, math.inf, "speed_bad_sigma")):
        res = f.update_speed(0.0, speed, sigma)
        assert not res.accepted and res.reason == reason
    assert f.counters["speed_out_of_range"] == 2 and f.counters["speed_bad_sigma"] == 2
    assert f.update_speed(0.0, 0.0, 0.1).accepted  # at rest, consistent: fused


def test_zupt_and_zaru_at_rest_hold_velocity_and_learn_the_gyro_bias() -> None:
    """A vehicle at rest with a 0.2 deg/s gyro bias and no GNSS: ZUPT keeps the velocity at
    zero, ZARU estimates the bias (to the Earth rate's share and the noise)."""
    rng = np.random.default_rng(5)
    # ZARU sigma: a 0.1 s mean of the simulated noise
    params = NavParams(vehicle_zupt=True, vehicle_zaru=True, init_vel_sigma_mps=0.5,
                       vehicle_zaru_sigma_body_radps=(1e-3,) * 3)
    f = NavFilter(params)
    lat = math.radians(45.0)
    f.initialize(0.0, lat, 0.1, 50.0, np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
    bias = np.radians([0.2, -0.1, 0.15])
    w_ie = earth.earth_rate_ned_radps(lat)
    f_b = -earth.gravity_ned_mps2(lat, 50.0)
    sched = ConstraintScheduler(params)
    for k in range(1, 3001):
        imu = _imu(k * 0.01, f_b + rng.normal(0, 0.02, 3), w_ie + bias + rng.normal(0, 1e-3, 3))
        assert f.predict(imu)
        d = sched.push(imu)
        if d is not None:
            assert f.update_vehicle(d).accepted == d.stationary
    s = f.state()
    assert np.abs(s.vel_ned_mps).max() < 0.01
    np.testing.assert_allclose(s.gyro_bias_radps, bias, atol=math.radians(0.01))
    assert f.counters["zupt_accepted"] > 280 and f.counters["zaru_accepted"] > 280


def test_update_vehicle_rejects_before_start_and_does_nothing_when_off() -> None:
    f = NavFilter(NavParams())
    d = VehicleDecision(0.0, False, (0.0, 0.0, 0.0))
    assert f.update_vehicle(d).reason == "not_initialized"
    f.initialize(0.0, 0.8, 0.1, 0.0, np.array([5.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0, 0.0]))
    res = f.update_vehicle(d)
    assert not res.accepted and res.reason == "vehicle_none"
    assert f.counters == {"vehicle_not_initialized": 1}  # only the call before the start


def test_constraints_off_by_default_leave_a_flight_unchanged(flight_120s) -> None:
    """Defaults: no scheduler in the pipeline, no constraint counted; the constraint tuning is
    inert while the switches are off (a flight is the same to the bit)."""
    assert not (NavParams().vehicle_nhc or NavParams().vehicle_zupt or NavParams().vehicle_zaru)
    out = []
    for params in (NavParams(), NavParams(vehicle_nhc_lateral_sigma_mps=0.01,
                                          vehicle_rest_window_s=5.0)):
        pipe = Pipeline(params, InitConfig(mode="gnss"))
        pipe.filter = NavFilter(params)
        llh, vel = flight_120s.truth_at(0.0)
        pipe.filter.initialize(0.0, llh[0], llh[1], llh[2], vel, flight_120s.q_nb)
        rng = np.random.default_rng(2)
        for k, imu in enumerate(flight_120s.imu[:3000]):
            pipe.imu(imu)
            if (k + 1) % 20 == 0:
                pipe.gnss(flight_120s.gnss(imu.t_s, rng, params))
        assert pipe._constraints is None
        assert not any(k.startswith(("nhc", "zupt", "zaru", "vehicle"))
                       for k in (*pipe.counters, *pipe.filter.counters))
        s = pipe.state()
        out.append(np.array([s.lat_deg, s.lon_deg, s.height_m, *s.vel_ned_mps]))
    np.testing.assert_array_equal(out[0], out[1])


def test_params_validate_the_constraint_fields() -> None:
    with pytest.raises(ValueError, match="vehicle_nhc: 1 must be true or false"):
        NavParams(vehicle_nhc=1)
    with pytest.raises(ValueError, match="vehicle_rest_window_s"):
        NavParams(vehicle_rest_window_s=0.15)
    with pytest.raises(ValueError, match="vehicle_zupt_sigma_mps"):
        NavParams(vehicle_zupt_sigma_mps=0.0)
    p = NavParams(vehicle_zupt=True, vehicle_imu_mount_rpy_rad=(0.0, -0.1, 3.0))
    assert NavParams.from_dict(p.to_dict()) == p


def test_a_late_wheel_speed_is_fused_at_its_own_time(flight_120s) -> None:
    """A sample 0.3 s late goes through the delayed-measurement history (the scale state
    included in its snapshots) and gives the same state as fusing it on time."""
    params = NavParams(vehicle_speed_scale_state=True)
    runs = []
    for late in (False, True):
        f = NavFilter(params)
        llh, vel = flight_120s.truth_at(0.0)
        f.initialize(0.0, llh[0], llh[1], llh[2], vel, flight_120s.q_nb)
        for k, imu in enumerate(flight_120s.imu[:400]):
            assert f.predict(imu)
            if k == 199 and not late:
                f.update_speed(imu.t_s, 1.02 * 15.81, 0.05)
            if k == 229 and late:
                f.update_speed(flight_120s.imu[199].t_s, 1.02 * 15.81, 0.05)
        runs.append(f)
    on_time, delayed = runs
    assert delayed.counters["speed_delayed"] == 1 and delayed.counters["speed_accepted"] == 1
    assert delayed.speed_scale == pytest.approx(on_time.speed_scale, rel=1e-9, abs=1e-12)
    assert on_time.speed_scale > 0.0
    np.testing.assert_allclose(delayed.p, on_time.p, rtol=1e-9, atol=1e-15)
