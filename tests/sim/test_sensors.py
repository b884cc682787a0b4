"""Sensor error models: statistics match their parameters; events are delivered in order."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.nav import earth
from companion.nav.params import NavParams
from companion.sim import sensors
from companion.sim import trajectory as tr
from companion.sim.run import HeadingFix, Scenario, epochs, simulate
from companion.sim.source import TrajectorySource
from companion.types import GnssFix, ImuSample


@pytest.fixture(scope="module")
def traj() -> tr.Trajectory:
    return tr.generate(tr.short_flight(), 100.0)


@pytest.mark.parametrize("var, tau_s", [(1e-4, 50.0), (2.0, 5.0)])
def test_gauss_markov_variance_and_correlation(var: float, tau_s: float) -> None:
    dt = 0.5
    x = sensors.gauss_markov(np.random.default_rng(1), 200_000, dt, var, tau_s, dims=3)
    # ~n dt / (2 tau) independent samples: >= 1000 here, so the variance is within ~5 % (1 sigma)
    np.testing.assert_allclose(x.var(axis=0), var, rtol=0.15)
    lag = round(tau_s / dt)
    rho = np.mean([np.corrcoef(x[:-lag, i], x[lag:, i])[0, 1] for i in range(3)])
    assert rho == pytest.approx(math.exp(-1.0), abs=0.05)
    rho1 = np.mean([np.corrcoef(x[:-1, i], x[1:, i])[0, 1] for i in range(3)])
    assert rho1 == pytest.approx(math.exp(-dt / tau_s), abs=0.01)


def test_gauss_markov_starts_stationary() -> None:
    """The first sample is already N(0, D): many short series have the right variance."""
    x0 = np.array([sensors.gauss_markov(np.random.default_rng(s), 2, 0.01, 4.0, 100.0)[0]
                   for s in range(2000)])
    assert x0.var() == pytest.approx(4.0, rel=0.1)


def test_imu_white_noise_follows_psd(traj: tr.Trajectory) -> None:
    p = NavParams()
    err = sensors.ImuErrors(p.accel_noise_psd, p.gyro_noise_psd, 0.0, 1.0, 0.0, 1.0)
    m = sensors.simulate_imu(traj, err, np.random.default_rng(2))
    n_acc = m.accel_mps2 - traj.accel_mps2
    n_gyr = m.gyro_radps - traj.gyro_radps
    np.testing.assert_allclose(n_acc.std(axis=0), math.sqrt(p.accel_noise_psd / traj.dt_s),
                               rtol=0.05)
    np.testing.assert_allclose(n_gyr.std(axis=0), math.sqrt(p.gyro_noise_psd / traj.dt_s),
                               rtol=0.05)
    assert not m.accel_bias_mps2.any() and not m.gyro_bias_radps.any()


def test_imu_bias_and_scale_are_applied_and_reported(traj: tr.Trajectory) -> None:
    err = sensors.ImuErrors(0.0, 0.0, 1e-4, 100.0, 1e-8, 100.0,
                            accel_const_bias_mps2=(0.1, 0.0, -0.1), gyro_scale=(0.0, 0.0, 1e-3))
    m = sensors.simulate_imu(traj, err, np.random.default_rng(3))
    np.testing.assert_allclose(m.accel_mps2 - traj.accel_mps2, m.accel_bias_mps2, atol=1e-12)
    assert m.accel_bias_mps2[:, 0].mean() == pytest.approx(0.1, abs=0.03)
    gz = m.gyro_radps[:, 2] - m.gyro_bias_radps[:, 2]
    np.testing.assert_allclose(gz, 1.001 * traj.gyro_radps[:, 2], atol=1e-12)


def test_gnss_errors_match_config(traj: tr.Trajectory) -> None:
    cfg = sensors.GnssConfig.from_params(NavParams(), rate_hz=10.0)
    errs = []
    for seed in range(6):
        g = sensors.simulate_gnss(traj, cfg, np.random.default_rng(seed))
        errs.append(g.pos_err_ned_m)
        # the reported fix is truth displaced by the recorded error
        fix, k = g.fixes[5], int(g.index[5])
        ned = earth.geodetic_to_ned(math.radians(fix.lat_deg), math.radians(fix.lon_deg),
                                    fix.height_m, (traj.lat_rad[k], traj.lon_rad[k],
                                                   traj.height_m[k]))
        np.testing.assert_allclose(ned, g.pos_err_ned_m[5], atol=2e-3)
        np.testing.assert_allclose(fix.vel_ned_mps - traj.vel_ned_mps[k], g.vel_err_ned_mps[5])
    std = np.concatenate(errs).std(axis=0)
    np.testing.assert_allclose(std, [5.0, 6.0, 10.0], rtol=0.06)
    assert len(g.fixes) == len(traj.t_s) // 10
    assert g.fixes[0].t_s == pytest.approx(0.1)


def test_gnss_outage_jump_and_spoof(traj: tr.Trajectory) -> None:
    cfg = sensors.GnssConfig(rate_hz=5.0, pos_sigma_ned_m=(0.0, 0.0, 0.0), vel_sigma_mps=0.0,
                             outages=((10.0, 20.0),),
                             jumps=(sensors.GnssJump(30.0, 31.0, (50.0, 0.0, 0.0)),),
                             spoof=sensors.SpoofRamp(40.0, (0.0, 1.0, 0.0)))
    g = sensors.simulate_gnss(traj, cfg, np.random.default_rng(0))
    t = np.array([f.t_s for f in g.fixes])
    assert not ((t >= 10.0) & (t < 20.0)).any()
    jump = (t >= 30.0) & (t < 31.0)
    np.testing.assert_allclose(g.pos_err_ned_m[jump], [[50.0, 0.0, 0.0]] * jump.sum())
    ramp = t >= 40.0
    np.testing.assert_allclose(g.pos_err_ned_m[ramp, 1], t[ramp] - 40.0, atol=1e-9)
    np.testing.assert_allclose(g.vel_err_ned_mps[ramp], [[0.0, 1.0, 0.0]] * ramp.sum())
    assert g.spoofed.sum() == jump.sum() + ramp.sum()


def test_gnss_correlated_error(traj: tr.Trajectory) -> None:
    cfg = sensors.GnssConfig(rate_hz=10.0, pos_sigma_ned_m=(0.0, 0.0, 0.0),
                             corr_sigma_ned_m=(2.0, 2.0, 4.0), corr_tau_s=30.0)
    e = sensors.simulate_gnss(traj, cfg, np.random.default_rng(4)).pos_err_ned_m
    assert np.corrcoef(e[:-1, 2], e[1:, 2])[0, 1] > 0.99


def test_optical_heading_noise_and_latency(traj: tr.Trajectory) -> None:
    cfg = sensors.OpticalConfig(rate_hz=10.0, latency_s=0.2)
    fixes = sensors.simulate_optical(traj, cfg, np.random.default_rng(5))
    k = np.round(np.array([o.fix.t_s for o in fixes]) / traj.dt_s).astype(int)
    d = np.array([o.fix.heading_rad for o in fixes]) - traj.euler_rad[k, 2]
    d = (d + math.pi) % (2 * math.pi) - math.pi
    assert d.std() == pytest.approx(math.sqrt(1.225e-5), rel=0.1)
    assert all(o.arrival_s == pytest.approx(o.fix.t_s + 0.2) for o in fixes)
    assert not any(o.has_position for o in fixes)
    pos = sensors.simulate_optical(traj, sensors.OpticalConfig(pos_sigma_m=3.0),
                                   np.random.default_rng(5))
    assert all(o.has_position and math.isfinite(o.fix.lat_deg) for o in pos)
    assert pos[0].fix.cov_neh[0, 0] == pytest.approx(9.0)


def test_baro(traj: tr.Trajectory) -> None:
    b = sensors.simulate_baro(traj, sensors.BaroConfig(sigma_m=0.5), np.random.default_rng(6))
    assert (b.height_m - traj.height_m[b.index]).std() == pytest.approx(0.5, rel=0.1)


def test_epochs_deliver_in_time_order(traj: tr.Trajectory) -> None:
    sc = Scenario(flight=traj.flight, gnss=sensors.GnssConfig(rate_hz=5.0),
                  optical=sensors.OpticalConfig(rate_hz=2.0, latency_s=0.155))
    data = simulate(sc, NavParams(), np.random.default_rng(7), traj)
    last_imu = -1.0
    n_gnss = n_hdg = 0
    for imu, due in epochs(data):
        assert isinstance(imu, ImuSample) and imu.t_s > last_imu
        last_imu = imu.t_s
        for item in due:
            if isinstance(item, GnssFix):
                assert item.t_s == pytest.approx(imu.t_s)  # fused at its own epoch
                n_gnss += 1
            else:
                assert isinstance(item, HeadingFix)
                # delivered at the first IMU epoch at or after capture + latency
                assert imu.t_s - traj.dt_s < item.t_s + 0.155 <= imu.t_s + 1e-9
                n_hdg += 1
    assert n_gnss == len(data.gnss.fixes)
    assert n_hdg == sum(o.arrival_s <= traj.t_s[-1] for o in data.optical) > 100


def test_trajectory_source_serves_the_simulated_streams(traj: tr.Trajectory) -> None:
    sc = Scenario(flight=traj.flight, gnss=sensors.GnssConfig(rate_hz=5.0, outages=((20, 30),)))
    data = simulate(sc, NavParams(), np.random.default_rng(8), traj)
    src = TrajectorySource(data)
    t0, acc, gyr = src.next_imu()
    np.testing.assert_array_equal(gyr, data.imu.gyro_radps[0])
    assert t0 == pytest.approx(traj.dt_s)
    np.testing.assert_array_equal(acc, data.imu.accel_mps2[0])
    assert src.gnss_at(0.1) is None  # before the first fix
    assert src.gnss_at(10.05).t_s == pytest.approx(10.0)
    assert src.gnss_at(25.0) is None  # outage
    np.testing.assert_allclose(src.attitude_at(12.0), traj.euler_rad[1200])
    n = 1 + sum(1 for _ in iter(src.next_imu, None))
    assert n == len(traj.accel_mps2)
