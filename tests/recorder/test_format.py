"""Record stream: every record type round-trips bit for bit; damage is skipped and counted."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.recorder.format import (
    HEADER,
    MAGIC,
    PAYLOAD_ENCODERS,
    FormatError,
    FrameJpeg,
    FrameTime,
    RawMavlink,
    RecordType,
    decode_payload,
    frame_record,
    same_floats,
    same_state,
)
from companion.recorder.recorder import Recorder
from companion.replay.reader import RecordingReader, is_recording
from companion.types import Event, Frame, GnssFix, ImuSample, SpeedSample, VisionFix


def _write_all(cfg, make_state) -> tuple[Recorder, dict]:
    rng = np.random.default_rng(1)
    imu = ImuSample(1.0 / 3.0, rng.normal(size=3), rng.normal(size=3), 0.005)
    gnss = GnssFix(1.25, 47.123456789012, -99.1, 1250.5, np.array([1.0, math.nan, -0.5]),
                   2.5, math.nan, 0.1, 4, 17)
    vision = VisionFix(0.9, True, 47.1, -99.0, 10.5, -3.25, 1.5, np.diag([4.0, 9.0, 1e-4]),
                       0.75, 123, 42.5, "", los_ned_m=np.array([12.5, -3.0, 750.25]),
                       los_body=np.array([0.0, 0.0, 1.0]), ground_height_m=500.125)
    nofix = VisionFix(1.1, False, reason="too_few_inliers")
    yy, xx = np.mgrid[0:48, 0:64]
    image = np.dstack([xx * 4, yy * 5, (xx + yy) * 2]).astype(np.uint8)  # smooth: JPEG-friendly
    state = make_state(2.0)
    rec = Recorder(cfg, clock=lambda: 5.0)
    assert rec.start({"flight": "unit test"})
    sink = rec.event_sink()
    sink.append(Event("imu", imu))
    sink.append(Event("gnss", gnss))
    rec.record_event(Event("attitude", (1.3, np.array([0.1, -0.2, 3.0]))))
    rec.record_event(Event("vision", vision))
    rec.record_event(Event("vision", nofix))
    rec.record_event(Event("reset", "diverged"))
    sink.append(Event("reposition", (np.array([1.5, -2.25]), np.array([[4.0, 0.5], [0.5, 9.0]]),
                                     "vision")))
    sink.append(Event("block_gnss", "vision_disagrees"))
    sink.append(Event("speed", SpeedSample(1.0 / 7.0, -2.125, 0.05)))
    sink.append(Event("future_kind", 42))  # a kind this format does not know: dropped, counted
    rec.record_state(state)
    rec.record_frame(Frame(2.5, image, "down"))
    rec.record_raw(b"\xfd\x09\x00\x00\x00\x01\x01", 2.6, True)
    rec.record_raw(b"\xfd\x01", 2.7, False)
    rec.record_note("takeoff", alt_m=12.5)
    rec.stop()
    return rec, dict(imu=imu, gnss=gnss, vision=vision, nofix=nofix, state=state, image=image)


def test_every_record_type_round_trips(small_cfg, make_state):
    rec, sent = _write_all(small_cfg, make_state)
    assert rec.status == "closed" and rec.counters["dropped"] == 1
    assert rec.counters["dropped_unknown_event_future_kind"] == 1
    reader = RecordingReader(rec.session_dir)
    records = [r for r in reader if not (r.type == RecordType.NOTE
                                         and r.payload["kind"] == "dropped")]
    assert reader.damage.dropped_records == 1  # so a replay knows it is not exact
    types = [r.type for r in records]
    assert types == [RecordType.META, RecordType.EV_IMU, RecordType.EV_GNSS,
                     RecordType.EV_ATTITUDE, RecordType.EV_VISION_LOS, RecordType.EV_VISION_LOS,
                     RecordType.EV_RESET, RecordType.EV_REPOSITION, RecordType.EV_BLOCK_GNSS,
                     RecordType.EV_SPEED, RecordType.NAV_STATE, RecordType.FRAME_TIME,
                     RecordType.FRAME_JPEG, RecordType.MAV_RX, RecordType.MAV_TX,
                     RecordType.NOTE]
    by = dict(zip(types, records, strict=False))
    meta = records[0].payload
    assert meta["flight"] == "unit test" and meta["segment"] == 0
    imu = records[1].payload.payload
    assert records[1].payload.kind == "imu" and records[1].t_rec_s == 5.0
    for k in ("t_s", "accel_mps2", "gyro_radps", "dt_s"):
        assert same_floats(getattr(imu, k), getattr(sent["imu"], k))
    gnss = records[2].payload.payload
    for k in ("t_s", "lat_deg", "lon_deg", "height_m", "vel_ned_mps", "sigma_h_m", "sigma_v_m",
              "sigma_vel_mps"):
        assert same_floats(getattr(gnss, k), getattr(sent["gnss"], k)), k
    assert (gnss.fix_type, gnss.satellites) == (4, 17)
    t_att, euler = records[3].payload.payload
    assert t_att == 1.3 and same_floats(euler, [0.1, -0.2, 3.0])
    for got, want in ((records[4].payload.payload, sent["vision"]),
                      (records[5].payload.payload, sent["nofix"])):
        for k in ("t_s", "ok", "lat_deg", "lon_deg", "north_m", "east_m", "heading_rad",
                  "cov_neh", "quality", "inliers", "ms", "los_ned_m", "los_body",
                  "ground_height_m"):
            assert same_floats(getattr(got, k), getattr(want, k)), k
        assert got.reason == want.reason
    assert records[6].payload == Event("reset", "diverged")
    offset, cov, reason = records[7].payload.payload
    assert records[7].payload.kind == "reposition" and reason == "vision"
    assert same_floats(offset, [1.5, -2.25]) and same_floats(cov, [[4.0, 0.5], [0.5, 9.0]])
    assert records[8].payload == Event("block_gnss", "vision_disagrees")
    speed = records[9].payload
    assert speed.kind == "speed" and speed.payload == SpeedSample(1.0 / 7.0, -2.125, 0.05)
    state = by[RecordType.NAV_STATE].payload
    assert same_state(state, sent["state"]) and state.health == sent["state"].health
    ft = by[RecordType.FRAME_TIME].payload
    assert ft == FrameTime(2.5, "down", 48, 64)
    jpeg = by[RecordType.FRAME_JPEG].payload
    assert isinstance(jpeg, FrameJpeg) and jpeg.t_s == 2.5 and jpeg.camera_id == "down"
    image = jpeg.decode()
    assert image.shape == (48, 64, 3)
    assert np.mean(np.abs(image.astype(float) - sent["image"])) < 3.0  # lossy, not garbage
    assert by[RecordType.MAV_RX].payload == RawMavlink(2.6, True, b"\xfd\x09\x00\x00\x00\x01\x01")
    assert by[RecordType.MAV_TX].payload == RawMavlink(2.7, False, b"\xfd\x01")
    assert records[-1].payload == {"kind": "takeoff", "alt_m": 12.5}
    assert is_recording(rec.session_dir) and is_recording(reader.segments[0][1])


def _one_segment(small_cfg, make_state):
    rec, _ = _write_all(small_cfg, make_state)
    return rec.session_dir, RecordingReader(rec.session_dir).segments[0][1]


def test_truncated_final_record_is_skipped_and_counted(small_cfg, make_state):
    session, seg = _one_segment(small_cfg, make_state)
    whole = len(list(RecordingReader(session)))
    data = seg.read_bytes()
    seg.write_bytes(data[:-7])  # a crash in the middle of the last record
    reader = RecordingReader(session)
    records = list(reader)
    assert len(records) == whole - 1
    assert reader.damage.truncated_segments == 1 and reader.damage.corrupt_records == 0
    assert reader.damage.skipped_bytes > 0 and not reader.damage.clean
    assert "truncated" in reader.damage.summary()


def test_corrupt_record_in_the_middle_is_skipped_and_reading_resumes(small_cfg, make_state):
    session, seg = _one_segment(small_cfg, make_state)
    records = list(RecordingReader(session))
    data = bytearray(seg.read_bytes())
    # flip one byte inside the GNSS record's payload (third record)
    offset = HEADER.size
    for rec in records[:2]:
        offset += len(frame_record(rec.type, rec.t_rec_s, b"")) + _payload_len(data, offset)
    data[offset + 20] ^= 0xFF
    seg.write_bytes(bytes(data))
    reader = RecordingReader(session)
    again = list(reader)
    assert [r.type for r in again] == [r.type for r in records if r.type != RecordType.EV_GNSS]
    assert reader.damage.corrupt_records == 1 and reader.damage.truncated_segments == 0


def _payload_len(data: bytearray, offset: int) -> int:
    return int.from_bytes(data[offset + 3:offset + 7], "little")


def test_unreadable_segments_and_paths(small_cfg, make_state, tmp_path):
    session, _ = _one_segment(small_cfg, make_state)
    bogus = session / "000001.crec"
    bogus.write_bytes(b"not a recording at all")
    reader = RecordingReader(session)
    assert len(list(reader)) > 0 and reader.damage.bad_segments == 1
    with pytest.raises(FileNotFoundError):
        RecordingReader(tmp_path / "nowhere")
    with pytest.raises(FormatError):
        RecordingReader(tmp_path)  # a folder without segments
    with pytest.raises(FormatError, match="latest"):
        RecordingReader(session.parent)  # the recordings folder itself: says which to pass
    assert not is_recording(tmp_path) and not is_recording(bogus)
    other = tmp_path / "v9.crec"
    other.write_bytes(MAGIC + b"\x09\x00" + bytes(6))
    r9 = RecordingReader(other)
    assert list(r9) == [] and r9.damage.bad_segments == 1
    assert "version 9" in r9.damage.issues[0]


def test_vision_records_of_older_files_still_decode() -> None:
    """EV_VISION (before the line of sight was recorded) reads, the line of sight unknown."""
    fix = VisionFix(0.9, True, 47.1, -99.0, 10.5, -3.25, 1.5, np.diag([4.0, 9.0, 1e-4]),
                    0.75, 123, 42.5, "edge")
    old = decode_payload(RecordType.EV_VISION, 1.0,
                         PAYLOAD_ENCODERS[RecordType.EV_VISION](fix))
    assert old.kind == "vision" and same_floats(old.payload.cov_neh, fix.cov_neh)
    assert old.payload.reason == "edge" and np.isnan(old.payload.los_ned_m).all()
    assert math.isnan(old.payload.ground_height_m)
