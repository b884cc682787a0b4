"""End-to-end: the simulated autopilot and the service over real UDP on 127.0.0.1."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from companion.loopback.flight import MAP_DIR, SIM_IMAGE_DIR, LoopbackPlan, fly_loopback
from companion.sim import sensors

pytestmark = pytest.mark.timeout(120)


@pytest.mark.parametrize(("dialect", "imu_message"),
                         [("ardupilot", "RAW_IMU"), ("px4", "HIGHRES_IMU")])
def test_short_flight_both_dialects(dialect, imu_message):
    plan = LoopbackPlan(duration_s=12.0, speedup=6.0, dialect=dialect, camera=False,
                        denied=False, spoof=False, seed=2)
    run = fly_loopback(plan, None)
    r = run.result
    assert r["imu_message"] == imu_message
    assert r["imu_rate_hz"] > 150.0
    assert r["vpe_received"] > 100
    assert r["vpe_received"] <= r["vpe_sent"]
    assert math.isfinite(r["pos_rms_m"]) and r["pos_rms_m"] < 10.0
    assert r["resets"] == 0
    # the autopilot's decoding of every VPE is finite and increasing in time
    usec = [v.usec for v in run.autopilot.state.vpe]
    assert all(b > a for a, b in itertools.pairwise(usec))
    assert all(np.isfinite(v.ned_m).all() for v in run.autopilot.state.vpe)
    # heartbeat reports ACTIVE once navigating
    assert any(state == 4 for _, comp, state in run.autopilot.state.companion_status
               if comp == 197)


@pytest.mark.skipif(not (MAP_DIR.is_dir() and SIM_IMAGE_DIR.is_dir()),
                    reason="shipped maps missing")
def test_short_flight_with_camera():
    plan = LoopbackPlan(duration_s=20.0, speedup=4.0, camera=True, denied=False, spoof=False,
                        camera_prerender=True)
    run = fly_loopback(plan, None)
    worker = run.service.worker
    assert worker is not None
    matched = worker.counters["matched"] + worker.counters["no_fix"]
    assert matched > 0, worker.counters
    # a fix is stamped at capture: its time lies in the flight, before its delivery
    for fix, _ in run.observed.fixes:
        assert 0.0 < fix.t_s - run.t0_s < plan.duration_s
    # the ground point the filter fuses is metres from where the true optical axis meets the
    # ground (the camera fix itself carries the prior's tilt error besides)
    assert worker.counters["matched"] > 5
    assert run.result["vision_ground_point_median_err_m"] < 5.0


@pytest.mark.skipif(not (MAP_DIR.is_dir() and SIM_IMAGE_DIR.is_dir()),
                    reason="shipped maps missing")
def test_a_receiver_claiming_decimetres_is_not_taken_for_a_spoofer_by_the_map():
    """ArduCopter SITL's receiver claims 0.1 m; the map is a few metres off its frame (the 2017
    frames against the 2020 map: 2-3 m). Read as white noise over ten fixes that offset was a
    GNSS-vs-map disagreement: GNSS blocked at a landing, a false match then moved the solution
    55 m. The map's error is shared by every fix (``vision.map_accuracy_m``): no block."""
    plan = LoopbackPlan(duration_s=40.0, speedup=4.0, camera=True, denied=False, spoof=False,
                        camera_prerender=True, gnss_sigma_ned_m=(0.1, 0.1, 0.2), agl_m=200.0,
                        speed_mps=8.0)
    run = fly_loopback(plan, None)
    counters = run.service.pipeline.counters
    assert run.service.worker.counters["matched"] > 20
    assert counters["gnss_block_gnss_vs_vision"] == 0 and counters["reposition_vision"] == 0
    assert run.service.gnss_check.last_d2 < run.service.gnss_check.threshold


def test_gnss_jump_rejected():
    jump = sensors.GnssJump(14.0, 16.0, (50.0, 0.0, 0.0))
    plan = LoopbackPlan(duration_s=24.0, speedup=6.0, camera=False, denied=False, spoof=False,
                        jumps=(jump,), seed=4)
    run = fly_loopback(plan, None)
    assert run.result["gnss_rejected"] >= 5  # the 2 s jump (10 fixes) does not get in
    # the output does not follow the jump
    for v in run.autopilot.state.vpe:
        t = v.usec * 1e-6 - (v.recv_t_s - v.time_boot_s)
        if 14.0 <= t < 17.0:
            assert run.truth.horizontal_error_m(t, v.lat_deg, v.lon_deg) < 20.0


def test_slow_spoofing_ramp_flagged():
    plan = LoopbackPlan(duration_s=36.0, speedup=6.0, camera=False, denied=False, spoof=True,
                        spoof_start_s=20.0, seed=4)
    r = fly_loopback(plan, None).result
    assert r["spoof_false_alarms"] == 0
    assert math.isfinite(r["spoof_detected_s"]) and r["spoof_detected_s"] <= 10.0
