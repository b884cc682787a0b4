"""Frame sources stamp at capture; the vision worker drops stale frames and survives a matcher
that fails; the cross-check raises only on consistent disagreement."""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from companion.service.camera import (
    CaptureThread,
    DirectorySource,
    MonotonicClock,
    ScheduledFrameSource,
    open_source,
)
from companion.service.crosscheck import Disagreement, VisionCrossCheck, fix_offset
from companion.service.vision_worker import StateHistory, VisionWorker
from companion.types import Frame, NavState, VisionFix


def state(t_s: float = 0.0, sigma_m: float = 2.0) -> NavState:
    cov = np.eye(15) * 1e-4
    cov[0, 0] = cov[1, 1] = sigma_m**2
    return NavState(t_s, 47.0, -99.0, 1250.0, np.zeros(3), np.array([1.0, 0, 0, 0]),
                    np.zeros(3), np.zeros(3), np.zeros(3), cov)


def test_directory_source_replays_capture_times(tmp_path):
    for stamp in (10.0, 10.1, 10.25):
        cv2.imwrite(str(tmp_path / f"{stamp:.3f}.png"), np.full((8, 8, 3), 100, np.uint8))
    (tmp_path / "notes.png").write_bytes(b"not an image named by time")
    clock = MonotonicClock()
    src = open_source(f"dir:{tmp_path}", clock)
    assert isinstance(src, DirectorySource)
    frames = [src.read() for _ in range(3)]
    assert src.read() is None
    gaps = np.diff([f.t_s for f in frames])
    assert np.allclose(gaps, [0.1, 0.15], atol=1e-9)
    assert all(f.image.shape == (8, 8, 3) for f in frames)


def test_open_source_none_and_bad_device():
    clock = MonotonicClock()
    assert open_source("none", clock) is None
    try:
        open_source("/no/such/video.mp4", clock)
    except ValueError as exc:
        assert "camera.source" in str(exc)
    else:
        raise AssertionError("a missing video must be a clear error")


class _Clock:
    speedup = 1.0

    def __init__(self) -> None:
        self.t = 100.0

    def now(self) -> float:
        return self.t


def test_worker_drops_stale_and_survives_matcher_errors():
    clock = _Clock()
    calls = []

    def matcher(frame: Frame, prior: NavState) -> VisionFix:
        calls.append(frame.t_s)
        if frame.t_s == 99.9:
            raise RuntimeError("matcher bug")
        return VisionFix(t_s=frame.t_s, ok=True, lat_deg=47.0, lon_deg=-99.0,
                         cov_neh=np.eye(3))

    delivered: list[VisionFix] = []
    priors: list[NavState] = []
    capture = CaptureThread(ScheduledFrameSource([], clock), 10.0, clock)

    def deliver(fix: VisionFix, prior: NavState) -> None:
        delivered.append(fix)
        priors.append(prior)

    history = StateHistory(5.0)
    for t_s in np.arange(99.0, 100.001, 0.05):
        history.add(state(float(t_s)))
    worker = VisionWorker(capture, matcher, history, deliver, clock, 0.5)
    img = np.zeros((4, 4, 3), np.uint8)
    assert worker.process(Frame(99.0, img)) is None  # 1 s old: dropped before matching
    assert worker.counters["dropped_stale"] == 1 and not calls
    fix = worker.process(Frame(99.9, img))
    assert fix is not None and not fix.ok and fix.reason.startswith("error:")
    assert worker.process(Frame(99.95, img)).ok
    assert [f.ok for f in delivered] == [False, True]
    assert [p.t_s for p in priors] == pytest.approx([99.9, 99.95])  # the matcher's own


def test_worker_waits_for_a_prior_that_lags_the_camera():
    """Navigation behind the camera (a loaded CPU): the frame waits for its prior rather than
    being dropped, and its age counts from the navigation's newest state, not the clock."""
    clock = _Clock()
    history = StateHistory(5.0)
    history.add(state(97.0))  # navigation 3 s behind the clock and the camera
    matched: list[float] = []

    def matcher(frame: Frame, prior: NavState) -> VisionFix:
        matched.append(prior.t_s)
        return VisionFix(t_s=frame.t_s, ok=False, reason="test")

    capture = CaptureThread(ScheduledFrameSource([], clock), 10.0, clock)
    worker = VisionWorker(capture, matcher, history, lambda f, p: None, clock, 0.5)
    catch_up = threading.Timer(0.2, lambda: history.add(state(99.0)))
    catch_up.start()
    assert worker.process(Frame(99.0, np.zeros((4, 4, 3), np.uint8))) is not None
    catch_up.join()
    assert matched == [99.0] and worker.counters["prior_late"] == 1
    assert worker.process(Frame(98.4, np.zeros((4, 4, 3), np.uint8))) is None  # 0.6 s behind
    assert worker.counters["dropped_stale"] == 1
    assert worker.process(Frame(math.nan, np.zeros((4, 4, 3), np.uint8))) is None  # not a hang
    assert worker.counters["dropped_bad_stamp"] == 1
    clock.t = 110.0  # navigation stopped: a newer frame is given up after the history horizon
    assert worker.process(Frame(104.0, np.zeros((4, 4, 3), np.uint8))) is None
    assert worker.counters["dropped_no_prior"] == 1


def test_a_waiting_frame_is_woken_by_the_state_it_waits_for():
    """The vision thread sleeps on the history, not in a poll: the state it needs wakes it."""
    history = StateHistory(5.0)
    history.add(state(97.0))
    woken: list[bool] = []
    waiter = threading.Thread(target=lambda: woken.append(history.wait_for(99.0, 30.0)))
    waiter.start()
    history.add(state(98.0))  # not yet the one it waits for
    time.sleep(0.05)
    assert waiter.is_alive()
    history.add(state(99.0))
    waiter.join(timeout=10.0)  # 30 s if nothing woke it
    assert not waiter.is_alive() and woken == [True]
    assert not history.wait_for(100.0, 0.01)  # none that new: the timeout says so


def test_scheduled_frames_released_at_capture_time():
    clock = MonotonicClock()
    t0 = clock.now()
    stamps = [t0 + 0.2, t0 + 0.5]
    src = ScheduledFrameSource([(t, np.zeros((2, 2, 3), np.uint8)) for t in stamps], clock)
    capture = CaptureThread(src, 100.0, clock)
    capture.start()
    got = []
    deadline = time.monotonic() + 3.0
    while not capture.ended and time.monotonic() < deadline:
        f = capture.take(0.05)
        if f is not None:
            got.append((f, clock.now()))
    capture.stop()
    assert capture.frames == 2
    assert len(got) + capture.overwritten == 2  # a frame nobody took in time is replaced
    for f, seen in got:
        assert f.t_s in stamps and seen >= f.t_s  # stamped at capture, never released early


def test_crosscheck_needs_consistent_disagreement():
    check = VisionCrossCheck(window=3, max_spread_m=10.0)
    far = [Disagreement(t, np.array([40.0 + t, 5.0]), np.eye(2) * 16.0, 80.0) for t in range(2)]
    near = Disagreement(2.0, np.array([1.0, 1.0]), np.eye(2), 0.5)
    assert check.add(far[0]) is None and check.add(far[1]) is None
    assert check.add(near) is None  # one agreeing fix clears the run
    scattered = [np.array([40.0, 0.0]), np.array([-40.0, 0.0]), np.array([0.0, 40.0])]
    for i, off in enumerate(scattered):
        assert check.add(Disagreement(float(i), off, np.eye(2) * 16.0, 80.0)) is None
    alarms = [check.add(Disagreement(float(i), np.array([40.0 + i, 5.0]), np.eye(2) * 16.0,
                                     80.0)) for i in range(3)]
    assert alarms[-1] is not None and check.alarms == 1


def test_fix_offset_in_metres():
    prior = state(sigma_m=3.0)
    fix = VisionFix(t_s=0.0, ok=True, lat_deg=47.0 + 30.0 / 111_200.0, lon_deg=-99.0,
                    cov_neh=np.eye(3) * 4.0)
    d = fix_offset(fix, prior)
    assert abs(d.offset_ne_m[0] - 30.0) < 0.2 and abs(d.offset_ne_m[1]) < 1e-6
    assert abs(d.d2 - 30.0**2 / 13.0) < 1.0
    assert fix_offset(VisionFix(t_s=0.0, ok=False, reason="weak"), prior) is None


def test_service_matcher_hands_the_filter_a_ground_point_it_agrees_with():
    """``build_matcher`` on the shipped map and sim camera: the fix carries the flat ground's
    height and the matcher's line of sight, and a filter at the true pose (banked 8 deg, so the
    camera position and the ground point are 100 m apart) sees it with a small innovation."""
    import math
    from dataclasses import replace

    from companion.nav.filter import NavFilter
    from companion.nav.params import NavParams
    from companion.nav.rotations import euler_to_quat
    from companion.service.config import ServiceConfig
    from companion.service.vision_worker import build_matcher
    from companion.sim.camera import Photometric, render_view
    from companion.vision.camera import load_calibration
    from companion.vision.mapstore import MapStore

    root = Path(__file__).resolve().parents[2]
    cfg = ServiceConfig()
    cfg = replace(cfg, vision=replace(cfg.vision, map=str(root / "maps" / "naip2020"),
                                      ground_height_m=500.0),
                  camera=replace(cfg.camera, calibration=str(root / "maps" /
                                                              "sim_camera_640x480.yaml")))
    match = build_matcher(cfg)
    lat, lon = MapStore.open(cfg.vision.map).pixel_to_latlon(430.0, 330.0)
    euler = np.radians([8.0, -1.0, 75.0])
    image = render_view(MapStore.open(root / "maps" / "sim" / "naip2017"),
                        load_calibration(cfg.camera.calibration), lat, lon, 800.0, *euler,
                        Photometric(), np.random.default_rng(3))
    nav = NavFilter(NavParams())
    nav.initialize(20.0, math.radians(lat), math.radians(lon), 1300.0, np.zeros(3),
                   euler_to_quat(*euler))
    fix = match(Frame(20.0, image), nav.state())
    assert fix.ok, fix.reason
    assert fix.ground_height_m == 500.0 and fix.los_ned_m[2] == pytest.approx(800.0)
    assert np.hypot(*fix.los_ned_m[:2]) > 100.0
    result = nav.update_vision(fix)
    assert result.accepted and np.hypot(*result.innovation[:2]) < 5.0


def test_gnss_vision_check_flags_a_ramp_not_noise():
    from companion.service.crosscheck import GnssVisionCheck
    from companion.types import GnssFix

    rng = np.random.default_rng(5)
    m_per_deg = 111_200.0

    def run(rate_mps: float, map_sigma_m: float = 0.0, map_offset_m: float = 0.0,
            gnss_sigma_m: float = 3.0) -> list:
        check = GnssVisionCheck(window=10, map_sigma_m=map_sigma_m)
        verdicts = []
        for k in range(60):
            t = k * 0.5
            offset = rate_mps * t  # GNSS pulled north at rate_mps
            g = GnssFix(t, 47.0 + (offset + rng.normal(0, gnss_sigma_m)) / m_per_deg, -99.0,
                        1250.0, np.array([0.0, 0.0, np.nan]), sigma_h_m=gnss_sigma_m)
            check.add_gnss(g)
            v = VisionFix(t_s=t + 0.05, ok=True,
                          lat_deg=47.0 + (map_offset_m + rng.normal(0, 2.0)) / m_per_deg,
                          lon_deg=-99.0, cov_neh=np.diag([4.0, 4.0, 1e-4]))
            verdicts.append(check.add_vision(v))
        return verdicts

    def first_flag_s(verdicts: list) -> float:
        return next(i for i, v in enumerate(verdicts) if v) * 0.5

    clean = run(0.0)
    assert clean[:9] == [None] * 9 and not any(v for v in clean[9:])
    assert first_flag_s(run(1.0)) <= 15.0  # 1 m/s seen within 15 s by GNSS-vs-map alone
    # the map 5 m off the receiver's frame (2 sigma of NAIP's statement), the receiver claiming
    # 0.1 m as SITL's does: a spoofer to a check that averages the map's error away, not to one
    # that knows every fix shares it; the ramp is still caught, about 10 m off
    assert any(run(0.0, map_offset_m=5.0, gnss_sigma_m=0.1))
    assert not any(run(0.0, map_sigma_m=2.45, map_offset_m=5.0, gnss_sigma_m=0.1))
    assert first_flag_s(run(1.0, map_sigma_m=2.45)) <= 20.0


def test_attitude_term_follows_the_line_of_sight():
    """J P_att Jᵀ against a finite difference of the flat-ground intersection: straight down it
    is agl x tilt; in a 35 deg right bank the roll term grows by sec² and the heading error
    moves the fix along the line of sight's horizontal length, which a nadir model misses."""
    from scipy.spatial.transform import Rotation

    from companion.service.vision_worker import attitude_cov_ne_m2

    agl = 400.0

    def ground_ne(los: np.ndarray) -> np.ndarray:
        return los[:2] * agl / los[2]

    for bank_deg in (0.0, 35.0):
        los = agl * np.array([0.0, math.tan(math.radians(bank_deg)), 1.0])
        fix = VisionFix(t_s=0.0, ok=True, los_ned_m=los)
        for axis in range(3):
            sigma = math.radians(0.5)
            cov = np.zeros((15, 15))
            cov[6 + axis, 6 + axis] = sigma**2
            prior = NavState(0.0, 47.0, -99.0, 1650.0, np.zeros(3), np.array([1.0, 0, 0, 0]),
                             np.zeros(3), np.zeros(3), np.zeros(3), cov)
            got = attitude_cov_ne_m2(fix, prior, agl)
            phi = np.zeros(3)
            phi[axis] = sigma
            moved = ground_ne(Rotation.from_rotvec(phi).apply(los)) - ground_ne(los)
            np.testing.assert_allclose(np.sqrt(np.diag(got)), np.abs(moved), rtol=0.02, atol=0.05)
        if bank_deg:
            assert math.isclose(math.sqrt(got[0, 0]), agl * math.tan(math.radians(35.0)) * sigma,
                                rel_tol=1e-6)  # the heading term, 2.4 m at 0.5 deg


def test_gnss_vision_check_shares_the_attitude_term_across_its_window():
    """An 8 m offset between GNSS and every fix from one attitude error (3 m 1-sigma): within the
    shared term; the same term averaged over ten fixes as if independent calls it a spoofer."""
    from companion.service.crosscheck import GnssVisionCheck
    from companion.types import GnssFix

    m_per_deg = 111_200.0
    attitude = np.eye(2) * 9.0
    verdicts = {}
    for shared in (True, False):
        check = GnssVisionCheck(window=10)
        for k in range(10):
            t = k * 0.5
            check.add_gnss(GnssFix(t, 47.0 + 8.0 / m_per_deg, -99.0, 1250.0,
                                   np.array([0.0, 0.0, np.nan]), sigma_h_m=0.3))
            own = np.diag([4.0, 4.0, 1e-4])
            if not shared:
                own[:2, :2] += attitude
            verdict = check.add_vision(VisionFix(t_s=t + 0.05, ok=True, lat_deg=47.0,
                                                 lon_deg=-99.0, cov_neh=own),
                                       attitude if shared else None)
        verdicts[shared] = verdict
    assert verdicts == {True: False, False: True}


def test_gnss_vision_check_leaves_out_false_matches():
    """ArduCopter SITL, final main of stop 8: in the descent two frames matched 40-60 m off
    (a 5 m/px map seen from 100 m) while GNSS was true; their weight in the mean of ten read as
    a spoofer (d2 25.8), GNSS was blocked and the vehicle landed 30 m off. The pairs off the
    window's median are left out; a ramp that moves every pair is still caught."""
    from companion.service.crosscheck import GnssVisionCheck
    from companion.types import GnssFix

    rng = np.random.default_rng(8)
    m_per_deg = 111_200.0

    def run(false_north_m: tuple[float, ...], rate_mps: float = 0.0) -> tuple[list, int]:
        check = GnssVisionCheck(window=10, map_sigma_m=2.45)
        verdicts = []
        for k in range(40):
            t = k * 0.5
            check.add_gnss(GnssFix(t, 47.0 + (rate_mps * t + rng.normal(0, 0.3)) / m_per_deg,
                                   -99.0, 1250.0, np.array([0.0, 0.0, np.nan]), sigma_h_m=0.3))
            north = false_north_m[k % len(false_north_m)] if k >= 20 else 0.0
            verdicts.append(check.add_vision(VisionFix(
                t_s=t + 0.05, ok=True, lat_deg=47.0 + (north + rng.normal(0, 2.0)) / m_per_deg,
                lon_deg=-99.0, cov_neh=np.diag([4.0, 4.0, 1e-4]))))
        return verdicts, check.outliers

    # two false matches in every ten frames from 10 s on
    verdicts, outliers = run((0.0,) * 3 + (60.0,) + (0.0,) * 4 + (-45.0,) + (0.0,))
    assert not any(verdicts) and outliers == 2
    verdicts, _ = run((0.0,), rate_mps=1.0)
    assert any(verdicts[:30])  # the 1 m/s ramp, caught within 15 s


def test_gnss_vision_check_does_not_take_the_receivers_word_for_its_sigma():
    """60 m off with a claimed 50 m sigma: judged with at most ``max_sigma_m`` (10 m), so it
    stays inconsistent (trusting the claim gave d2 = 14 < 18.4, a pass)."""
    from companion.service.crosscheck import GnssVisionCheck
    from companion.types import GnssFix

    m_per_deg = 111_200.0
    verdicts = {}
    for cap in (10.0, 1e9):
        check = GnssVisionCheck(window=10, max_sigma_m=cap)
        for k in range(10):
            t = k * 0.5
            check.add_gnss(GnssFix(t, 47.0 + 60.0 / m_per_deg, -99.0, 1250.0,
                                   np.array([0.0, 0.0, np.nan]), sigma_h_m=50.0))
            verdict = check.add_vision(VisionFix(t_s=t + 0.05, ok=True, lat_deg=47.0,
                                                 lon_deg=-99.0, cov_neh=np.diag([9.0, 9.0, 1e-4])))
        verdicts[cap] = verdict
    assert verdicts == {10.0: True, 1e9: False}


class _BurstSource:
    """Ten frames 0.1 s apart, all at once (a camera faster than the configured rate)."""

    def __init__(self) -> None:
        self._stamps = [0.1 * k for k in range(10)]

    def read(self) -> Frame | None:
        return Frame(self._stamps.pop(0), np.zeros((2, 2, 3), np.uint8)) if self._stamps else None

    def close(self) -> None:
        pass


def test_frames_over_the_configured_rate_are_skipped_and_counted():
    capture = CaptureThread(_BurstSource(), 2.0, MonotonicClock())
    capture.start()
    deadline = time.monotonic() + 3.0
    while not capture.ended and time.monotonic() < deadline:
        time.sleep(0.01)
    capture.stop()
    # 2 fps keeps t = 0.0 and 0.5 s (capture-time spacing, not arrival spacing)
    assert capture.ended and capture.frames == 2 and capture.skipped == 8
