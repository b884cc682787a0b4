"""Time mapping, reboot detection and the stream request state machine (pure logic)."""

from __future__ import annotations

import numpy as np
import pytest

from companion.mavlink._pymavlink import mavlink
from companion.mavlink.decode import Rejected
from companion.mavlink.reboot import RebootDetector, RebootRules
from companion.mavlink.streams import MSG_IDS, StreamPlan
from companion.mavlink.timesync import TimeMapper, TimeSync


def test_min_rtt_sample_wins():
    rng = np.random.default_rng(3)
    sync = TimeSync(window=16)
    offset = 123.456  # autopilot boot clock - companion clock
    for k in range(16):
        t_send = 10.0 + k
        up, down = rng.uniform(0.001, 0.050, 2)  # asymmetric delays
        if k == 7:
            up = down = 0.0005
        tc1 = t_send + up + offset
        sync.add_exchange(t_send, tc1, t_send + up + down)
    assert sync.best().offset_s == pytest.approx(offset, abs=1e-9)
    assert sync.add_exchange(0.0, 1.0, 2.0) is None  # RTT 2 s: unusable
    assert sync.rejected == 1


def test_mapper_uses_arrival_bound_then_timesync_and_never_the_future():
    m = TimeMapper()
    assert m.to_companion(5.0, arrival_s=100.0) == 100.0  # nothing known yet
    for k in range(10):  # messages stamped at boot 5+k, arriving 95+k plus 2..11 ms
        m.observe(5.0 + k, 100.0 + k + 0.002 + 0.001 * k)
    assert m.offset_s() == pytest.approx(-95.002)
    assert not m.synced
    m.timesync.add_exchange(200.0, 200.0005 - 90.0, 200.001)  # offset -90 s, RTT 1 ms
    assert m.synced
    assert m.offset_s() == pytest.approx(-90.0)
    assert m.to_companion(20.0, arrival_s=200.0) == pytest.approx(110.0)
    assert m.to_companion(500.0, arrival_s=200.0) == 200.0  # clamp: not after arrival


def test_skewed_autopilot_clock_is_followed():
    m = TimeMapper()
    rng = np.random.default_rng(5)
    skew = 0.10  # autopilot clock 10 % fast, as SITL's can be
    for k in range(16):
        t_send = 50.0 + k
        up, down = rng.uniform(0.0005, 0.010, 2)
        tc1 = (t_send + up) * (1 + skew) - 40.0
        assert not m.observe_sync(t_send, tc1, t_send + up + down)
    t_now = 66.0
    true_boot = t_now * (1 + skew) - 40.0
    assert m.to_companion(true_boot, arrival_s=t_now + 0.01) == pytest.approx(t_now, abs=0.01)


def test_reboot_detected_from_timesync_even_when_new_uptime_is_longer():
    m = TimeMapper(reboot_threshold_s=1.0)
    for k in range(5):  # up 2..6 s
        assert not m.observe_sync(100.0 + k, 2.0 + k + 0.0005, 100.001 + k)
    # rebooted at companion 106, answering at 110 with 4 s uptime (> nothing went back)
    assert m.observe_sync(110.0, 4.0005, 110.001)
    assert m.offset_s() == pytest.approx(4.0 - 110.0, abs=1e-3)


def test_timesync_fall_back_within_the_hold_off_keeps_the_mapping():
    m = TimeMapper(reboot_threshold_s=1.0)
    for k in range(5):
        m.observe_sync(100.0 + k, 2.0 + k + 0.0005, 100.001 + k)
    before = m.offset_s()
    assert not m.observe_sync(110.0, 4.0005, 110.001, reboot_allowed=lambda: False)
    assert m.offset_s() == before


def test_reboot_needs_a_consistent_low_timeline_with_a_heartbeat():
    d = RebootDetector(RebootRules(threshold_s=1.0, samples=5, confirm_s=0.5, holdoff_s=5.0))
    for t in np.arange(0.0, 30.0, 0.1):
        assert not d.observe(t, t + 50.0)
    assert not d.observe(29.2, 80.0)  # a late message, within the threshold
    d.heartbeat(80.0)
    # low stamps interleaved with the old timeline: never a reboot however many arrive
    for k in range(100):
        with pytest.raises(Rejected, match="boot_time_low"):
            d.observe(0.3 + 0.01 * k, 80.0 + 0.01 * k)
        assert not d.observe(30.0 + 0.01 * k, 80.0 + 0.01 * k)
    # ahead of the timeline faster than time passes: refused, the timeline kept
    with pytest.raises(Rejected, match="boot_time_jump"):
        d.observe(1000.0, 81.1)
    assert d.latest_boot_s == pytest.approx(30.99)
    # the old timeline stops, a new one runs: a reboot after 5 stamps over 0.5 s and a
    # HEARTBEAT among them
    stamps = [(5.0 + 0.1 * k, 82.0 + 0.1 * k) for k in range(10)]
    verdicts = []
    for k, (boot, arrival) in enumerate(stamps):
        if k == 7:
            d.heartbeat(arrival)
        try:
            verdicts.append(d.observe(boot, arrival))
        except Rejected as exc:
            verdicts.append(exc.reason)
    assert verdicts == ["boot_time_low"] * 7 + [True, False, False]
    # another one at once is held off
    for k in range(8):
        d.heartbeat(83.0 + 0.1 * k)
        with pytest.raises(Rejected, match=r"boot_time_low|reboot_held_off"):
            d.observe(0.1 + 0.1 * k, 83.0 + 0.1 * k)
    with pytest.raises(Rejected, match="reboot_held_off"):
        d.observe(0.9, 83.9)


def test_stream_plan_px4_fallback_and_restart():
    plan = StreamPlan(imu_rate_hz=200, gnss_rate_hz=5, attitude_rate_hz=10)
    assert plan.due(0.0) == (MSG_IDS["RAW_IMU"], 5000)
    assert plan.due(0.1) is None  # one request at a time
    assert plan.on_ack(mavlink.MAV_RESULT_FAILED) == "RAW_IMU"
    assert plan.imu_requested == "HIGHRES_IMU"
    sent = []
    t = 0.2
    while (due := plan.due(t)) is not None:
        sent.append(due)
        plan.on_ack(mavlink.MAV_RESULT_ACCEPTED)
        t += 0.01
    assert (MSG_IDS["HIGHRES_IMU"], 5000) in sent
    assert (MSG_IDS["GPS_RAW_INT"], 200_000) in sent
    assert plan.status["HIGHRES_IMU"].state == "accepted"
    plan.restart()
    assert plan.due(5.0) == (MSG_IDS["RAW_IMU"], 5000)


def test_stream_plan_halves_a_denied_imu_rate_down_to_the_floor():
    """ArduPlane's 50 Hz loop DENIES RAW_IMU at 200, 100 and 50 Hz and sends it at 25 Hz."""
    plan = StreamPlan(imu_rate_hz=200, imu_min_rate_hz=20)
    asked = []
    for _ in range(3):
        asked.append(plan.due(len(asked)))
        assert plan.on_ack(mavlink.MAV_RESULT_DENIED) == "RAW_IMU"
    assert plan.due(5.0) == (MSG_IDS["RAW_IMU"], 40_000)
    plan.on_ack(mavlink.MAV_RESULT_ACCEPTED)
    assert asked == [(MSG_IDS["RAW_IMU"], 5000), (MSG_IDS["RAW_IMU"], 10_000),
                     (MSG_IDS["RAW_IMU"], 20_000)]
    assert plan.status["RAW_IMU"].state == "accepted" and plan.imu_requested == "RAW_IMU"
    # below the floor the next candidate is asked for, at the full rate
    plan = StreamPlan(imu_rate_hz=30, imu_min_rate_hz=20)
    plan.due(0.0)
    plan.on_ack(mavlink.MAV_RESULT_DENIED)
    assert plan.imu_requested == "HIGHRES_IMU"
    assert plan.status["HIGHRES_IMU"].rate_hz == 30


def test_stream_plan_gives_up_after_timeouts_and_all_imu_refused():
    plan = StreamPlan(ack_timeout_s=1.0, max_attempts=2, imu_candidates=("SCALED_IMU",))
    assert plan.due(0.0)[0] == MSG_IDS["SCALED_IMU"]
    assert plan.due(1.5)[0] == MSG_IDS["SCALED_IMU"]  # retry
    assert plan.due(3.0)[0] == MSG_IDS["GPS_RAW_INT"]  # gave up on the IMU
    assert plan.status["SCALED_IMU"].state == "no_ack"
    plan.restart()
    plan.due(10.0)
    plan.on_ack(mavlink.MAV_RESULT_UNSUPPORTED)
    assert plan.imu_requested is None
    with pytest.raises(ValueError):
        StreamPlan(imu_candidates=("BOGUS",))


def test_arrival_bound_is_the_window_maximum():
    """The O(1) running maximum equals max() over the last ``window`` bounds, sample by sample."""
    import random
    from collections import deque

    from companion.mavlink.timesync import ArrivalSync

    rng = random.Random(3)
    sync, last = ArrivalSync(window=20), deque(maxlen=20)
    for _ in range(3000):
        boot_s, arrival_s = rng.uniform(0.0, 100.0), rng.uniform(0.0, 100.0)
        sync.add(boot_s, arrival_s)
        last.append(boot_s - arrival_s)
        assert sync.offset_s() == max(last)
    sync.reset()
    assert sync.offset_s() is None
