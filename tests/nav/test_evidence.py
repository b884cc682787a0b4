"""The spoofing verdict needs evidence that GNSS, not the INS, is the odd one out."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.nav.earth import offset_geodetic
from companion.nav.evidence import GnssSelfCheck, InsCredibility
from companion.nav.filter import NavFilter
from companion.nav.integrity import SPOOF, GnssIntegrity
from companion.nav.params import NavParams
from companion.sim import sensors
from companion.sim import trajectory as tr
from companion.sim.run import Scenario, run
from companion.types import GnssFix

LAT0, LON0 = math.radians(47.0), math.radians(8.0)
INCONSISTENT = [(60.0, 3), (60.0, 3)]  # both parts far out of their gates
CONSISTENT = [(2.0, 3), (3.0, 3)]


def _fix(t_s: float, north_m: float, vn_mps: float, sats: int = 14,
         sigma_h_m: float = 1.0) -> GnssFix:
    lat, lon, h = offset_geodetic(LAT0, LON0, 500.0, np.array([north_m, 0.0, 0.0]))
    return GnssFix(t_s, math.degrees(lat), math.degrees(lon), h, np.array([vn_mps, 0.0, 0.0]),
                   sigma_h_m, 2.0, 0.1, 3, sats)


def test_gnss_moving_by_its_own_velocity_is_self_consistent() -> None:
    """A 1 m/s ramp with matching velocity (a careful spoofer, or real motion) is not a
    contradiction; a 20 m step without the velocity to make it is, for integrity_evidence_s."""
    check = GnssSelfCheck(NavParams())
    for k in range(50):
        check.push(_fix(0.2 * k, 0.2 * k * 1.0, 1.0))
        assert check.doubts(0.2 * k) == []
    check.push(_fix(10.0, 10.0 + 20.0, 1.0))
    assert "off its own velocity" in check.doubts(10.0)[0]
    assert check.doubts(10.0 + NavParams().integrity_evidence_s + 0.1) == []


@pytest.mark.parametrize("change, doubt", [({"sats": 8}, "satellites 14 -> 8"),
                                           ({"sigma_h_m": 4.0}, "sigma_h 1.0 -> 4.0 m")])
def test_receiver_changing_its_story_is_a_doubt(change: dict, doubt: str) -> None:
    check = GnssSelfCheck(NavParams())
    check.push(_fix(0.0, 0.0, 0.0))
    check.push(_fix(0.2, 0.0, 0.0, **change))
    assert check.doubts(0.2) == [doubt]


def _feed(cred: InsCredibility, rate_hz: float, seconds: float, rng, vib_mps2: float = 0.0,
          peak_mps2: float = 0.0) -> float:
    t = 0.0
    for _ in range(round(seconds * rate_hz)):
        t += 1.0 / rate_hz
        a = np.array([0.0, 0.0, -9.8]) + rng.normal(0.0, vib_mps2 + 1e-3, 3)
        a[0] += peak_mps2
        cred.imu(t, 1.0 / rate_hz, *a)
    return t


def test_ins_credibility_from_rate_vibration_clipping_and_coasting() -> None:
    p = NavParams()
    rng = np.random.default_rng(3)
    quiet = InsCredibility(p)
    quiet.restart(0.0)
    t = _feed(quiet, 200.0, 5.0, rng)
    assert quiet.doubts(t) == [] and quiet.rate_hz == pytest.approx(200.0)
    slow = InsCredibility(p)
    slow.restart(0.0)
    assert slow.doubts(_feed(slow, 25.0, 5.0, rng)) == ["IMU at 25 Hz < 40 Hz"]
    shaking = InsCredibility(p)
    shaking.restart(0.0)
    t = _feed(shaking, 200.0, 5.0, rng, vib_mps2=4.0)
    assert shaking.doubts(t)[0].startswith("vibration") and shaking.vibration_mps2 > 3.0
    clipped = InsCredibility(p)
    clipped.restart(0.0)
    t = _feed(clipped, 200.0, 5.0, rng, peak_mps2=p.integrity_clip_accel_mps2)
    assert "accelerometer clipping" in clipped.doubts(t)
    assert quiet.doubts(p.integrity_credible_coast_s + 1.0)[0].startswith("coasting")
    quiet.aided(p.integrity_credible_coast_s)
    assert quiet.doubts(p.integrity_credible_coast_s + 1.0) == []


@pytest.mark.parametrize("ins_doubts, gnss_doubts, support, verdict", [
    (None, None, False, "spoof"),  # a credible INS outvotes GNSS (the simulated spoof cases)
    (["IMU at 25 Hz < 40 Hz"], ["moved 30 m off its own velocity"], False, "spoof"),
    (["IMU at 25 Hz < 40 Hz"], None, True, "spoof"),  # vision backed the INS
    (["IMU at 25 Hz < 40 Hz"], None, False, "inconsistent"),  # nothing decides
])
def test_verdict(ins_doubts, gnss_doubts, support, verdict) -> None:
    mon = GnssIntegrity(NavParams())
    for k in range(10):
        mon.assess(0.2 * k, CONSISTENT, 1.0, CONSISTENT)
    allowed = []
    for k in range(10, 16):
        if support:
            mon.note_independent_fix()
        allowed.append(mon.assess(0.2 * k, INCONSISTENT, 1.0, INCONSISTENT, ins_doubts,
                                  gnss_doubts))
        if mon.realign:
            break
    if verdict == "spoof":
        assert mon.flags == 1 and mon.status == SPOOF and mon.inconsistencies == 0
        assert allowed[-1] is False
    else:
        assert mon.flags == 0 and mon.inconsistencies == 1 and mon.realign and allowed[-1]
        assert mon.status != SPOOF


def test_a_suspicion_on_the_ins_word_ends_when_the_ins_has_coasted_too_long() -> None:
    """Bounded divergence: a flag raised because the INS was credible, with nothing against
    GNSS itself, does not keep a self-consistent GNSS out once the INS loses its credibility."""
    mon = GnssIntegrity(NavParams())
    for k in range(10):
        mon.assess(0.2 * k, CONSISTENT, 1.0, CONSISTENT)
    t = 2.0
    for _ in range(10):
        t += 0.2
        mon.assess(t, INCONSISTENT, 1.0, INCONSISTENT, [], [])
    assert mon.suspected
    for _ in range(20):
        t += 0.2
        assert not mon.assess(t, INCONSISTENT, 1.0, INCONSISTENT, [], [])
    assert mon.assess(t + 0.2, INCONSISTENT, 1.0, INCONSISTENT, ["coasting 121 s"], [])
    assert mon.realign and not mon.suspected and mon.inconsistencies == 1


def _yaw_run(params: NavParams):
    """A 25 Hz IMU with a 5 % gyro scale error (uncalibrated MEMS) through two 60 deg yaws at
    5 m/s: the heading error the yaws leave drives GNSS out of the INS's covariance, as the
    60 deg yaw did on the real beastayyg log_0036 (docs/replay.md)."""
    flight = tr.Flight((tr.Straight(30.0), tr.Turn(60.0, 20.0, 1.0), tr.Straight(20.0),
                        tr.Turn(-60.0, 20.0, 1.0), tr.Straight(20.0)), speed_mps=5.0)
    sc = Scenario(flight=flight, imu_rate_hz=25.0, gnss=sensors.GnssConfig(rate_hz=5.0),
                  imu=sensors.ImuErrors.from_params(params, gyro_scale=(0.05, 0.05, 0.05)),
                  record_hz=5.0)
    f = NavFilter(params)
    return run(sc, params, seed=1, filt=f), f


def test_yaw_with_a_realistic_imu_error_is_no_spoofing_claim() -> None:
    """Before the verdict the monitor called this healthy GNSS a spoofer (kept as the first
    case: an INS credited at any rate); now GNSS is followed and the INS re-aligned, with the
    published covariance still bounding the error."""
    before, _ = _yaw_run(NavParams(integrity_credible_imu_hz=1.0))
    assert "spoof_suspected" in before.integrity_status
    r, f = _yaw_run(NavParams())
    assert "spoof_suspected" not in r.integrity_status
    assert f.integrity.inconsistencies >= 1 and f.integrity.flags == 0
    assert f.counters["gnss_realigned"] == f.integrity.inconsistencies
    err_h = np.hypot(r.err[:, 0], r.err[:, 1])
    sigma_h = np.hypot(r.sigma[:, 0], r.sigma[:, 1])
    assert err_h.max() < 15.0
    assert np.mean(err_h < 3.0 * sigma_h) > 0.97


def test_a_height_jump_without_vertical_velocity_is_a_contradiction() -> None:
    """The erle `_181_gpsglitch` pattern: the height jumps by 500 m between two fixes."""
    check = GnssSelfCheck(NavParams())
    check.push(_fix(0.0, 0.0, 0.0))
    jumped = _fix(0.2, 0.0, 0.0)
    jumped.height_m += 500.0
    check.push(jumped)
    assert check.doubts(0.2) and "off its own velocity" in check.doubts(0.2)[0]


def test_a_glitch_with_a_low_rate_imu_is_rejected_and_counted() -> None:
    """With a 25 Hz IMU the INS cannot outvote GNSS, but a 50 m jump contradicts the receiver's
    own velocity: flagged (not followed) and rejected while it lasts; once the contradiction is
    integrity_evidence_s old, the healthy stream is followed again rather than kept out by the
    step memory of a low-rate INS. The estimate stays with the truth throughout."""
    p = NavParams()
    flight = tr.Flight((tr.Straight(80.0),), speed_mps=10.0)
    gnss = sensors.GnssConfig(rate_hz=5.0, jumps=(sensors.GnssJump(40.0, 42.0, (50.0, 0, 0)),))
    sc = Scenario(flight=flight, imu_rate_hz=25.0, gnss=gnss, record_hz=5.0)
    f = NavFilter(p)
    r = run(sc, p, seed=2, filt=f)
    assert f.integrity.flags == 1 and f.integrity.inconsistencies == 1
    t, status = r.integrity_t_s, np.array(r.integrity_status)
    assert (status[(t >= 41.0) & (t < 42.0)] == SPOOF).all()
    assert SPOOF not in status[t > 42.0 + p.integrity_evidence_s + 1.0]
    assert f.counters["gnss_integrity"] >= 5
    assert np.abs(r.err[:, :2]).max() < 15.0


def test_a_flag_on_expired_gnss_evidence_ends_when_the_ins_is_not_credible() -> None:
    """A glitch flagged on the receiver's self-contradiction, then a self-consistent stream: a
    25 Hz INS cannot keep GNSS out on the step memory alone, GNSS is followed."""
    mon = GnssIntegrity(NavParams())
    slow = ["IMU at 25 Hz < 40 Hz"]
    for k in range(10):
        mon.assess(0.2 * k, CONSISTENT, 1.0, CONSISTENT, slow, [])
    t = 2.0
    for _ in range(5):
        t += 0.2
        mon.assess(t, INCONSISTENT, 1.0, INCONSISTENT, slow, ["moved 50 m off its velocity"])
    assert mon.suspected and mon.flags == 1
    t += 0.2
    assert mon.assess(t, INCONSISTENT, 1.0, INCONSISTENT, slow, [])
    assert mon.realign and mon.inconsistencies == 1 and not mon.suspected
