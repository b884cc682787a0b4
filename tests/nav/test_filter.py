"""NavFilter behaviour: aided flight, gates, Joseph update, input rejection, delayed fixes."""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import pytest

from companion.nav.earth import geodetic_offset_ned_m
from companion.nav.filter import NavFilter
from companion.nav.kalman import innovation_stats, joseph_update
from companion.nav.params import NavParams
from companion.nav.rotations import euler_to_quat
from companion.types import GnssFix, ImuSample, VisionFix

GNSS_EVERY = 20  # 5 Hz GNSS with the 100 Hz test IMU


def start(flight, params: NavParams | None = None) -> NavFilter:
    f = NavFilter(params or NavParams())
    llh, vel = flight.truth_at(0.0)
    f.initialize(0.0, llh[0], llh[1], llh[2], vel, flight.q_nb)
    return f


def fly(f: NavFilter, flight, k0: int, k1: int, rng, gnss: bool = True, **gnss_kw) -> None:
    for k in range(k0, k1):
        imu = flight.imu[k]
        assert f.predict(imu)
        if gnss and (k + 1) % GNSS_EVERY == 0:
            f.update_gnss(flight.gnss(imu.t_s, rng, f.params, **gnss_kw))


def pos_error_m(f: NavFilter, flight) -> np.ndarray:
    s = f.state()
    llh, _ = flight.truth_at(s.t_s)
    return geodetic_offset_ned_m(math.radians(s.lat_deg), math.radians(s.lon_deg), s.height_m,
                                 tuple(llh))


def test_joseph_update_keeps_p_symmetric_pd() -> None:
    """Near-singular measurements (R ~ 1e-10 of P) would break the simple form (I-KH)P."""
    rng = np.random.default_rng(3)
    a = rng.normal(size=(15, 15))
    p = a @ a.T + 1e-3 * np.eye(15)
    for _ in range(200):
        h = rng.normal(size=(3, 15))
        r = np.eye(3) * 10.0 ** rng.uniform(-10, 1)
        innov = rng.normal(size=3)
        s, pht, _ = innovation_stats(p, h, r, innov)
        out = joseph_update(p, h, r, innov, s, pht)
        assert out is not None
        p = out[1]
        assert np.array_equal(p, p.T)
        assert np.linalg.eigvalsh(p).min() > 0.0


def test_aided_flight_converges_and_stays_consistent(flight_120s) -> None:
    rng = np.random.default_rng(11)
    f = start(flight_120s)
    fly(f, flight_120s, 0, len(flight_120s.imu), rng)
    s = f.state()
    err = pos_error_m(f, flight_120s)
    sig = np.sqrt(np.diag(s.cov))
    assert np.all(np.abs(err) < 4.0 * sig[:3])
    assert np.all(np.abs(s.vel_ned_mps - flight_120s.truth_at(s.t_s)[1]) < 4.0 * sig[3:6])
    # accelerometer bias along gravity is observable in 2 minutes of aided flight
    assert abs(s.accel_bias_mps2[2] - flight_120s.accel_bias[2]) < 4.0 * sig[11]
    assert sig[11] < 0.5 * NavParams().init_accel_bias_sigma_mps2
    assert np.array_equal(s.cov, s.cov.T) and np.linalg.eigvalsh(s.cov).min() > 0.0
    assert f.counters.get("gnss_accepted", 0) > 550
    assert f.integrity.status == "good"
    assert s.health["filter"] == "ok"


def test_gnss_jump_of_50m_is_rejected(flight_120s) -> None:
    rng = np.random.default_rng(12)
    f = start(flight_120s)
    fly(f, flight_120s, 0, 3000, rng)
    before = f.state()
    res = f.update_gnss(flight_120s.gnss(f.t, rng, f.params, offset_ned_m=np.array([50.0, 0, 0])))
    # parts are gated separately: the position is refused, the consistent velocity fused
    assert res.reason == "gnss_pos_gate" and res.innovation.shape == (6,)
    assert not res.part("gnss_pos").accepted and res.part("gnss_pos").nis > 50.0
    assert res.accepted and res.part("gnss_vel").accepted and res.dof == 3
    assert f.counters["gnss_pos_gate"] == 1 and f.counters["gnss_vel_accepted"] > 0
    after = f.state()
    moved = geodetic_offset_ned_m(math.radians(after.lat_deg), math.radians(after.lon_deg),
                                  after.height_m, (math.radians(before.lat_deg),
                                                   math.radians(before.lon_deg), before.height_m))
    assert np.abs(moved).max() < 0.05  # only the velocity's small correction, not 50 m
    assert f.update_gnss(flight_120s.gnss(f.t + 0.2, rng, f.params, offset_ned_m=np.array(
        [50.0, 0, 0]), vel_offset_mps=np.array([5.0, 0, 0]))).accepted is False


def test_spoofing_ramp_flagged_within_10s_and_gnss_blocked(flight_120s) -> None:
    """1 m/s position drift with matching velocity, from zero offset, after 40 s clean.

    With 1 Hz vision fixes the coasting filter also stays close to the truth.
    """
    rng = np.random.default_rng(13)
    f = start(flight_120s)
    fly(f, flight_120s, 0, 4000, rng)
    assert f.integrity.status == "good"
    t0 = f.t
    flagged_at = None
    for k in range(4000, 8000):
        imu = flight_120s.imu[k]
        f.predict(imu)
        if (k + 1) % GNSS_EVERY == 0:
            dt = imu.t_s - t0
            f.update_gnss(flight_120s.gnss(imu.t_s, rng, f.params,
                                           offset_ned_m=np.array([dt, 0.0, 0.0]),
                                           vel_offset_mps=np.array([1.0, 0.0, 0.0])))
            if flagged_at is None and f.integrity.status == "spoof_suspected":
                flagged_at = dt
        if (k + 1) % 100 == 0:
            assert f.update_vision(_vision_fix(flight_120s, imu.t_s, rng)).accepted
    assert flagged_at is not None and flagged_at <= 10.0
    assert f.integrity.status == "spoof_suspected"  # still flagged 40 s on: never re-trusted
    assert f.counters["gnss_integrity"] > 150
    # coasting on INS + vision, the 40 m spoofed offset did not enter the estimate
    assert abs(pos_error_m(f, flight_120s)[0]) < 5.0


def test_spoof_stays_excluded_without_vision(flight_120s) -> None:
    """Coasting on the INS alone, P grows until single epochs pass their gates (~20 s); the
    evidence summed since the flag still keeps the spoofed stream out for the 60 s tested."""
    rng = np.random.default_rng(14)
    f = start(flight_120s)
    fly(f, flight_120s, 0, 4000, rng)
    statuses = []
    for k in range(4000, 10000):
        imu = flight_120s.imu[k]
        f.predict(imu)
        if (k + 1) % GNSS_EVERY == 0:
            dt = imu.t_s - 40.0
            f.update_gnss(flight_120s.gnss(imu.t_s, rng, f.params,
                                           offset_ned_m=np.array([dt, 0.0, 0.0]),
                                           vel_offset_mps=np.array([1.0, 0.0, 0.0])))
            statuses.append(f.integrity.status)
    assert statuses.index("spoof_suspected") <= 50  # within 10 s
    assert set(statuses[50:]) == {"spoof_suspected"}
    assert f.counters.get("gnss_pos_gate", 0) + f.counters.get("gnss_vel_gate", 0) <= 10


def test_short_glitch_flag_clears_on_clean_data(flight_120s) -> None:
    """A 1.2 s, 50 m glitch trips the consecutive-rejection test; clean data re-admits GNSS."""
    rng = np.random.default_rng(15)
    f = start(flight_120s)
    fly(f, flight_120s, 0, 4000, rng)
    fly(f, flight_120s, 4000, 4120, rng, offset_ned_m=np.array([50.0, 0.0, 0.0]))
    assert f.integrity.status == "spoof_suspected"
    fly(f, flight_120s, 4120, 5620, rng)  # 15 s clean
    assert f.integrity.status == "good"
    assert np.abs(pos_error_m(f, flight_120s)).max() < 5.0


def test_clean_gnss_raises_no_integrity_flag(flight_120s) -> None:
    for seed in range(3):
        f = start(flight_120s)
        fly(f, flight_120s, 0, len(flight_120s.imu), np.random.default_rng(100 + seed))
        assert f.integrity.flags == 0


@pytest.mark.parametrize(
    ("sample", "reason"),
    [
        (ImuSample(0.01, np.array([0.0, np.nan, -9.8]), np.zeros(3), 0.01), "imu_not_finite"),
        (ImuSample(0.01, np.zeros(3), np.array([np.inf, 0, 0]), 0.01), "imu_not_finite"),
        (ImuSample(0.01, np.array([0.0, 0.0, -17 * 9.81]), np.zeros(3), 0.01), "imu_accel_range"),
        (ImuSample(0.01, np.array([0.0, 0.0, -9.8]), np.array([0, 36.0, 0]), 0.01),
         "imu_gyro_range"),
        (ImuSample(0.01, np.array([0.0, 0.0, -9.8]), np.zeros(3), -0.01), "imu_bad_dt"),
        (ImuSample(0.01, np.array([0.0, 0.0, -9.8]), np.zeros(3), math.nan), "imu_bad_dt"),
        (ImuSample(-0.01, np.array([0.0, 0.0, -9.8]), np.zeros(3), 0.01), "imu_time_backwards"),
        (ImuSample(0.0, np.array([0.0, 0.0, -9.8]), np.zeros(3), 0.01), "imu_time_repeat"),
        (ImuSample(0.01, np.zeros(2), np.zeros(3), 0.01), "imu_bad_shape"),
    ],
)
def test_bad_imu_rejected_and_counted(sample: ImuSample, reason: str) -> None:
    f = NavFilter()
    f.initialize(0.0, 0.88, 0.53, 100.0, np.zeros(3), np.array([1.0, 0, 0, 0]))
    before = f.state()
    assert not f.predict(sample)
    assert f.counters == {reason: 1}
    after = f.state()
    assert after.t_s == before.t_s and np.array_equal(after.cov, before.cov)
    assert np.array_equal(after.vel_ned_mps, before.vel_ned_mps)


def test_imu_gap_resets_time_base_and_grows_p() -> None:
    f = NavFilter(NavParams(max_imu_gap_s=0.1))
    f.initialize(0.0, 0.88, 0.53, 100.0, np.array([10.0, 0.0, 0.0]), np.array([1.0, 0, 0, 0]))
    acc = np.array([0.0, 0.0, -9.81])
    assert f.predict(ImuSample(0.01, acc, np.zeros(3), 0.01))
    before = f.state()
    p_before = before.cov
    assert not f.predict(ImuSample(2.0, acc, np.zeros(3), 0.01))
    assert f.counters["imu_gap_reset"] == 1
    assert f.t == 2.0
    moved = geodetic_offset_ned_m(math.radians(f.state().lat_deg), math.radians(
        f.state().lon_deg), f.state().height_m, (math.radians(before.lat_deg),
                                                  math.radians(before.lon_deg), before.height_m))
    assert np.allclose(moved, [10.0 * 1.99, 0.0, 0.0], atol=0.01)  # dead-reckoned
    assert np.all(np.diag(f.state().cov)[3:6] > np.diag(p_before)[3:6])
    assert f.predict(ImuSample(2.01, acc, np.zeros(3), 0.01))  # runs on from the new base


def test_a_short_imu_gap_in_a_turn_holds_the_rates() -> None:
    """PX4 SIH's IMU stream lost 0.12 s in a 50 deg/s turn (docs/sitl.md): coasted at a fixed
    attitude the heading came out 6 deg off, past the matcher's heading search. Bridged with
    the held rate it is right, and P has opened by the held rate's possible change."""
    yaw_rate = math.radians(50.0)
    f = NavFilter(NavParams(max_imu_gap_s=0.1))
    f.initialize(0.0, 0.88, 0.53, 100.0, np.zeros(3), np.array([1.0, 0, 0, 0]))
    acc, gyro = np.array([0.0, 0.0, -9.81]), np.array([0.0, 0.0, yaw_rate])
    for k in range(1, 101):
        assert f.predict(ImuSample(k * 0.004, acc, gyro, 0.004))
    sigma_yaw_before = math.sqrt(f.state().cov[8, 8])
    assert not f.predict(ImuSample(0.4 + 0.12, acc, gyro, 0.004))  # the gap
    assert f.counters["imu_gap_reset"] == 1
    state = f.state()
    assert math.degrees(state.euler_rad[2]) == pytest.approx(math.degrees(yaw_rate * 0.52),
                                                             abs=0.05)
    # 0.2 rad/s x 0.06 s = 0.69 deg added in quadrature
    assert math.degrees(math.sqrt(state.cov[8, 8] - sigma_yaw_before**2)) == pytest.approx(
        0.69, abs=0.05)
    # a gap before any sample (ArduPlane SITL's stream, 0.31 s straight after a static start)
    # has nothing to hold: bridged with no specific force it fell at 3 m/s
    fresh = NavFilter(NavParams(max_imu_gap_s=0.1))
    fresh.initialize(0.0, 0.88, 0.53, 100.0, np.zeros(3), np.array([1.0, 0, 0, 0]))
    assert not fresh.predict(ImuSample(0.31, acc, np.zeros(3), 0.02))
    assert np.abs(fresh.state().vel_ned_mps).max() < 1e-9
    long_gap = NavFilter(NavParams(max_imu_gap_s=0.1, imu_gap_hold_max_s=0.1))
    long_gap.initialize(0.0, 0.88, 0.53, 100.0, np.zeros(3), np.array([1.0, 0, 0, 0]))
    assert long_gap.predict(ImuSample(0.004, acc, gyro, 0.004))
    assert not long_gap.predict(ImuSample(0.124, acc, gyro, 0.004))
    assert math.degrees(long_gap.state().euler_rad[2]) == pytest.approx(
        math.degrees(yaw_rate * 0.004), abs=0.01)  # beyond imu_gap_hold_max_s: held attitude


def test_increments_entry_rejects_like_rates() -> None:
    f = NavFilter()
    f.initialize(0.0, 0.88, 0.53, 100.0, np.zeros(3), np.array([1.0, 0, 0, 0]))
    assert not f.predict_increments(0.01, np.array([0.0, 0.5, 0.0]), np.zeros(3))  # 50 rad/s
    assert not f.predict_increments(0.0, np.zeros(3), np.zeros(3))
    assert not f.predict_increments(math.nan, np.zeros(3), np.zeros(3))
    assert f.counters == {"imu_gyro_range": 1, "imu_time_repeat": 1, "imu_not_finite": 1}
    assert f.predict_increments(0.01, np.zeros(3), np.array([0.0, 0.0, -0.0981]))


def test_not_initialized_is_counted_not_raised() -> None:
    f = NavFilter()
    assert not f.predict(ImuSample(0.01, np.zeros(3), np.zeros(3), 0.01))
    assert not f.update_gnss(GnssFix(0.0, 50.0, 30.0, 100.0)).accepted
    assert f.counters == {"imu_not_initialized": 1, "gnss_not_initialized": 1}


def test_bad_measurements_rejected_with_reasons(flight_120s) -> None:
    f = start(flight_120s)
    fly(f, flight_120s, 0, 100, np.random.default_rng(0), gnss=False)
    t = f.t
    assert f.update_gnss(GnssFix(t, math.nan, 30.0, 100.0)).reason == "gnss_not_finite"
    assert f.update_gnss(GnssFix(t, 95.0, 30.0, 100.0)).reason == "gnss_out_of_range"
    assert f.update_gnss(GnssFix(t, 50.0, 30.0, 100.0, fix_type=2)).reason == "gnss_no_3d_fix"
    assert f.update_heading(t, math.inf, 1e-4).reason == "heading_not_finite"
    assert f.update_heading(t, 0.1, -1.0).reason == "heading_bad_variance"
    assert f.update_baro(t, math.nan, 1.0).reason == "baro_not_finite"
    assert f.update_baro(t + 5.0, 300.0, 1.0).reason == "from_future"
    assert f.update_baro(t - 5.0, 300.0, 1.0).reason == "too_late"
    bad_cov = VisionFix(t, True, 50.45, 30.52, cov_neh=-np.eye(3))
    assert f.update_vision(bad_cov).reason == "vision_bad_covariance"
    assert f.update_vision(VisionFix(t, False, reason="no_match")).reason == "vision_no_fix"
    s = f.state()
    assert np.isfinite(s.cov).all() and np.isfinite(s.vel_ned_mps).all()
    assert sum(f.counters.values()) == 10


def _vision_fix(flight, t_s: float, rng) -> VisionFix:
    """A map-matching fix: truth plus noise drawn from its own covariance (2 m, 0.01 rad)."""
    params = NavParams(gnss_pos_var_ned_m2=(4.0, 4.0, 1.0))
    fix = flight.gnss(t_s, rng, params)
    cov = np.diag([4.0, 4.0, 1e-4])
    yaw = 0.3 + rng.normal(0.0, 0.01)
    return VisionFix(t_s, True, fix.lat_deg, fix.lon_deg, heading_rad=yaw, cov_neh=cov)


def test_late_vision_fix_equals_on_time_fusion(flight_120s) -> None:
    """Same fix fused on time vs 250 ms late (with a GNSS fix fused in between)."""
    rng = np.random.default_rng(21)
    fixes = {}
    runs = []
    for late in (False, True):
        f = start(flight_120s)
        rng_g = np.random.default_rng(5)
        for k in range(3000):
            imu = flight_120s.imu[k]
            f.predict(imu)
            if (k + 1) % GNSS_EVERY == 0:
                f.update_gnss(flight_120s.gnss(imu.t_s, rng_g, f.params))
            if k == 2500:
                fixes.setdefault("v", _vision_fix(flight_120s, imu.t_s, rng))
                if not late:
                    res = f.update_vision(fixes["v"])
            if late and k == 2525:
                res = f.update_vision(fixes["v"])
        assert res.accepted
        runs.append((f.state(), res, f.counters))
    (a, ra, ca), (b, rb, cb) = runs
    assert ra.nis == pytest.approx(rb.nis, rel=1e-9)
    assert np.allclose(ra.innovation, rb.innovation, rtol=0, atol=1e-9)
    assert abs(a.lat_deg - b.lat_deg) < 1e-11 and abs(a.lon_deg - b.lon_deg) < 1e-11
    assert np.allclose(a.vel_ned_mps, b.vel_ned_mps, rtol=0, atol=1e-9)
    assert np.allclose(a.cov, b.cov, rtol=1e-9, atol=1e-15)
    assert cb["vision_delayed"] == 1 and cb["gnss_accepted"] == ca["gnss_accepted"]


def test_reduced_rate_covariance_matches_every_sample(flight_120s) -> None:
    """P propagated every 50 ms from the interval's mean specific force vs every sample."""
    sig = []
    for interval in (0.0, 0.05):
        f = start(flight_120s, NavParams(cov_interval_s=interval))
        fly(f, flight_120s, 0, 6000, np.random.default_rng(1))
        sig.append(np.sqrt(np.diag(f.state().cov)))
    assert np.allclose(sig[0], sig[1], rtol=5e-3, atol=0)


def test_heading_and_baro_updates_shrink_their_sigmas(flight_120s) -> None:
    f = start(flight_120s)
    fly(f, flight_120s, 0, 500, np.random.default_rng(2), gnss=False)
    p0 = np.diag(f.state().cov)
    assert f.update_heading(f.t, 0.3, 1.225e-5).accepted
    llh, _ = flight_120s.truth_at(f.t)
    assert f.update_baro(f.t, llh[2], 1.0).accepted
    p1 = np.diag(f.state().cov)
    assert p1[8] < 0.1 * p0[8] and p1[2] < 0.1 * p0[2]
    assert abs(f.state().euler_rad[2] - 0.3) < 0.01


def test_divergence_reported_in_health() -> None:
    f = NavFilter()
    p0 = np.eye(15) * 1e12
    f.initialize(0.0, 0.88, 0.53, 100.0, np.zeros(3), np.array([1.0, 0, 0, 0]), p0=p0)
    for k in range(1, 11):
        f.predict(ImuSample(0.01 * k, np.array([0.0, 0.0, -9.81]), np.zeros(3), 0.01))
    assert f.state().health["filter"] == "diverged"
    assert f.counters["filter_diverged"] == 1


def test_reduced_rate_covariance_in_a_turn(circle) -> None:
    """Same check while turning at 0.1 rad/s and climbing, with heading aiding at 1 Hz."""
    _, vel, dth, dv = circle(20.0, 0.1, 2.0, 0.3, 30.0, 0.01)
    sig = []
    for interval in (0.0, 0.05):
        f = NavFilter(NavParams(cov_interval_s=interval))
        f.initialize(0.0, 0.8805, 0.5327, 300.0, vel(0.0), np.array([1.0, 0, 0, 0]))
        for k in range(len(dth)):
            f.predict_increments((k + 1) * 0.01, dth[k], dv[k])
            if (k + 1) % 100 == 0:
                f.update_heading(f.t, f.state().euler_rad[2], 1e-4)
        sig.append(np.sqrt(np.diag(f.state().cov)))
    assert np.allclose(sig[0], sig[1], rtol=2e-3, atol=0)


def test_gnss_status_lost_without_fixes(flight_120s) -> None:
    f = start(flight_120s)
    fly(f, flight_120s, 0, 1000, np.random.default_rng(3))
    assert f.integrity.status == "good"
    fly(f, flight_120s, 1000, 1300, np.random.default_rng(3), gnss=False)  # 3 s without
    assert f.integrity.status == "lost"
    assert f.state().health["gnss"] == "lost"


def test_ground_point_fix_between_imu_samples_is_predicted_at_its_stamp() -> None:
    """Rolling at 0.3 rad/s 750 m above ground, a fix stamped 8 ms after the last IMU sample sees
    the optical axis 1.8 m further along: the innovation accounts for the turn and the motion."""
    from companion.nav import earth
    from companion.nav.rotations import quat_mult, quat_to_dcm, rotvec_to_quat
    from companion.nav.strapdown import Strapdown

    f = NavFilter(NavParams())
    f.initialize(0.0, math.radians(47.0), math.radians(-99.0), 1250.0, np.array([20.0, 0, 0]),
                 np.array([1.0, 0.0, 0.0, 0.0]))
    g = 9.80665
    assert f.predict(ImuSample(0.01, np.array([0.0, 0.0, -g]), np.array([0.3, 0.0, 0.0]), 0.01))
    ins, lead = f.ins, 0.008
    w_ned = quat_to_dcm(np.array(ins.q)) @ np.array(ins.w_body)
    at_stamp = Strapdown(ins.lat, ins.lon, ins.h, list(ins.v),
                         quat_mult(rotvec_to_quat(w_ned * lead), np.array(ins.q)))
    axis = quat_to_dcm(np.array(at_stamp.q)) @ np.array([0.0, 0.0, 1.0])
    los = axis * (ins.h - ins.v[2] * lead - 500.0) / axis[2]
    cam = np.array(ins.v) * lead
    lat_deg = math.degrees(ins.lat + cam[0] / (earth.radii_m(ins.lat)[0] + ins.h))
    fix = VisionFix(0.01 + lead, True, lat_deg, math.degrees(ins.lon), heading_rad=math.nan,
                    cov_neh=np.eye(3), los_ned_m=los, los_body=np.array([0.0, 0.0, 1.0]),
                    ground_height_m=500.0)
    assert np.hypot(*los[:2]) > 2.0  # banked: the ground point is well off the nadir
    result = f.update_vision(fix)
    assert result.accepted
    assert np.abs(result.innovation[:2]).max() < 0.05  # 1.8 m without the rotation term


def test_per_axis_imu_noise_is_resolved_through_the_attitude() -> None:
    """Gyro noise on the body x (roll) axis only, heading east: the attitude variance grows
    about east, not north; turned to north, about north. Equal PSDs keep Q constant."""
    def grown(yaw_rad: float, gyro_psd: tuple[float, float, float]) -> np.ndarray:
        f = NavFilter(NavParams())
        f.initialize(0.0, math.radians(47.0), math.radians(-97.0), 300.0, np.zeros(3),
                     euler_to_quat(0.0, 0.0, yaw_rad), p0=np.diag(np.full(15, 1e-12)))
        f.set_imu_noise((1e-6,) * 3, gyro_psd)
        for k in range(1, 101):
            assert f.predict(ImuSample(k * 0.01, np.array([0.0, 0.0, -9.80]), np.zeros(3),
                                       0.01))
        f.state()
        return np.diag(f.p)[6:9]

    east = grown(math.pi / 2, (1e-4, 1e-10, 1e-10))
    north = grown(0.0, (1e-4, 1e-10, 1e-10))
    assert east[1] == pytest.approx(1e-4 * 1.0, rel=0.05) and east[0] < 1e-3 * east[1]
    assert north[0] == pytest.approx(1e-4 * 1.0, rel=0.05) and north[1] < 1e-3 * north[0]
    same = grown(math.pi / 2, (1e-4,) * 3)
    assert same == pytest.approx(np.full(3, 1e-4), rel=0.05)


def test_the_receivers_velocity_accuracy_can_be_set_aside(flight_120s) -> None:
    """PX4 SIH's GPS_RAW_INT says vel_acc 0.4 m/s for a velocity 0.085 m/s off the truth: with
    ``gnss_receiver_vel_sigma`` off, the configured variance weighs it, and a 0.3 m/s velocity
    error shows (NIS / dof 0.3^2 / 0.09^2 = 11 against 0.56 at the receiver's word)."""
    rng = np.random.default_rng(7)
    f = start(flight_120s)
    fly(f, flight_120s, 0, 1000, rng)
    nis = {}
    for own in (True, False):
        g = copy.deepcopy(f)
        g.params = dataclasses.replace(g.params, gnss_receiver_vel_sigma=own,
                                       gnss_vel_var_m2ps2=0.09**2)
        fix = flight_120s.gnss(g.t, rng, g.params, vel_offset_mps=np.array([0.3, 0.0, 0.0]))
        fix = dataclasses.replace(fix, sigma_vel_mps=0.4)
        result = g.update_gnss(fix)
        nis[own] = next(p.nis / p.dof for p in result.parts if p.kind == "gnss_vel")
    assert nis[True] < 1.5 and nis[False] > 4.0 * nis[True]
