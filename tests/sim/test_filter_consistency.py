"""NavFilter against simulated truth: NEES/NIS consistency, bias convergence, GNSS faults.

Seeded Monte Carlo over short flights at 50 Hz (the filter's consistency does not depend on
the IMU rate because both sides use the PSD convention of NavParams).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats

from companion.nav.params import NavParams
from companion.sim import sensors
from companion.sim import trajectory as tr
from companion.sim.run import RunResult, Scenario, run

IMU_HZ = 50.0


@pytest.fixture(scope="module")
def monte_carlo() -> list[RunResult]:
    sc = Scenario(flight=tr.short_flight(), imu_rate_hz=IMU_HZ,
                  gnss=sensors.GnssConfig(rate_hz=5.0), record_hz=5.0)
    traj = tr.generate(sc.flight, IMU_HZ)
    return [run(sc, seed=seed, traj=traj) for seed in range(8)]


@pytest.mark.parametrize("attr, dof", [("nees", 15), ("nees_pva", 9)])
def test_nees_inside_chi2_bounds(monte_carlo: list[RunResult], attr: str, dof: int) -> None:
    """Per epoch, the mean NEES of N runs ~ chi2(N dof) / N (Bar-Shalom et al. 2001, 5.4.2)."""
    n = len(monte_carlo)
    per_epoch = np.mean([getattr(r, attr) for r in monte_carlo], axis=0)
    lo, hi = scipy.stats.chi2.ppf([0.025, 0.975], n * dof) / n
    assert lo <= per_epoch.mean() <= hi
    # 95 % bounds: with correlated epochs expect ~95 % inside; measured 98 %
    assert np.mean((per_epoch >= lo) & (per_epoch <= hi)) > 0.85


@pytest.mark.parametrize("kind", ["gnss", "heading"])
def test_nis_inside_chi2_bounds(monte_carlo: list[RunResult], kind: str) -> None:
    """Innovations of a consistent filter are white: the NIS sum is chi2(sum of dof)."""
    nis = np.concatenate([r.updates[kind].nis for r in monte_carlo])
    dof = np.concatenate([r.updates[kind].dof for r in monte_carlo])
    ok = np.isfinite(nis)
    assert ok.mean() > 0.99 and len(nis) > 500
    lo, hi = scipy.stats.chi2.ppf([0.025, 0.975], dof[ok].sum())
    assert lo <= nis[ok].sum() <= hi


def test_bias_and_drift_estimates_converge() -> None:
    """On a manoeuvring flight (figure-eights, climbing turn) all six bias states shrink well
    below their prior and the estimates land on the simulated Gauss-Markov truth."""
    flight = tr.Flight((tr.Straight(10.0), tr.FigureEight(30.0), tr.Climb(60.0, 8.0),
                        tr.Turn(180.0, 30.0), tr.Climb(-60.0, 8.0), tr.FigureEight(30.0)),
                       height_m=500.0)
    sc = Scenario(flight=flight, imu_rate_hz=IMU_HZ, gnss=sensors.GnssConfig(rate_hz=10.0),
                  record_hz=1.0)
    traj = tr.generate(flight, IMU_HZ)
    runs = [run(sc, seed=seed, traj=traj) for seed in range(1, 5)]
    sigma0 = runs[0].sigma[0, 9:]
    sigma_end = runs[0].sigma[-1, 9:]
    err_end = np.array([r.err[-1, 9:] for r in runs])
    err_start = np.array([r.err[0, 9:] for r in runs])
    # measured sigma ratios 0.08-0.27 (horizontal accel biases are the slowest)
    assert (sigma_end < 0.35 * sigma0).all()
    rms_end = np.sqrt(np.mean(err_end**2, axis=0))
    assert (rms_end < 0.5 * np.sqrt(np.mean(err_start**2, axis=0))).all()
    assert (rms_end < 2.5 * sigma_end).all()


def _faulty_run(gnss: sensors.GnssConfig, seed: int = 0) -> RunResult:
    sc = Scenario(flight=tr.short_flight(), imu_rate_hz=IMU_HZ, gnss=gnss, record_hz=5.0)
    return run(sc, seed=seed)


def test_gnss_jump_is_rejected() -> None:
    r = _faulty_run(sensors.GnssConfig(
        rate_hz=5.0, jumps=(sensors.GnssJump(40.0, 41.0, (50.0, 0.0, 0.0)),)))
    log = r.updates["gnss"]
    t = np.array(log.t_s)
    during = [reason for ti, reason in zip(t, log.reason, strict=True) if 40.0 <= ti < 41.0]
    assert len(during) == 5
    # the position part of every jumped fix is refused (gate or integrity); velocity may pass
    assert all("gnss_pos_gate" in why or "integrity" in why for why in during)
    after = r.t_s >= 40.0
    assert np.abs(r.err[after, :3]).max() < 3.0


@pytest.fixture(scope="module")
def spoof_ramp_run() -> RunResult:
    """A 1 m/s spoofing ramp from 40 s (both spoof tests read the same run)."""
    return _faulty_run(sensors.GnssConfig(
        rate_hz=5.0, spoof=sensors.SpoofRamp(40.0, (0.0, 1.0, 0.0))))


def test_spoof_ramp_is_flagged_within_10_s(spoof_ramp_run: RunResult) -> None:
    r = spoof_ramp_run
    status = np.array(r.integrity_status)
    before = r.integrity_t_s < 40.0
    assert "spoof_suspected" not in status[before]
    flagged = r.integrity_t_s[(status == "spoof_suspected") & ~before]
    assert len(flagged) and flagged[0] <= 50.0
    # while flagged the filter coasts: the estimate does not follow the ramp
    window = (r.t_s >= 40.0) & (r.t_s <= 50.0)
    assert np.abs(r.err[window, 1]).max() < 3.0


def test_spoof_ramp_stays_excluded(spoof_ramp_run: RunResult) -> None:
    """Once flagged, a continuing ramp is not re-admitted when the coasting covariance has
    grown: the estimate stays with truth (inside its own 3.5 sigma), not with the spoofer."""
    r = spoof_ramp_run
    status = np.array(r.integrity_status)
    first = np.flatnonzero(status == "spoof_suspected")[0]
    assert (status[first:] == "spoof_suspected").all()
    late = r.t_s >= r.integrity_t_s[first]
    assert (np.abs(r.err[late, 1]) < 3.5 * r.sigma[late, 1]).all()
    offset_m = r.t_s[-1] - 40.0
    assert abs(r.err[-1, 1]) < 0.3 * offset_m


def test_vision_fixes_bound_the_error_without_gnss() -> None:
    """GNSS lost after 20 s: late (0.2 s) 5 m map-matching fixes hold the position to a few
    metres with consistent NIS, where heading-only aiding drifts tens of metres."""
    gnss = sensors.GnssConfig(rate_hz=5.0, outages=((20.0, 1e9),))
    worst = {}
    for name, optical in (("vision", sensors.OpticalConfig(pos_sigma_m=5.0, latency_s=0.2,
                                                           lever_arm_body_m=(0.1, 0.0, 0.2))),
                          ("heading", sensors.OpticalConfig())):
        sc = Scenario(flight=tr.short_flight(), imu_rate_hz=IMU_HZ, gnss=gnss, optical=optical,
                      record_hz=5.0)
        params = NavParams(lever_arm_camera_body_m=(0.1, 0.0, 0.2))
        r = run(sc, params, seed=3)
        late = r.t_s > 20.0
        worst[name] = np.abs(r.err[late, :2]).max()
        if name == "vision":
            log = r.updates["vision"]
            assert all(log.accepted) and len(log.nis) > 40
            assert 2.0 < np.mean(log.nis) < 4.0  # dof 3: north, east, heading
            assert (np.abs(r.err[late, :2]) < 3.5 * r.sigma[late, :2]).mean() > 0.99
            assert r.counters.get("vision_delayed", 0) == len(log.nis)
    # measured: 3.9 m with vision fixes, 46 m with heading only
    assert worst["vision"] < 10.0 < worst["heading"]


def test_baro_aiding_tightens_height() -> None:
    base = Scenario(flight=tr.short_flight(), imu_rate_hz=IMU_HZ,
                    gnss=sensors.GnssConfig(rate_hz=5.0))
    without = run(base, seed=2)
    with_baro = run(Scenario(flight=base.flight, imu_rate_hz=IMU_HZ, gnss=base.gnss,
                             baro=sensors.BaroConfig(rate_hz=10.0, sigma_m=0.5)), seed=2)
    log = with_baro.updates["baro"]
    assert all(log.accepted) and 0.8 < np.mean(log.nis) < 1.2
    # measured: final height sigma 0.55 m -> 0.06 m, RMS error 1.0 m -> 0.06 m
    assert with_baro.sigma[-1, 2] < 0.3 * without.sigma[-1, 2]
    late = with_baro.t_s > 20.0
    assert np.sqrt(np.mean(with_baro.err[late, 2] ** 2)) < 3.0 * with_baro.sigma[-1, 2]


def test_ground_start_and_takeoff() -> None:
    """From rest on the runway through the take-off roll and climb-out: stays consistent."""
    r = run(Scenario(flight=tr.takeoff_flight(), imu_rate_hz=IMU_HZ,
                     gnss=sensors.GnssConfig(rate_hz=5.0)), seed=1)
    late = r.t_s > 30.0
    assert 5.0 < r.nees_pva[late].mean() < 13.0  # dof 9; measured 7.8
    assert np.abs(r.err[late, :3]).max() < 3.0
    assert not any(k.startswith("imu_") for k in r.counters)


def test_ground_point_fixes_keep_the_filter_consistent_without_gnss() -> None:
    """Vision alone after the first 20 s: fixes of the ground point on the optical axis from 750 m
    (a tilt error moves the predicted point by 13 m per degree) keep NEES and NIS inside their
    chi-square bounds over a Monte Carlo, through climbs and 30 deg-bank turns."""
    flight = tr.Flight(tr.short_flight().segments, height_m=1250.0, speed_mps=20.0)
    sc = Scenario(flight=flight, imu_rate_hz=IMU_HZ,
                  gnss=sensors.GnssConfig(rate_hz=5.0, outages=((20.0, 1e9),)),
                  optical=sensors.OpticalConfig(rate_hz=2.0, pos_sigma_m=1.0,
                                                ground_height_m=500.0),
                  record_hz=2.0)
    traj = tr.generate(flight, IMU_HZ)
    runs = [run(sc, seed=seed, traj=traj) for seed in range(8)]
    n, dof = len(runs), 15
    late = runs[0].t_s > 30.0
    per_epoch = np.mean([r.nees[late] for r in runs], axis=0)
    lo, hi = scipy.stats.chi2.ppf([0.025, 0.975], n * dof) / n
    assert lo <= per_epoch.mean() <= hi, per_epoch.mean()
    assert np.mean((per_epoch >= lo) & (per_epoch <= hi)) > 0.85
    nis = np.concatenate([r.updates["vision"].nis for r in runs])
    vdof = np.concatenate([r.updates["vision"].dof for r in runs])
    ok = np.isfinite(nis)
    assert ok.mean() > 0.99
    lo, hi = scipy.stats.chi2.ppf([0.025, 0.975], vdof[ok].sum())
    assert lo <= nis[ok].sum() <= hi
    # and the fixes do their job: horizontal error stays at metres, not the INS's drift
    horiz = np.hypot(*np.array([r.err[late, :2] for r in runs]).transpose(2, 0, 1))
    assert np.sqrt(np.mean(horiz**2)) < 5.0
