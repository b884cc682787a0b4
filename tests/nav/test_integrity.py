"""GNSS integrity: per-part gating, the way back after an INS upset, correlated errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.nav.filter import NavFilter
from companion.nav.integrity import GnssIntegrity
from companion.nav.params import NavParams
from companion.nav.rotations import quat_mult, rotvec_to_quat

GNSS_EVERY = 20  # 5 Hz GNSS with the 100 Hz test IMU
DV_EAST_MPS = 1.0  # an INS velocity error outside its covariance


def _start(flight, params: NavParams | None = None) -> NavFilter:
    f = NavFilter(params or NavParams())
    llh, vel = flight.truth_at(0.0)
    f.initialize(0.0, llh[0], llh[1], llh[2], vel, flight.q_nb)
    return f


def _fly(f: NavFilter, flight, k0: int, k1: int, rng, statuses: list[str] | None = None,
         **gnss_kw) -> None:
    for k in range(k0, k1):
        imu = flight.imu[k]
        assert f.predict(imu)
        if (k + 1) % GNSS_EVERY == 0:
            f.update_gnss(flight.gnss(imu.t_s, rng, f.params, **gnss_kw))
            if statuses is not None:
                statuses.append(f.integrity.status)


def _horizontal_error_m(f: NavFilter, flight) -> float:
    from companion.nav.earth import geodetic_offset_ned_m

    s = f.state()
    llh, _ = flight.truth_at(s.t_s)
    d = geodetic_offset_ned_m(math.radians(s.lat_deg), math.radians(s.lon_deg), s.height_m,
                              tuple(llh))
    return float(np.hypot(d[0], d[1]))


def test_velocity_glitch_leaves_the_position_fused(flight_120s) -> None:
    rng = np.random.default_rng(21)
    f = _start(flight_120s)
    _fly(f, flight_120s, 0, 3000, rng)
    res = f.update_gnss(flight_120s.gnss(f.t, rng, f.params,
                                         vel_offset_mps=np.array([0.0, 3.0, 0.0])))
    assert res.accepted and res.reason == "gnss_vel_gate" and res.dof == 3
    assert res.part("gnss_pos").accepted and not res.part("gnss_vel").accepted
    assert res.part("gnss_vel").nis > 1000.0
    assert f.counters["gnss_vel_gate"] == 1 and f.counters["gnss_pos_accepted"] > 100


def test_horizontal_velocity_without_vertical_is_fused(flight_120s) -> None:
    """GPS_RAW_INT-like fixes carry no vertical velocity: north and east are still fused."""
    rng = np.random.default_rng(23)
    f = _start(flight_120s)
    _fly(f, flight_120s, 0, 1000, rng)
    fix = flight_120s.gnss(f.t, rng, f.params)
    fix.vel_ned_mps = np.array([fix.vel_ned_mps[0], fix.vel_ned_mps[1], math.nan])
    res = f.update_gnss(fix)
    assert res.reason == "" and res.part("gnss_vel").dof == 2 and res.dof == 5


@pytest.mark.parametrize("gnss_error_states", [False, True])
def test_way_back_after_an_unmodelled_tilt_upset(flight_120s, gnss_error_states) -> None:
    """A 1.8 deg pitch error the INS did not sense (outside P) drives the velocity innovation
    out of its gate gradually: the onset is within the disturbance allowance D0, so after the
    flag GNSS comes back with P inflated and the error returns to metres. With GNSS error
    states only the INS block is inflated, so the fixes still correct the INS."""
    rng = np.random.default_rng(22)
    f = _start(flight_120s, NavParams(gnss_error_states=gnss_error_states,
                                      gnss_error_tau_s=60.0))
    _fly(f, flight_120s, 0, 3000, rng)
    f.ins.q = [float(v) for v in quat_mult(rotvec_to_quat(np.array([0.0, math.radians(1.8),
                                                                      0.0])),
                                           np.array(f.ins.q))]
    statuses: list[str] = []
    _fly(f, flight_120s, 3000, 6000, rng, statuses)
    assert f.integrity.flags >= 1 and f.integrity.episode == "drift"
    assert f.counters["gnss_readmitted_inflated"] >= 1
    assert statuses[-1] != "spoof_suspected" and statuses[-50:].count("spoof_suspected") == 0
    assert _horizontal_error_m(f, flight_120s) < 5.0


def test_drift_episode_with_vision_support_is_not_readmitted() -> None:
    """An independent fix fused during a gradual episode backs the INS: the strict rule holds."""
    p = NavParams()
    outcomes = []
    for support in (False, True):
        mon = GnssIntegrity(p)
        for k in range(10):
            mon.assess(0.2 * k, [(2.0, 3), (3.0, 3)], 1.0, [(2.0, 3), (3.0, 3)])
        t = 2.0
        for k in range(30):  # velocity out of its gate against P, inside it against P + D0
            t += 0.2
            mon.assess(t, [(2.0, 3), (60.0 + k, 3)], 1.0, [(2.0, 3), (10.0, 3)])
            if support:
                mon.note_independent_fix()
        outcomes.append((mon.flags, mon.readmissions, mon.episode))
    assert outcomes[0][0] >= 1 and outcomes[0][1] >= 1 and outcomes[0][2] == "drift"
    assert outcomes[1][0] == 1 and outcomes[1][1] == 0


def test_step_onset_is_classified_as_step() -> None:
    mon = GnssIntegrity(NavParams())
    for k in range(5):
        mon.assess(0.2 * k, [(400.0, 3), (400.0, 3)], 1.0, [(300.0, 3), (300.0, 3)])
    assert mon.suspected and mon.episode == "step"
    for k in range(5, 60):  # consistent against P + D0 but the step is remembered
        mon.assess(0.2 * k, [(2.0, 3), (3.0, 3)], 1.0, [(2.0, 3), (3.0, 3)])
    assert mon.readmissions == 1  # the short glitch clears by the strict rule...
    mon2 = GnssIntegrity(NavParams())
    for k in range(60):  # ...a continuing step stays out
        mon2.assess(0.2 * k, [(400.0, 3), (400.0, 3)], 1.0, [(300.0, 3), (300.0, 3)])
    assert mon2.suspected and mon2.readmissions == 0


def test_correlated_gnss_errors_widen_the_windowed_test() -> None:
    """Ten 1 Hz epochs each inside their gates but with twice the mean NIS trip the white-noise
    windowed test; with the 5 s correlation time declared, the scaled chi-square does not."""
    flags = []
    for tau in (0.0, 5.0):
        mon = GnssIntegrity(NavParams(gnss_error_tau_s=tau))
        for k in range(12):
            mon.assess(float(k), [(12.0, 3), (1.0, 3)], 1.0, [(12.0, 3), (1.0, 3)])
        flags.append(mon.flags)
    assert flags == [1, 0]


def test_independent_confirmation_ends_a_long_step_suspicion() -> None:
    """After a long spoof the summed NIS remembers the step for tens of minutes; a direct
    GNSS-vs-vision agreement lets a consistent run re-admit GNSS, and only while suspected."""
    readmitted_at = []
    for confirm in (False, True):
        mon = GnssIntegrity(NavParams())
        mon.confirm_independent()  # not suspected: nothing to confirm
        assert mon.confirmations == 0
        t = 0.0
        for _ in range(300):  # a minute of step-spoofed epochs
            t += 0.2
            mon.assess(t, [(400.0, 3), (400.0, 3)], 1.0, [(300.0, 3), (300.0, 3)])
        assert mon.suspected and mon.episode == "step"
        if confirm:
            mon.confirm_independent()
        at = None
        for k in range(600):  # two minutes of consistent epochs
            t += 0.2
            if mon.assess(t, [(2.0, 3), (3.0, 3)], 1.0, [(2.0, 3), (3.0, 3)]) and at is None:
                at = k
        readmitted_at.append(at)
        assert mon.confirmations == int(confirm)
    assert readmitted_at[0] is None  # memory alone: still out after two minutes
    assert readmitted_at[1] == NavParams().integrity_recover_epochs - 1


@pytest.mark.parametrize("confirm", [False, True])
def test_a_map_confirmation_readmits_gnss_an_overconfident_ins_disagrees_with(
        flight_120s, confirm: bool) -> None:
    """ArduCopter SITL (docs/sitl.md, runs 2 and 4): after a long spoof the map-held INS was 5 m
    from the true fixes but 0.7 m/s off their velocity with a stated 0.25 m/s, so the velocity
    gate refused every fix for good and the landing was flown on the free INS. Once the
    GNSS-vs-map check confirms GNSS, the INS's disagreement is the INS's error: GNSS comes back
    with P inflated and the error returns to metres; without the confirmation it stays out."""
    rng = np.random.default_rng(24)
    f = _start(flight_120s)
    _fly(f, flight_120s, 0, 2000, rng)
    _fly(f, flight_120s, 2000, 2300, rng, offset_ned_m=np.array([30.0, 0.0, 0.0]))
    assert f.integrity.suspected and f.integrity.episode == "step"
    _fly(f, flight_120s, 2300, 2600, rng)  # the spoof is over, the check not yet agreed
    assert f.integrity.suspected
    f.ins.v = [f.ins.v[0], f.ins.v[1] + DV_EAST_MPS, f.ins.v[2]]  # P unchanged: overconfident
    if confirm:
        f.confirm_gnss()
    statuses: list[str] = []
    _fly(f, flight_120s, 2600, 4000, rng, statuses)
    if confirm:
        assert f.counters["gnss_readmitted_inflated"] == 1
        assert statuses[-50:].count("spoof_suspected") == 0
        assert _horizontal_error_m(f, flight_120s) < 3.0
    else:
        assert statuses[-1] == "spoof_suspected" and f.integrity.readmissions == 0
