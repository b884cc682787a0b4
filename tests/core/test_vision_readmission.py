"""Vision fixes an overconfident INS refuses, re-admitted when they agree with one another
(``companion.nav.readmission`` through ``Pipeline.vision``); scattered false matches are not.

The flight: straight and level at 300 m above flat ground, GNSS until 20 s (then jammed), map
fixes of the ground point at 2 Hz from 10 s, delivered 0.15 s late (so a re-admitted fix goes
through the filter's rewind), none from 34 to 45 s. In that gap an upset the IMU model does not
hold (1 s of 3 m/s^2 along the body x axis, at 35 s) leaves the INS 3 m/s and ~28 m off with a
P that knows nothing of it: the gate then refuses the true fixes (issue 11's ArduPlane flight).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from companion.core.initializer import InitConfig
from companion.core.pipeline import Pipeline
from companion.loopback.scoring import Truth
from companion.nav import earth
from companion.nav.params import NavParams
from companion.sim import sensors
from companion.sim.run import Scenario, SensorData, epochs, simulate
from companion.sim.trajectory import Flight, Straight
from companion.types import GnssFix, VisionFix

HEIGHT_M, AGL_M = 700.0, 300.0
UPSET_S = (35.0, 36.0)  # the IMU upset
UPSET_ACCEL_BODY_MPS2 = np.array([3.0, 0.0, 0.0])
VISION_BACK_S = 45.0


@pytest.fixture(scope="module")
def flight() -> tuple[NavParams, SensorData]:
    params = NavParams()
    fl = Flight((Straight(70.0),), lat_deg=47.02, lon_deg=-99.15, height_m=HEIGHT_M,
                heading_deg=60.0, speed_mps=20.0)
    gnss = sensors.GnssConfig.from_params(params, outages=((20.0, 1e9),), report_sigmas=True)
    optical = sensors.OpticalConfig.from_params(params, rate_hz=2.0, pos_sigma_m=3.0,
                                                latency_s=0.15,
                                                outages=((0.0, 10.0), (34.0, VISION_BACK_S)),
                                                ground_height_m=HEIGHT_M - AGL_M)
    data = simulate(Scenario(flight=fl, imu_rate_hz=100.0, gnss=gnss, optical=optical),
                    params, np.random.default_rng(11))
    return params, data


def _false_match(fix: VisionFix, rng: np.random.Generator) -> VisionFix:
    """The fix moved 40-80 m in a random direction: a match on the wrong field."""
    r, a = rng.uniform(40.0, 80.0), rng.uniform(0.0, 2.0 * math.pi)
    lat, lon, _ = earth.offset_geodetic(math.radians(fix.lat_deg), math.radians(fix.lon_deg),
                                        HEIGHT_M, [r * math.cos(a), r * math.sin(a), 0.0])
    return replace(fix, lat_deg=math.degrees(lat), lon_deg=math.degrees(lon))


def _fly(params: NavParams, data: SensorData, upset: bool,
         false: set[int] | None = None, gnss_offset_ned_m: np.ndarray | None = None
         ) -> tuple[Pipeline, list[float]]:
    """The pipeline over the flight; horizontal errors against the truth every 0.5 s from
    ``VISION_BACK_S``. ``false``: indices (0 = the first fix after the gap) of the fixes
    replaced by false matches (seeded)."""
    pipe = Pipeline(params, InitConfig())
    truth = Truth(data.traj)
    rng = np.random.default_rng(5)
    errors: list[float] = []
    n_after = 0
    for k, (imu, items) in enumerate(epochs(data)):
        if upset and UPSET_S[0] <= imu.t_s < UPSET_S[1]:
            imu = replace(imu, accel_mps2=imu.accel_mps2 + UPSET_ACCEL_BODY_MPS2)
        pipe.attitude(imu.t_s, data.traj.euler_rad[k])
        pipe.imu(imu)
        for item in items:
            if isinstance(item, GnssFix):
                if gnss_offset_ned_m is not None:
                    lat, lon, _ = earth.offset_geodetic(math.radians(item.lat_deg),
                                                        math.radians(item.lon_deg),
                                                        item.height_m, gnss_offset_ned_m)
                    item = replace(item, lat_deg=math.degrees(lat), lon_deg=math.degrees(lon))
                pipe.gnss(item)
            elif isinstance(item, VisionFix):
                if item.t_s > VISION_BACK_S:
                    if false is not None and n_after in false:
                        item = _false_match(item, rng)
                    n_after += 1
                pipe.vision(item)
        if imu.t_s > VISION_BACK_S and k % 50 == 0 and pipe.filter is not None:
            s = pipe.state()
            errors.append(truth.horizontal_error_m(s.t_s, s.lat_deg, s.lon_deg))
    return pipe, errors


def test_consistent_refused_fixes_readmit_vision_after_an_overconfident_ins(flight):
    """Without the rule (``vision_readmit_fixes = 0``, the old behaviour) the INS refuses every
    true fix after the gap and ends far off; with it five agreeing refusals open its position
    and velocity variance, the fix is fused and the solution is back on the map."""
    params, data = flight
    off, off_err = _fly(replace(params, vision_readmit_fixes=0), data, upset=True)
    assert off.counters["vision_rejected_vision_gate"] > 30
    assert off_err[-1] > 30.0, off_err
    pipe, err = _fly(params, data, upset=True)
    assert pipe.counters["vision_inflated"] == 1
    assert pipe.filter.counters["vision_inflated"] == 1
    assert pipe.counters["vision_rejected_vision_gate"] == params.vision_readmit_fixes - 1
    assert max(err[len(err) // 2:]) < 5.0, err  # the last 13 s


def test_scattered_false_matches_stay_refused(flight):
    """For 15 s after the gap every fix is a false match 40-80 m off in a random direction
    (seeded): they disagree with one another as much as with the INS, so the INS is never
    opened for them, the solution stays within its own coasting error, and the true fixes
    after them are fused as before."""
    params, data = flight
    pipe, err = _fly(params, data, upset=False, false=set(range(30)))
    assert pipe.counters["vision_rejected_vision_gate"] == 30
    assert pipe.counters["vision_inflated"] == 0
    assert max(err) < 10.0, err


def test_a_false_match_among_the_refusals_is_left_out(flight):
    """The second refused fix is a false match: the median leaves it out and the INS is still
    re-admitted, one fix later."""
    params, data = flight
    pipe, err = _fly(params, data, upset=True, false={1})
    assert pipe.counters["vision_inflated"] == 1
    assert pipe.counters["vision_rejected_vision_gate"] == params.vision_readmit_fixes
    assert max(err[len(err) // 2:]) < 5.0, err


def test_a_followed_gnss_keeps_vision_refused(flight):
    """GNSS 40 m off from its first fix (a spoofer the filter started on): the true fixes
    disagree with a solution GNSS holds; the INS is not coasting, so the rule stays out of it
    (GNSS against vision is the service's check, ``companion.service.crosscheck``). Once GNSS
    is jammed (20 s) the INS coasts and the same fixes re-admit vision, once."""
    params, data = flight
    pipe = Pipeline(params, InitConfig())
    first_inflation_s = math.nan
    for k, (imu, items) in enumerate(epochs(data)):
        pipe.attitude(imu.t_s, data.traj.euler_rad[k])
        pipe.imu(imu)
        for item in items:
            if isinstance(item, GnssFix):
                lat, lon, _ = earth.offset_geodetic(math.radians(item.lat_deg),
                                                    math.radians(item.lon_deg), item.height_m,
                                                    [40.0, 0.0, 0.0])
                pipe.gnss(replace(item, lat_deg=math.degrees(lat), lon_deg=math.degrees(lon)))
            elif isinstance(item, VisionFix):
                pipe.vision(item)
                if pipe.counters["vision_inflated"] and math.isnan(first_inflation_s):
                    first_inflation_s = item.t_s
    assert pipe.counters["vision_rejected_vision_gate"] >= 20  # 10-20 s, GNSS fused
    assert pipe.counters["vision_inflated"] == 1
    assert first_inflation_s > 20.0
