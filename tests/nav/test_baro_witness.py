"""The barometer as the witness of GNSS height (``evidence.BaroWitness``), and the glitch of the
erle ``_181_gpsglitch`` log in simulation: a receiver that wanders 100-200 m off for 40 s,
self-consistently (its velocity follows its positions), while the INS cannot be believed either
(25 Hz point samples of a vibrating quad). Before the witness the filter followed the receiver
with the receiver's own sigma (re-aligned onto it, the error far outside the stated sigma) or,
had it coasted, ran away (2.9 km in 69 s on the log)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core.initializer import InitConfig
from companion.core.pipeline import Pipeline
from companion.loopback.scoring import Truth
from companion.nav.evidence import BARO_OFFSET_FIRST, BaroWitness
from companion.nav.params import NavParams
from companion.sim import sensors
from companion.sim.imupath import degrade
from companion.sim.trajectory import Flight, Straight, Turn, generate
from companion.types import GnssFix
from tests.sim.test_imu_pathologies import VIBRATING

GLITCH_S = (45.0, 80.0)  # after the 0.5 s logging gap at 40 s
# a slow quad's 160 s: legs and turns, so the INS has tilt and heading to get wrong
FLIGHT = Flight((Straight(40.0), Turn(180.0, 30.0), Straight(40.0), Turn(-180.0, 30.0),
                 Straight(20.0)), height_m=500.0, speed_mps=8.0)


def _fix(t_s: float, height_m: float, sigma_v_m: float = 2.0) -> GnssFix:
    return GnssFix(t_s, 47.0, 8.0, height_m, np.zeros(3), 1.5, sigma_v_m, 0.3, 3, 12)


def test_witness_learns_the_offset_flags_a_glitch_and_holds_it() -> None:
    w = BaroWitness(NavParams())
    rng = np.random.default_rng(3)
    t, out = 0.0, []
    while t < 120.0:
        drift_m = 0.03 * t  # the barometer's datum wanders 3.6 m over the flight
        w.baro(t, 20.0 + drift_m + rng.normal(0.0, 0.3))
        glitch_m = 150.0 * math.sin(math.pi * (t - 40.0) / 30.0) if 40.0 <= t < 70.0 else 0.0
        out.append((t, w.check(_fix(t, 520.0 + glitch_m + rng.normal(0.0, 1.0)))))
        t += 0.2
    err = np.array(out)
    before = err[err[:, 0] < 40.5]
    assert not before[:, 1].any()  # no contradiction while the receiver is healthy
    assert w.contradictions > 0
    glitch = err[(err[:, 0] >= 42.0) & (err[:, 0] < 70.0)]
    assert (glitch[:, 1] > 10.0).all()  # held while the receiver crosses the right height
    assert not err[err[:, 0] > 105.0][:, 1].any()  # and gone after it
    # the offset did not follow the glitch, and followed the drift (within the noise)
    assert w.height_m(20.0 + 0.03 * 120.0) == pytest.approx(520.0, abs=1.5)


def test_no_witness_before_the_offset_is_learned() -> None:
    w = BaroWitness(NavParams())
    w.baro(0.0, 0.0)
    assert w.height_m(0.0) is None
    for k in range(BARO_OFFSET_FIRST):
        assert w.check(_fix(0.1 * k, 500.0 + 100.0 * k)) == 0.0
    assert w.height_m(0.0) is not None


def _glitch_ned_m(t_s: float) -> np.ndarray:
    """The receiver's error: smooth, 100-200 m, self-consistent (velocity follows it)."""
    if not GLITCH_S[0] <= t_s < GLITCH_S[1]:
        return np.zeros(3)
    u = (t_s - GLITCH_S[0]) / (GLITCH_S[1] - GLITCH_S[0])
    env = math.sin(math.pi * u)
    return env * np.array([120.0 * math.sin(7.0 * u), 90.0 * math.cos(5.0 * u) - 90.0,
                           -180.0 * math.sin(4.0 * u)])


def _glitched(fixes: list[GnssFix]) -> list[GnssFix]:
    out = []
    for f in fixes:
        d = _glitch_ned_m(f.t_s)
        if not d.any():
            out.append(f)
            continue
        lat, lon = f.lat_deg + math.degrees(d[0] / 6_378_137.0), f.lon_deg + math.degrees(
            d[1] / (6_378_137.0 * math.cos(math.radians(f.lat_deg))))
        rate = (_glitch_ned_m(f.t_s + 0.05) - _glitch_ned_m(f.t_s - 0.05)) / 0.1
        out.append(GnssFix(f.t_s, lat, lon, f.height_m - d[2], f.vel_ned_mps + rate,
                           14.0, 20.0, 3.0, 3, 8))  # the receiver's own sigmas rise too
    return out


def test_a_long_self_consistent_glitch_is_deweighted_and_the_estimate_stays_honest() -> None:
    params = NavParams()
    traj = generate(FLIGHT, 400.0)
    truth = Truth(traj)
    rng = np.random.default_rng(7)
    imu = sensors.simulate_imu(traj, sensors.ImuErrors.from_params(params), rng)
    samples = degrade(traj.t_s[1:], imu.accel_mps2, imu.gyro_radps, VIBRATING, rng)
    gnss = _glitched(sensors.simulate_gnss(traj, sensors.GnssConfig.from_params(
        params, report_sigmas=True), rng).fixes)
    pipe = Pipeline(params, InitConfig(mode="gnss"))
    j, next_att, next_baro, rows = 0, 0.0, 0.0, []
    for s in samples:
        k = round((s.t_s - traj.t_s[0]) / traj.dt_s)
        if s.t_s >= next_att:  # the autopilot's ATTITUDE at 10 Hz, 0.2 deg of error
            pipe.attitude(s.t_s, traj.euler_rad[k] + rng.normal(0.0, math.radians(0.2), 3))
            next_att = s.t_s + 0.1
        if s.t_s >= next_baro:  # its barometer at 10 Hz on a datum 480 m below the ellipsoid
            pipe.baro(s.t_s, traj.height_m[k] - 480.0 + rng.normal(0.0, 0.5))
            next_baro = s.t_s + 0.1
        pipe.imu(s)
        while j < len(gnss) and gnss[j].t_s <= s.t_s:
            pipe.gnss(gnss[j])
            j += 1
            nav = pipe.state()
            if nav is not None:
                err_h = truth.horizontal_error_m(nav.t_s, nav.lat_deg, nav.lon_deg)
                err_v = nav.height_m - traj.height_m[k]
                rows.append((nav.t_s, err_h, math.sqrt(nav.cov[0, 0] + nav.cov[1, 1]), err_v,
                             pipe.counters["gnss_baro_deweighted"]))
    r = np.array(rows)
    before = r[r[:, 0] < GLITCH_S[0]]
    assert before[-1, 4] == 0  # a healthy receiver is never de-weighted
    n_glitch = sum(GLITCH_S[0] <= f.t_s < GLITCH_S[1] for f in gnss)
    assert r[-1, 4] >= 0.5 * n_glitch  # the glitch counted (its first seconds are within the
    assert pipe.counters["gnss_spoof_suspected"] <= 1  # receiver's own vertical sigma, 20 m)
    flagged_s = r[r[:, 4] > 0][0, 0]
    glitch = r[(r[:, 0] >= flagged_s + 2.0) & (r[:, 0] < GLITCH_S[1])]
    worst_glitch_m = max(float(np.linalg.norm(_glitch_ned_m(f.t_s))) for f in gnss)
    # no runaway (never further off than the receiver itself), and the stated sigma covers it
    assert glitch[:, 1].max() < worst_glitch_m
    assert (glitch[:, 1] <= 3.0 * glitch[:, 2]).mean() >= 0.85
    assert np.abs(glitch[:, 3]).max() < 15.0  # the barometer holds the height
    after = r[r[:, 0] > GLITCH_S[1] + 25.0]
    assert len(after) and after[:, 1].max() < 5.0  # tracking the healthy receiver again
