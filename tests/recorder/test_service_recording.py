"""The real service over UDP against the simulated autopilot, recorded and replayed.

The service records through its own wiring (``[recorder] enabled``): pipeline events, the
link's raw bytes, output states and frames. A stand-in matcher in the vision thread makes
fixes arrive at unpredictable places, as real ones do.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import replace

import numpy as np
import pytest

from companion.loopback.autopilot import ScaledClock, SimAutopilot, StationarySource
from companion.loopback.flight import free_udp_port
from companion.recorder.config import RecorderConfig
from companion.recorder.format import RecordType, same_floats, same_state
from companion.recorder.recorder import Recorder
from companion.replay.reader import RecordingReader
from companion.replay.recording import (
    check_replay,
    decode_raw,
    decode_raw_records,
    recorded_states,
    replay_raw,
)
from companion.service.camera import ScheduledFrameSource
from companion.service.config import ServiceConfig
from companion.service.service import Service, ServiceObserver
from companion.types import GnssFix, ImuSample, NavState, VisionFix

NAV_OUTPUTS = 60  # outputs (20 Hz) after the start: 3 s of navigation


def _matcher(frame, prior: NavState) -> VisionFix:
    """A stand-in scene matcher: a fix 0.5 m north of the prior (in the vision thread, so the
    fixes reach the loop at unpredictable places between IMU samples, as real ones do)."""
    return VisionFix(frame.t_s, True, prior.lat_deg + 4.5e-6, prior.lon_deg,
                     heading_rad=float(prior.euler_rad[2]), cov_neh=np.diag([4.0, 4.0, 1e-3]),
                     quality=1.0, inliers=50)


class _CountingObserver(ServiceObserver):
    def __init__(self) -> None:
        self.outputs = 0

    def output(self, state, sent: bool) -> None:
        self.outputs += 1


async def _fly(directory: str) -> tuple[Service, Recorder]:
    port = free_udp_port()
    base = ServiceConfig()
    cfg = replace(base, link=replace(base.link, connect=f"udpin:127.0.0.1:{port}"),
                  logging=replace(base.logging, status_s=1e9),
                  recorder=RecorderConfig(enabled=True, directory=directory, segment_mb=4.0,
                                          budget_mb=64.0, min_free_mb=0.0, state_rate_hz=20.0))
    clock = ScaledClock(speedup=2.0)
    observer = _CountingObserver()
    frames = [(1.0 + 0.2 * k, np.zeros((8, 8), np.uint8)) for k in range(200)]  # 5 fps
    service = Service(cfg, clock=clock, observer=observer,
                      frame_source=ScheduledFrameSource(frames, clock), matcher=_matcher)
    recorder = service.recorder
    task = asyncio.create_task(service.run())
    await asyncio.sleep(0.2)
    autopilot = SimAutopilot(StationarySource(seed=5, imu_rate_hz=200.0), "ardupilot",
                             f"udpout:127.0.0.1:{port}", clock=clock).start()
    deadline = time.monotonic() + 30.0  # liveness bound only
    try:
        while observer.outputs < NAV_OUTPUTS and not task.done():
            assert time.monotonic() < deadline, service.summary()
            await asyncio.sleep(0.05)
    finally:
        service.request_stop()
        await task
        autopilot.stop()
    return service, recorder


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    directory = str(tmp_path_factory.mktemp("svc"))
    service, recorder = asyncio.run(_fly(directory))
    return service, recorder


def test_service_recording_replays_exactly(flown):
    service, recorder = flown
    assert service.link.counters["queue_drops"] == 0 and recorder.counters["dropped"] == 0
    assert service.pipeline.counters["vision_accepted"] >= 5  # vision fixes interleaved
    check = check_replay(recorder.session_dir)
    assert check.states >= NAV_OUTPUTS - 1 and check.exact, check
    assert check.damage.clean


def test_raw_mavlink_decodes_to_the_recorded_pipeline_inputs(flown):
    _, recorder = flown
    reader = RecordingReader(recorder.session_dir)
    rx = list(reader.records((RecordType.MAV_RX,)))
    tx = list(reader.records((RecordType.MAV_TX,)))
    assert len(rx) > 500 and any(r.payload.data for r in tx)
    recorded = [r.payload for r in reader.records((RecordType.EV_IMU, RecordType.EV_GNSS))]
    decoded = [item for _, item in decode_raw(recorder.session_dir)  # [link] from META
               if isinstance(item, ImuSample | GnssFix)]
    # the pipeline saw a prefix of what the link decoded (the link kept decoding until closed)
    assert len(recorded) > 600 and len(decoded) >= len(recorded)
    for ev, item in zip(recorded, decoded, strict=False):
        assert ev.kind == ("imu" if isinstance(item, ImuSample) else "gnss")
        fields = ("t_s", "accel_mps2", "gyro_radps", "dt_s") if ev.kind == "imu" else (
            "t_s", "lat_deg", "lon_deg", "height_m", "vel_ned_mps", "sigma_h_m")
        for f in fields:
            assert same_floats(getattr(ev.payload, f), getattr(item, f)), (ev, item, f)


def test_raw_path_needs_our_recorded_timesync_requests(flown):
    """Negative control: without the MAV_TX records the TIMESYNC replies are not believed,
    the time mapping falls back to arrival times and the IMU stamps differ."""
    service, recorder = flown
    assert service.link.mapper.timesync.latest() is not None  # the live link used TIMESYNC
    items = decode_raw_records((rec.payload for rec in RecordingReader(
        recorder.session_dir).records((RecordType.MAV_RX,))), service.cfg.link)
    rx_only = [item.t_s for _, item in items if isinstance(item, ImuSample)]
    recorded = [r.payload.payload.t_s for r in RecordingReader(recorder.session_dir).records(
        (RecordType.EV_IMU,))]
    assert rx_only[:len(recorded)] != recorded


def test_replay_from_raw_bytes_is_exact_too(flown):
    service, recorder = flown
    recorded = recorded_states(recorder.session_dir)
    raw = replay_raw(recorder.session_dir, options=service.cfg.link)  # the same
    assert len(raw) == len(recorded)
    # vision fixes and resets put back where the live pipeline got them: identical
    assert all(same_state(a, b) for a, b in zip(raw, recorded, strict=True))
