"""The deterministic core: start conditions, GNSS ordering, resets and replay determinism."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from companion.core.initializer import InitConfig
from companion.core.pipeline import Pipeline, PipelineOptions, replay
from companion.loopback.scoring import Truth
from companion.nav.params import NavParams
from companion.nav.rotations import quat_mult, rotvec_to_quat
from companion.sim import sensors
from companion.sim.run import Scenario, epochs, simulate
from companion.sim.trajectory import Flight, Straight, generate, turn_flight
from companion.types import GnssFix, ImuSample


@pytest.fixture(scope="module")
def flight_data():
    params = NavParams()
    flight = turn_flight()
    traj = generate(flight, 100.0)
    gnss = sensors.GnssConfig.from_params(params, report_sigmas=True)
    data = simulate(Scenario(flight=flight, imu_rate_hz=100.0, gnss=gnss, optical=None), params,
                    np.random.default_rng(3), traj)
    return params, data


def feed(pipeline: Pipeline, data, attitude: bool = True) -> list:
    """Drive the pipeline as the service does; return (t, state) at 10 Hz."""
    out = []
    for k, (imu, items) in enumerate(epochs(data)):
        if attitude and k % 10 == 0:
            pipeline.attitude(imu.t_s, data.traj.euler_rad[k])
        pipeline.imu(imu)
        for item in items:
            if isinstance(item, GnssFix):
                pipeline.gnss(item)
        if k % 10 == 0 and pipeline.filter is not None:
            out.append(pipeline.state())
    return out


def test_navigates_and_replays_identically(flight_data):
    params, data = flight_data
    live = Pipeline(params, InitConfig(), PipelineOptions(record=True))
    states = feed(live, data)
    assert live.status == "navigating"
    assert live.started_how == "gnss+attitude"
    truth = Truth(data.traj)
    err = [truth.horizontal_error_m(s.t_s, s.lat_deg, s.lon_deg) for s in states]
    assert np.sqrt(np.mean(np.square(err))) < 6.0
    again = list(replay(live.events, Pipeline(params, InitConfig()), every_s=0.1))
    first = list(replay(live.events, Pipeline(params, InitConfig()), every_s=0.1))
    assert len(again) == len(first) > 100
    for a, b in zip(again, first, strict=True):
        assert a.t_s == b.t_s and a.lat_deg == b.lat_deg and a.lon_deg == b.lon_deg
    # and the replay is the live run: every live state has its bit-identical replayed twin
    by_t = {s.t_s: s for s in again}
    twins = [(s, by_t[s.t_s]) for s in states if s.t_s in by_t]
    assert len(twins) > 100
    assert all(a.lat_deg == b.lat_deg and a.lon_deg == b.lon_deg and a.height_m == b.height_m
               and np.array_equal(a.cov, b.cov) for a, b in twins)


def test_bad_gnss_at_start_waits_with_reason(flight_data):
    params, data = flight_data
    p = Pipeline(params, InitConfig(max_sigma_h_m=2.0))
    imu, _ = next(epochs(data))
    p.imu(imu)
    p.gnss(GnssFix(imu.t_s, 47.0, -99.0, 1250.0, np.array([0.0, 20.0, math.nan]),
                   sigma_h_m=25.0, fix_type=3))
    assert p.filter is None
    assert "sigma" in p.status and "waiting" in p.status
    p.gnss(GnssFix(imu.t_s, 47.0, -99.0, 1250.0, fix_type=1))
    assert p.filter is None and "fix type 1" in p.status


def test_start_from_course_without_attitude(flight_data):
    params, data = flight_data
    p = Pipeline(params, InitConfig(mode="gnss"))
    feed(p, data, attitude=False)
    assert p.status == "navigating" and p.started_how == "gnss+course"


def test_static_alignment_needs_rest_and_heading():
    params = NavParams()
    p = Pipeline(params, InitConfig(mode="static", static_s=1.0, heading_deg=30.0))
    lat = math.radians(47.0)
    from companion.nav import earth

    f_body = -earth.gravity_ned_mps2(lat, 500.0)
    rng = np.random.default_rng(0)
    for k in range(1, 201):
        t = k * 0.01
        p.imu(ImuSample(t, f_body + rng.normal(0, 0.01, 3), rng.normal(0, 1e-4, 3), 0.01))
        if k % 20 == 0:
            p.gnss(GnssFix(t, 47.0, 8.0, 500.0, np.zeros(3), sigma_h_m=3.0, fix_type=3))
    assert p.started_how == "static"
    nav = p.state()
    assert abs(math.degrees(nav.euler_rad[2]) - 30.0) < 0.5
    assert abs(nav.euler_rad[0]) < 0.01 and abs(nav.euler_rad[1]) < 0.01


def test_gnss_held_until_imu_reaches_it(flight_data):
    params, data = flight_data
    p = Pipeline(params, InitConfig())
    items = list(epochs(data))
    for k, (imu, due) in enumerate(items[:300]):
        p.attitude(imu.t_s, data.traj.euler_rad[k])
        p.imu(imu)
        for item in due:
            p.gnss(item)
    assert p.filter is not None
    fix = data.gnss.fixes[20]
    early = replace(fix, t_s=p.t_s + 0.05)  # ahead of the IMU: held, not fused now
    before = p.counters["gnss_accepted"]
    p.gnss(early)
    assert p.counters["gnss_accepted"] == before
    imu = items[300][0]
    p.imu(replace(imu, t_s=p.t_s + 0.06, dt_s=0.06))
    assert p.counters["gnss_accepted"] + sum(
        v for k, v in p.counters.items() if k.startswith("gnss_rejected")) == before + 1


def test_reset_counts_and_restarts(flight_data):
    params, data = flight_data
    p = Pipeline(params, InitConfig())
    feed(p, data)
    assert p.reset_counter == 0
    p.reset("autopilot_reboot")
    assert p.filter is None and p.reset_counter == 1
    assert "reset: autopilot_reboot" in p.status
    feed(p, data)
    assert p.status == "navigating"


def test_gps_raw_int_velocity_without_vertical_is_fused(flight_data):
    """What the link delivers (vertical velocity NaN) must still aid the horizontal velocity."""
    params, data = flight_data
    results = {}
    for nan_vd in (False, True):
        p = Pipeline(params, InitConfig())
        errs = []
        truth = Truth(data.traj)
        for k, (imu, items) in enumerate(epochs(data)):
            if k % 10 == 0:
                p.attitude(imu.t_s, data.traj.euler_rad[k])
            p.imu(imu)
            for item in items:
                if nan_vd:
                    vel = item.vel_ned_mps.copy()
                    vel[2] = math.nan
                    item = replace(item, vel_ned_mps=vel)
                p.gnss(item)
            if k % 50 == 0 and p.filter is not None:
                s = p.state()
                errs.append(truth.velocity_error_mps(s.t_s, s.vel_ned_mps))
        results[nan_vd] = float(np.sqrt(np.nanmean(np.square(errs))))
    assert results[True] < 2.0 * results[False] + 0.05, results


def test_gnss_returns_after_a_long_spoof_once_vision_vouches_for_it():
    """A 30 s step spoof: the integrity monitor's memory of the step keeps GNSS out long after
    it ended, unless the service's direct GNSS-vs-vision check unblocks it (then a consistent
    run of fixes re-admits it within seconds)."""
    params = NavParams()
    flight = Flight((Straight(80.0),), lat_deg=47.02, lon_deg=-99.15, height_m=1250.0,
                    heading_deg=90.0, speed_mps=20.0)
    jump = sensors.GnssJump(20.0, 50.0, (60.0, 0.0, 0.0))
    gnss = sensors.GnssConfig.from_params(params, jumps=(jump,), report_sigmas=True)
    data = simulate(Scenario(flight=flight, imu_rate_hz=100.0, gnss=gnss, optical=None), params,
                    np.random.default_rng(8))
    statuses = {}
    for vouch in (False, True):
        pipeline = Pipeline(params, InitConfig())
        seen = []
        for imu, items in epochs(data):
            if vouch and imu.t_s == pytest.approx(21.0, abs=0.005):
                pipeline.block_gnss("gnss_vs_vision")
            if vouch and imu.t_s == pytest.approx(51.0, abs=0.005):
                pipeline.unblock_gnss("gnss_vs_vision")
            pipeline.imu(imu)
            for item in items:
                if isinstance(item, GnssFix):
                    pipeline.gnss(item)
            seen.append((imu.t_s, pipeline.gnss_status))
        statuses[vouch] = seen
        assert pipeline.filter.integrity.flags == 1
    after = lambda seen, t0: {s for t, s in seen if t > t0}  # noqa: E731
    assert after(statuses[False], 55.0) == {"spoof_suspected"}
    assert after(statuses[True], 55.0) <= {"good", "degraded"}


def test_a_diverged_filter_is_reported_until_it_restarts(flight_data):
    """The pipeline drops a filter whose sigma exceeds the bound; health says "diverged" (not
    "initialising") until the filter has started again."""
    from companion.service.config import HealthConfig
    from companion.service.health import HealthMonitor

    params, data = flight_data
    p = Pipeline(params, InitConfig(), PipelineOptions(diverged_sigma_m=1e-3))
    feed(p, data)  # every state() call finds sigma above 1 mm and drops the filter
    assert p.counters["reset_diverged"] > 0
    health = HealthMonitor(HealthConfig(), 10.0, False)
    verdict = lambda: health.assess(0.0, "good", p.state(), -math.inf,  # noqa: E731
                                    diverged=p.reset_reason == "diverged")
    assert p.filter is None and p.reset_reason == "diverged"
    assert verdict().filter == "diverged"
    p.options = replace(p.options, diverged_sigma_m=1000.0)
    feed(p, data)
    assert p.status == "navigating" and p.reset_reason == ""
    assert verdict().filter == "ok"


def test_autopilot_attitude_is_fused_at_its_interval(flight_data):
    """feed() gives ATTITUDE at 10 Hz; nav.attitude_interval_s = 0.2 fuses every second one."""
    params, data = flight_data
    pipe = Pipeline(params, InitConfig())
    feed(pipe, data)
    n = pipe.counters["attitude_accepted"]
    assert n == pipe.filter.counters["attitude_accepted"]
    assert 0.4 * data.traj.t_s[-1] / params.attitude_interval_s < n
    assert n <= data.traj.t_s[-1] / params.attitude_interval_s + 1
    off = Pipeline(replace(params, attitude_aiding="off"), InitConfig())
    feed(off, data)
    assert "attitude_accepted" not in off.counters and off.status == "navigating"


def test_a_wandering_ins_attitude_is_pulled_back_not_refused(flight_data):
    """The INS tilt knocked 10 deg off (a decimated IMU that lost the attitude): the autopilot's
    attitude is refused by the gate a few times, then the INS attitude variance is opened and it
    is fused, so the tilt comes back instead of staying wrong (refused for good, it stays
    several degrees off after 5 s)."""
    params, data = flight_data
    pipe = Pipeline(params, InitConfig())
    k_knock = None
    for k, (imu, items) in enumerate(epochs(data)):
        pipe.attitude(imu.t_s, data.traj.euler_rad[k])
        pipe.imu(imu)
        for item in items:
            if isinstance(item, GnssFix):
                pipe.gnss(item)
        if k_knock is None and pipe.filter is not None and imu.t_s > 20.0:
            ins = pipe.filter.ins
            ins.q = [float(v) for v in quat_mult(rotvec_to_quat(np.array([0.17, 0.0, 0.0])),
                                                 np.array(ins.q))]
            k_knock = k
        if k_knock is not None and k == k_knock + 500:  # 5 s later
            break
    assert pipe.counters["attitude_inflated"] >= 1
    roll_err = pipe.filter.state().euler_rad[0] - data.traj.euler_rad[k][0]
    assert abs(roll_err) < math.radians(2.0)


def _feed_8hz_at_rest(pipe: Pipeline) -> Pipeline:
    """10 s of an 8 Hz IMU at rest with ATTITUDE, and GNSS at 4 Hz."""
    for k in range(80):
        t = k / 8.0
        pipe.imu(ImuSample(t, np.array([0.0, 0.0, -9.81]), np.zeros(3), 0.125))
        pipe.attitude(t, np.zeros(3))
        if k % 2 == 0:
            pipe.gnss(GnssFix(t, 47.0, 8.0, 500.0, np.zeros(3), 1.0, 2.0, 0.2))
    return pipe


def test_imu_below_the_strapdown_rate_is_not_integrated():
    """An 8 Hz IMU (the auterion fmuv3 ULog) with good GNSS: no start, and the status says why."""
    params = NavParams()
    pipe = _feed_8hz_at_rest(Pipeline(params, InitConfig(mode="gnss")))
    assert pipe.filter is None
    assert "IMU at 8.0 Hz is below nav.strapdown_min_rate_hz = 20 Hz" in pipe.status
    ok = _feed_8hz_at_rest(Pipeline(replace(params, strapdown_min_rate_hz=5.0),
                                    InitConfig(mode="gnss")))
    assert ok.filter is not None
