"""A recorded simulated flight replays to bit-identical estimates."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from companion.core.initializer import InitConfig
from companion.core.pipeline import Pipeline, PipelineOptions, replay
from companion.recorder.format import RecordType, same_state
from companion.recorder.meta import pipeline_meta
from companion.recorder.recorder import Recorder
from companion.replay.reader import RecordingReader, is_recording
from companion.replay.recording import (
    check_replay,
    pipeline_events,
    pipeline_from_meta,
    recorded_states,
    replay_recording,
)
from companion.sim.run import epochs
from companion.types import GnssFix, VisionFix


def fly(data, params, cfg, diverged_sigma_m=1000.0, reboot_at_s=None, reposition_at_s=None):
    """Drive a pipeline as the service does (20 Hz outputs), recording; live states back."""
    recorder = Recorder(cfg)
    pipeline = Pipeline(params, InitConfig(), PipelineOptions(
        record=True, diverged_sigma_m=diverged_sigma_m), events=recorder.event_sink())
    assert recorder.start(pipeline_meta(pipeline))
    live, unblock_at_s = [], None
    for k, (imu, items) in enumerate(epochs(data)):
        if k % 10 == 0:
            pipeline.attitude(imu.t_s, data.traj.euler_rad[k])
        pipeline.imu(imu)
        if k % 5 == 0:
            state = pipeline.state()
            if state is not None:
                recorder.record_state(state)
                live.append(state)
        for item in items:
            if isinstance(item, GnssFix):
                pipeline.gnss(item)
            elif isinstance(item, VisionFix):
                pipeline.vision(item)
        if reposition_at_s is not None and imu.t_s >= reposition_at_s:  # service decisions
            pipeline.reposition(np.array([12.0, -7.5]), np.diag([9.0, 9.0]), "vision")
            pipeline.block_gnss("vision_disagrees")
            unblock_at_s, reposition_at_s = imu.t_s + 5.0, None
        if unblock_at_s is not None and imu.t_s >= unblock_at_s:
            pipeline.unblock_gnss("vision_agrees")
            unblock_at_s = None
        if reboot_at_s is not None and imu.t_s >= reboot_at_s:
            pipeline.reset("autopilot_reboot")
            reboot_at_s = None
    recorder.stop()
    assert recorder.counters["dropped"] == 0
    return recorder.session_dir, pipeline, live


@pytest.fixture(scope="module")
def recording(flight_data, tmp_path_factory):
    params, data = flight_data
    from companion.recorder.config import RecorderConfig

    cfg = RecorderConfig(directory=str(tmp_path_factory.mktemp("rec")), segment_mb=1.0,
                         budget_mb=16.0, min_free_mb=0.0, state_rate_hz=10.0)
    session, pipeline, live = fly(data, params, cfg, reboot_at_s=25.0, reposition_at_s=15.0)
    return session, pipeline, live


def test_replay_reproduces_recorded_estimates_bit_for_bit(recording):
    session, pipeline, live = recording
    assert is_recording(session)
    assert pipeline.counters["vision_accepted"] > 10 and pipeline.reset_counter == 2
    assert pipeline.counters["reposition_vision"] == 1
    recorded = recorded_states(session)
    assert len(recorded) > 300
    live_by_t = {s.t_s: s for s in live}
    assert all(same_state(r, live_by_t[r.t_s]) for r in recorded)  # stored without loss
    replayed = replay_recording(session)
    assert len(replayed) == len(recorded)
    assert all(same_state(a, b) for a, b in zip(replayed, recorded, strict=True))
    check = check_replay(session)
    assert check.exact and check.states == len(recorded) and check.damage.clean


def test_replay_with_other_settings_differs_and_check_says_so(recording):
    session, _, _ = recording
    meta = RecordingReader(session).meta()
    assert meta["pipeline"]["options"]["use_vision"] is True
    no_vision = pipeline_from_meta(meta)
    no_vision.options = replace(no_vision.options, use_vision=False)
    other = replay_recording(session, no_vision)
    recorded = recorded_states(session)
    assert len(other) > 0 and not all(
        same_state(a, b) for a, b in zip(other, recorded, strict=False))


def test_events_feed_the_pipelines_own_replay(recording, flight_data):
    session, _, _ = recording
    params, _ = flight_data
    events = list(pipeline_events(session))
    kinds = {e.kind for e in events}
    assert kinds == {"imu", "gnss", "attitude", "vision", "reset", "reposition", "block_gnss",
                     "unblock_gnss"}
    states = list(replay(events, Pipeline(params, InitConfig()), every_s=1.0))
    assert len(states) > 30


def test_divergence_resets_made_by_state_replay_exactly(flight_data, small_cfg):
    params, data = flight_data
    _, _, dry = fly(data, params, replace(small_cfg, directory=small_cfg.directory + "-dry"))
    s1, s2 = (math.hypot(math.sqrt(s.cov[0, 0]), math.sqrt(s.cov[1, 1])) for s in dry[:2])
    assert s2 > s1  # the covariance grows before the first update after the start ...
    # ... so a threshold between the two makes Pipeline.state() reset the filter at times
    session, pipeline, _ = fly(data, params, small_cfg, diverged_sigma_m=0.5 * (s1 + s2))
    assert pipeline.counters["reset_diverged"] >= 1  # Pipeline.state() reset the filter
    resets = [r.payload.payload for r in RecordingReader(session).records((RecordType.EV_RESET,))]
    assert resets.count("diverged") == pipeline.counters["reset_diverged"]
    check = check_replay(session)
    assert check.exact, check


def test_damaged_recording_replays_up_to_the_damage(recording, tmp_path):
    session, _, _ = recording
    copy = tmp_path / session.name
    copy.mkdir()
    segs = RecordingReader(session).segments
    for _, seg in segs:
        (copy / seg.name).write_bytes(seg.read_bytes())
    last = copy / segs[-1][1].name
    last.write_bytes(last.read_bytes()[:-100])
    check = check_replay(copy)
    assert check.damage.truncated_segments == 1
    assert check.exact  # the states that remain still match


def test_recording_as_log_data_for_the_replay_cli(recording):
    from companion.replay.compare import compare, summarize
    from companion.replay.estimates import Estimates
    from companion.replay.recording_log import read_recording_log

    session, _, _ = recording
    data = read_recording_log(session)
    assert data.format == "recording" and not data.issues
    assert len(data.imu) > 1 and len(data.gnss) > 0
    assert len(data.imu) > 3000 and len(data.gnss) > 100 and len(data.attitude) > 300
    assert data.meta["events"]["vision"] > 10
    states = replay_recording(session)
    s = summarize(compare(Estimates.from_states(states), data.reference))
    assert s["epochs"] == len(states) and s["h_rms_m"] == 0.0 and s["vel_rms_mps"] == 0.0


def test_meta_of_an_older_version_still_builds_a_pipeline(recording):
    """Recordings made with the line-of-sight adapter carry ``ground_height_m`` in their
    pipeline options; it is ignored, the rest still configures the pipeline."""
    session, _, _ = recording
    meta = RecordingReader(session).meta()
    meta["pipeline"]["options"] = {**meta["pipeline"]["options"], "ground_height_m": 500.0}
    pipeline = pipeline_from_meta(meta)
    assert pipeline.options.use_vision is True and not hasattr(pipeline.options,
                                                               "ground_height_m")


def _copy(session, tmp_path, change) -> tuple:
    """A copy of the recording with ``change(bytearray)`` applied to every segment."""
    copy = tmp_path / session.name
    copy.mkdir()
    for _, seg in RecordingReader(session).segments:
        blob = bytearray(seg.read_bytes())
        change(blob)
        (copy / seg.name).write_bytes(bytes(blob))
    return copy, len(RecordingReader(session).segments)


def test_zeroed_segment_headers_are_read_past_and_counted(recording, tmp_path):
    from companion.recorder.format import HEADER

    session, _, _ = recording
    copy, n = _copy(session, tmp_path, lambda b: b.__setitem__(slice(0, HEADER.size),
                                                               bytes(HEADER.size)))
    assert is_recording(copy) and is_recording(copy / "000000.crec")
    reader = RecordingReader(copy)
    assert len(list(reader)) == len(list(RecordingReader(session)))
    assert reader.damage.damaged_headers == n and reader.damage.bad_segments == 0
    assert "damaged segment header" in reader.damage.summary()
    check = check_replay(copy)
    assert check.exact and check.states > 100


def test_one_bit_in_every_meta_keeps_the_data_and_says_why(recording, tmp_path):
    from companion.recorder.format import HEADER, RECORD_HEAD
    from companion.replay.recording_log import read_recording_log
    from companion.replay.runner import replay_recorded

    session, _, _ = recording
    at = HEADER.size + RECORD_HEAD.size + 10  # inside the META payload, which starts each one
    copy, _ = _copy(session, tmp_path, lambda b: b.__setitem__(at, b[at] ^ 0x04))
    data = read_recording_log(copy)
    assert len(data.imu) > 3000 and len(data.gnss) > 100
    assert any("no readable META record" in i.what for i in data.issues)
    result = replay_recorded(str(copy), data)
    assert len(result.estimates) > 100
    assert any("replayed with the default configuration" in i.what for i in data.issues)

