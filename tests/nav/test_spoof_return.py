"""A suspicion raised by a transient burst of forged fixes ends once GNSS is back on the INS's
track; a spoofer that keeps its offset is held out however far the INS covariance grows.

The burst is what ``tools/fuzz.py`` does from inside the autopilot's path: good-looking
GPS_RAW_INT fixes hundreds of metres to a kilometre away, with 20 m/s east, interleaved with the
real 5 Hz fixes (unsigned MAVLink cannot tell them apart)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from companion.nav.earth import geodetic_offset_ned_m, offset_geodetic
from companion.nav.evidence import GnssEpoch, SpoofedTrack
from companion.nav.filter import NavFilter
from companion.nav.integrity import SPOOF
from companion.nav.params import NavParams
from companion.sim import sensors
from companion.sim.run import Scenario, epochs, initial_estimate, simulate
from companion.sim.trajectory import Flight, Straight
from companion.types import GnssFix

BURST_S = (30.0, 40.0)
FORGED_HZ = 20.0


@dataclass
class Flown:
    t_s: np.ndarray  # GNSS epochs (real and forged)
    status: list[str]
    pos_fused: np.ndarray  # per GNSS epoch: its position part was fused
    err_t_s: np.ndarray  # 5 Hz
    err_h_m: np.ndarray
    sigma_h_m: np.ndarray
    filt: NavFilter


def _forged(data, rng: np.random.Generator) -> list[GnssFix]:
    """Fixes 100-1000 m from where the flight started, between the real epochs of the burst."""
    lat0, lon0, h0 = (float(data.traj.lat_rad[0]), float(data.traj.lon_rad[0]),
                      float(data.traj.height_m[0]))
    out = []
    for t in np.arange(BURST_S[0] + 0.025, BURST_S[1], 1.0 / FORGED_HZ):
        bearing, dist = rng.uniform(0.0, 2.0 * math.pi), rng.uniform(100.0, 1000.0)
        lat, lon, h = offset_geodetic(lat0, lon0, h0, np.array(
            [dist * math.cos(bearing), dist * math.sin(bearing), 0.0]))
        out.append(GnssFix(float(t), math.degrees(lat), math.degrees(lon), h,
                           np.array([0.0, 20.0, math.nan]), 1.0, 1.5, 0.3, 3, 12))
    return out


def _fly(gnss: sensors.GnssConfig, forged: bool, seed: int = 5) -> Flown:
    params = NavParams()
    flight = Flight((Straight(90.0),), speed_mps=20.0, heading_deg=30.0)
    rng = np.random.default_rng(seed)
    data = simulate(Scenario(flight=flight, imu_rate_hz=100.0, gnss=gnss, optical=None),
                    params, rng)
    if forged:
        data.gnss.fixes = sorted([*data.gnss.fixes, *_forged(data, rng)], key=lambda f: f.t_s)
    traj = data.traj
    f = NavFilter(params)
    f.initialize(float(traj.t_s[0]), *initial_estimate(traj, params, rng))
    t_fix, status, fused, err_t, err_h, sig_h = [], [], [], [], [], []
    for k, (imu, items) in enumerate(epochs(data), start=1):
        f.predict(imu)
        for fix in items:
            part = f.update_gnss(fix).part("gnss_pos")
            fused.append(part is not None and part.accepted)
            t_fix.append(fix.t_s)
            status.append(f.integrity.status)
        if k % 20 == 0:
            s = f.state()
            d = geodetic_offset_ned_m(math.radians(s.lat_deg), math.radians(s.lon_deg),
                                      s.height_m, (traj.lat_rad[k], traj.lon_rad[k],
                                                   traj.height_m[k]))
            err_t.append(imu.t_s)
            err_h.append(float(np.hypot(d[0], d[1])))
            sig_h.append(math.sqrt(s.cov[0, 0] + s.cov[1, 1]))
    return Flown(np.array(t_fix), status, np.array(fused), np.array(err_t), np.array(err_h),
                 np.array(sig_h), f)


@pytest.fixture(scope="module")
def burst() -> Flown:
    return _fly(sensors.GnssConfig.from_params(NavParams(), report_sigmas=True), forged=True)


def test_forged_burst_is_called_spoofing_while_it_lasts(burst: Flown) -> None:
    status = np.array(burst.status)
    during = (burst.t_s > BURST_S[0] + 3.0) & (burst.t_s < BURST_S[1])
    assert (status[during] == SPOOF).all()
    assert burst.filt.integrity.flags == 1
    in_burst = (burst.err_t_s >= BURST_S[0]) & (burst.err_t_s <= BURST_S[1])
    assert burst.err_h_m[in_burst].max() < 10.0  # no forged fix moved the estimate


def test_gnss_is_readmitted_after_the_burst_and_the_estimate_comes_back(burst: Flown) -> None:
    """Was: the clipped NIS of ~200 forged epochs kept GNSS out for the rest of the flight
    (coasting, 'spoof_suspected' to the end). Now: once the receiver has stopped contradicting
    itself for integrity_evidence_s and its fixes sit on the INS's track, off the forged one,
    GNSS is re-admitted (counted), without a re-alignment (the INS is credible)."""
    p = NavParams()
    status = np.array(burst.status)
    back_by = BURST_S[1] + p.integrity_evidence_s + 3.0
    assert SPOOF not in status[burst.t_s > back_by]
    assert burst.filt.integrity.readmissions == 1 and burst.filt.integrity.returns == 1
    assert burst.filt.counters["gnss_readmitted"] == 1
    assert burst.filt.integrity.inconsistencies == 0
    forged = np.round(burst.t_s * 1000.0) % 50 == 25
    assert forged.sum() == 200 and not burst.pos_fused[forged].any()
    late = burst.err_t_s > back_by + 5.0
    assert burst.err_h_m[late].max() < 5.0
    assert (burst.err_h_m < 3.0 * burst.sigma_h_m).mean() > 0.95


def test_a_held_step_spoof_is_not_readmitted_when_the_ins_covariance_covers_it() -> None:
    """A 60 m step held to the end: the step contradicts the receiver's own velocity (the
    evidence that ends a burst's suspicion), then the spoofed fixes are self-consistent and,
    once the coasting covariance has grown, pass their gates; they lie on the spoofed track, so
    GNSS stays out for the 50 s held."""
    jump = sensors.GnssJump(40.0, math.inf, (60.0, 0.0, 0.0))
    held = _fly(sensors.GnssConfig.from_params(NavParams(), report_sigmas=True, jumps=(jump,)),
                forged=False)
    status = np.array(held.status)
    assert (status[held.t_s > 41.0] == SPOOF).all()  # flagged after 5 rejections
    assert held.filt.integrity.readmissions == 0 and held.filt.integrity.inconsistencies == 0
    assert not held.pos_fused[held.t_s >= 40.0].any()
    assert held.sigma_h_m[-1] > 30.0  # by the end 3 sigma covers the 60 m: gates pass


def _epoch(t_s: float, north_m: float, vn_mps: float, sigma_m: float = 5.0,
           contradicted: bool = True) -> GnssEpoch:
    return GnssEpoch(t_s, np.array([north_m, 0.0, 0.0]), np.eye(3) * sigma_m**2,
                     np.array([vn_mps, 0.0]), np.eye(2) * 0.05**2, contradicted)


def test_spoofed_track_follows_a_ramp_and_is_left_by_a_return() -> None:
    """A fix 60 m off with a 1 m/s velocity offset marks the track: 20 s later the spoofer is
    expected 80 m off with the same velocity (on the track); a receiver back at zero is off it;
    with a covariance that covers both, the verdict is "on the track" (GNSS kept out)."""
    track = SpoofedTrack(NavParams())
    assert track.continues(_epoch(0.0, 0.0, 0.0)) is None
    track.note(_epoch(0.0, 60.0, 1.0, contradicted=False), rejected=True)
    assert track.continues(_epoch(1.0, 0.0, 0.0)) is None  # no self-contradiction: no track
    track.note(_epoch(0.0, 60.0, 1.0), rejected=True)
    assert track.continues(_epoch(20.0, 80.0, 1.0, sigma_m=8.0)) is True
    assert track.continues(_epoch(20.0, 1.0, 0.0, sigma_m=8.0)) is False
    assert track.continues(_epoch(20.0, 1.0, 1.0, sigma_m=40.0)) is True
