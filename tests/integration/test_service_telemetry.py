"""The service with telemetry and the recorder on, end to end: the loopback flight (simulated
autopilot over real UDP on 127.0.0.1) publishing to a real Mosquitto that a test kills and
restarts, a SIGKILLed ``companion sim`` whose Last Will the broker delivers, and a recorded
flight that replays to the very estimates it flew."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from companion.loopback.flight import MAP_DIR, SIM_IMAGE_DIR, LoopbackPlan, fly_loopback
from companion.replay.recording import check_replay
from companion.telemetry.config import MqttConfig

pytestmark = pytest.mark.timeout(90)

REPO = Path(__file__).resolve().parents[2]
OUTPUT_PERIOD_S = 1.0 / 20.0  # the default output.rate_hz


def mqtt(url: str, vehicle: str) -> MqttConfig:
    # a connect that meets the broker mid-restart can hang until its timeout: 1 s, not the 5 s
    # default, keeps the reconnection inside these few seconds of flight (a clean-clone CI run
    # once ended the outage flight still "Operation timed out", reconnects 0)
    return MqttConfig.from_dict({"url": url, "vehicle": vehicle, "backoff_min_s": 0.05,
                                 "backoff_max_s": 0.4, "keepalive_s": 5,
                                 "connect_timeout_s": 1.0})


@pytest.mark.skipif(not (MAP_DIR.is_dir() and SIM_IMAGE_DIR.is_dir()),
                    reason="shipped maps missing")
def test_loopback_publishes_schema_valid_telemetry(broker, collector):
    plan = LoopbackPlan(duration_s=16.0, speedup=4.0, camera=True, denied=False, spoof=False,
                        camera_prerender=True)
    run = fly_loopback(plan, None, mqtt=mqtt(broker.url, "loop1"))
    assert collector.wait_for(lambda: "offline" in collector.of("status"), 5.0)
    invalid = [(n, v, e) for _, n, v, e in collector.messages if e]
    assert not invalid, invalid[:3]
    names = {n for _, n, _, _ in collector.messages}
    assert {"state", "fix", "health", "events", "status"} <= names
    kinds = [e["kind"] for e in collector.of("events")]
    assert kinds[0] == "started" and kinds[-1] == "stopping", kinds
    assert collector.of("status")[0] == "online"
    states = collector.of("state")
    assert all(s["vehicle"] == "loop1" for s in states)
    # every state the 5 Hz limit let through arrived (some 20 Hz outputs are delivered in
    # bursts on the loop, so the limiter keeps somewhat fewer than a quarter)
    stats = run.service.telemetry.stats
    assert len(states) == stats.enqueued["state"] == stats.published["state"]
    assert 0.7 * len(run.observed.states) / 4 <= len(states) <= len(run.observed.states) / 4 + 2
    fixes = collector.of("fix")
    assert len(fixes) == len(run.observed.fixes) > 0
    assert run.service.telemetry.stats.reconnects == 0


def test_broker_outage_does_not_touch_navigation(broker, collector):
    plan = LoopbackPlan(duration_s=32.0, speedup=4.0, camera=False, denied=False, spoof=False,
                        seed=3)
    outage: dict[str, float] = {}

    def kill_then_restart() -> None:
        time.sleep(2.0)
        outage["down"] = time.monotonic()
        broker.kill()
        time.sleep(1.5)
        # Both clients can reconnect while start() still polls the port, so "after the restart"
        # means after this instant, not after start() returned.
        outage["restart"] = time.monotonic()
        broker.start()
        outage["up"] = time.monotonic()

    chaos = threading.Thread(target=kill_then_restart, daemon=True)
    chaos.start()
    run = fly_loopback(plan, None, mqtt=mqtt(broker.url, "loop2"))
    chaos.join(10.0)
    assert "up" in outage, "the broker was not restarted during the flight"
    vpe_t = np.array([v.recv_t_s for v in run.autopilot.state.vpe])
    gaps = np.diff(vpe_t)
    worst = int(gaps.argmax())
    # A connect that blocked the loop would stall the output for the connect timeout (seconds of
    # wall time). The ~0.1 s wall hiccups this test used to see under pytest were full garbage
    # collections walking pytest's many live objects; the service now freezes what exists at its
    # start (gc.freeze), and the bound keeps a margin for a loaded CI machine.
    assert len(vpe_t) > 300 and gaps.max() < 10 * OUTPUT_PERIOD_S, (
        f"VPE gap {gaps[worst]:.3f} s at sim t={vpe_t[worst] - vpe_t[0]:.2f} s; outage {outage}")
    # output decimated on IMU time: one state per period over the whole flight, outage or not
    t = np.array([s.t_s for s in run.observed.states])
    expected = (t[-1] - t[0]) / OUTPUT_PERIOD_S + 1
    assert abs(len(t) - expected) <= 2, (len(t), expected)
    assert run.result["vpe_received"] >= 0.98 * run.result["vpe_sent"]
    stats = run.service.telemetry.stats
    assert stats.reconnects >= 1
    after = [m for m in collector.messages if m[0] > outage["restart"]]
    assert [m for m in after if m[1] == "state"], "no state published after the broker came back"
    assert "online" in [v for _, n, v, _ in after if n == "status"]


def test_last_will_offline_when_killed(broker, collector):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "companion", "sim", "--duration", "60", "--no-camera",
         "--mqtt", broker.url], cwd=REPO, env=env, stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL)
    try:
        assert collector.wait_for(lambda: "online" in collector.of("status"), 30.0)
        assert collector.wait_for(lambda: len(collector.of("state")) > 3, 10.0)
        proc.send_signal(signal.SIGKILL)
        proc.wait(5.0)
        assert collector.wait_for(lambda: collector.of("status")[-1] == "offline", 10.0)
        assert "stopping" not in [e["kind"] for e in collector.of("events")]  # no clean exit
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5.0)


@pytest.mark.skipif(not (MAP_DIR.is_dir() and SIM_IMAGE_DIR.is_dir()),
                    reason="shipped maps missing")
def test_recorded_loopback_replays_exactly(tmp_path):
    """With vision fixes fused between IMU samples and the spoofing monitor acting."""
    plan = LoopbackPlan(duration_s=14.0, speedup=1.0, camera=True, denied=False, spoof=True,
                        spoof_start_s=7.0, seed=4, camera_prerender=True)
    run = fly_loopback(plan, None, record_dir=str(tmp_path))
    assert run.result["vision_fixes_accepted"] > 5
    recorder = run.service.recorder
    assert recorder is not None and recorder.session_dir is not None
    assert recorder.counters["dropped"] == 0
    check = check_replay(recorder.session_dir)
    assert check.states > 50
    assert check.exact, (check.first_mismatch_t_s, check.max_horizontal_diff_m)
    # the in-memory copy for the loopback's second pass is kept alongside the recording
    assert len(run.service.pipeline.events) > 1000


def test_recorder_failure_is_an_event_not_a_fault(tmp_path, broker, collector):
    """A recording folder that cannot be made: one ``recording_stopped`` event, and the flight
    navigates and outputs as without a recorder."""
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("")
    plan = LoopbackPlan(duration_s=8.0, speedup=4.0, camera=False, denied=False, spoof=False)
    run = fly_loopback(plan, None, mqtt=mqtt(broker.url, "loop3"),
                       record_dir=str(blocker / "recordings"))
    assert run.service.recorder.status.startswith("stopped: ")
    assert collector.wait_for(lambda: "offline" in collector.of("status"), 5.0)
    stopped = [e for e in collector.of("events") if e["kind"] == "recording_stopped"]
    assert len(stopped) == 1 and stopped[0]["severity"] == "warning"
    assert run.result["vpe_received"] > 100 and run.result["pos_rms_m"] < 10.0


def test_source_switch_is_published(broker, collector):
    """GNSS denied, then back: the EKF source set goes to vision and back, each an event."""
    plan = LoopbackPlan(duration_s=32.0, speedup=6.0, camera=False, denied=True, spoof=False,
                        ekf_source_switch=True, seed=5)
    run = fly_loopback(plan, None, mqtt=mqtt(broker.url, "loop4"))
    assert collector.wait_for(lambda: "offline" in collector.of("status"), 5.0)
    switched = [e for e in collector.of("events") if e["kind"] == "source_switched"]
    sets = [e["detail"]["source_set"] for e in switched]
    assert 2 in sets and sets[-1] == 1, switched
    assert all(e["severity"] == "warning" for e in switched)
    # while the autopilot ran on our position, its attitude was kept out of the filter
    assert run.service.counters["attitude_withheld_autopilot_on_us"] > 0
