"""Recorder behaviour: rotation, the disk budget, a full queue, a full disk, bad folders."""

from __future__ import annotations

import contextlib
import errno
import io
import subprocess
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from companion.config import ConfigError
from companion.recorder.config import RecorderConfig
from companion.recorder.format import RecordType
from companion.recorder.recorder import Recorder
from companion.recorder.storage import open_segment_file, segment_files, session_dirs
from companion.replay.reader import RecordingReader
from companion.types import Event, ImuSample

MB = 1024 * 1024


def _wait(predicate, what: str, limit_s: float = 20.0) -> None:
    """Wait for the writer thread (a liveness bound, not a timing assertion)."""
    deadline = time.monotonic() + limit_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"gave up waiting for {what}")
        time.sleep(0.01)


def _disk_use(root: Path) -> int:
    return sum(p.stat().st_size for s in session_dirs(root) for _, p in segment_files(s))


def _fill(rec: Recorder, n: int, size: int = 1000, t0: float = 0.0) -> None:
    blob = bytes(range(256)) * (size // 256 + 1)
    for k in range(n):
        rec.record_raw(blob[:size], t0 + k * 1e-3, True)


def test_config_validation():
    cfg = RecorderConfig.from_dict({"enabled": True, "directory": "/x", "segment_mb": 8,
                                    "budget_mb": 64, "flush_s": 0.5})
    assert cfg.segment_bytes == 8 * MB and cfg.flush_s == 0.5
    for bad, key in (({"segment_mb": 0}, "segment_mb"), ({"budget_mb": 100}, "budget_mb"),
                     ({"flush_s": "1"}, "flush_s"), ({"min_free_mb": -1}, "min_free_mb"),
                     ({"frame_every_s": -1.0}, "frame_every_s"), ({"size": 1}, "size")):
        with pytest.raises(ConfigError) as exc:
            RecorderConfig.from_dict(bad)
        assert exc.value.key == f"recorder.{key}"


def test_rotation_and_budget_bound_across_recordings(tmp_path):
    cfg = RecorderConfig(directory=str(tmp_path), segment_mb=0.05, budget_mb=0.2, min_free_mb=0)
    first = Recorder(cfg)
    assert first.start()
    _fill(first, 300)  # ~0.3 MB: six segments of 0.05 MB
    first.stop()
    assert first.counters["segments"] >= 6 and first.counters["segments_deleted"] >= 2
    assert _disk_use(tmp_path) <= cfg.budget_bytes
    reader = RecordingReader(first.session_dir)
    times = [r.t_rec_s for r in reader.records((RecordType.MAV_RX,))]
    assert times == sorted(times) and len(times) < 300  # the oldest were deleted
    assert reader.damage.missing_segments[0] == 0  # replay can tell it lacks the start
    for _, seg in reader.segments:
        assert seg.stat().st_size <= cfg.segment_bytes
    second = Recorder(cfg)
    assert second.start()
    _fill(second, 200, t0=10.0)
    second.stop()
    assert _disk_use(tmp_path) <= cfg.budget_bytes
    names = [s.name for s in session_dirs(tmp_path)]
    assert names[-1].startswith("000002-")  # sequence numbers, not clock order


class _SegmentFile(io.RawIOBase):
    """A real segment file; subclasses replace ``write`` to stand in for a misbehaving disk."""

    def __init__(self, path: Path) -> None:
        self._fh = open_segment_file(path)

    def write(self, data) -> int:
        return self._fh.write(data)

    def fileno(self) -> int:
        return self._fh.fileno()

    def truncate(self, size=None) -> int:
        return self._fh.truncate(size)

    def close(self) -> None:
        self._fh.close()


class _BlockingFile(_SegmentFile):
    """A segment file whose writes block once ``armed`` (a stalled disk)."""

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        self.armed = False
        self.entered = threading.Event()
        self.release = threading.Event()

    def write(self, data) -> int:
        if self.armed:
            self.entered.set()
            self.release.wait(30.0)
        return super().write(data)


def test_full_queue_drops_and_counts_without_blocking(small_cfg):
    files: list[_BlockingFile] = []

    def opener(path: Path) -> _BlockingFile:
        files.append(_BlockingFile(path))
        return files[-1]

    cfg = replace(small_cfg, queue_size=200)
    rec = Recorder(cfg, opener=opener)
    assert rec.start()
    files[0].armed = True
    rec.record_event(Event("imu", ImuSample(0.0, np.zeros(3), np.zeros(3), 0.01)))
    assert files[0].entered.wait(10.0)  # the writer now hangs in write() holding that record
    for k in range(1, 251):  # the calls below must all return although nothing is written
        rec.record_event(Event("imu", ImuSample(k * 0.01, np.zeros(3), np.zeros(3), 0.01)))
    assert rec.counters["dropped"] == 50 and rec.counters["dropped_ev_imu"] == 50
    files[0].release.set()
    rec.stop()
    assert rec.counters["records"] == 201
    reader = RecordingReader(rec.session_dir)
    assert len(list(reader.records((RecordType.EV_IMU,)))) == 201
    assert reader.damage.dropped_records == 50 and not reader.damage.clean


class _FullDisk(_SegmentFile):
    """A file on a device with ``room`` bytes left: short write, then ENOSPC (a real disk's
    behaviour, for machines where a small tmpfs cannot be mounted)."""

    def __init__(self, path: Path, room: list[int]) -> None:
        super().__init__(path)
        self._room = room

    def write(self, data) -> int:
        if self._room[0] <= 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        n = min(len(data), self._room[0])
        self._room[0] -= n
        return super().write(bytes(data[:n]))


def _check_stops_on_full_disk(rec: Recorder, events: list) -> None:
    assert rec.start()
    k = 0
    while rec.recording:  # until the writer hits the full disk
        _fill(rec, 5, t0=k)
        k += 1
        time.sleep(0.002)
        assert k < 20000, "never stopped"
    _wait(lambda: rec.status.startswith("stopped"), "the stop")
    assert rec.status == "stopped: disk_full"
    assert [e[0] for e in events] == ["recording_started", "recording_stopped"]
    assert events[1][1].startswith("disk_full")
    _fill(rec, 100)  # record_* keep returning, silently
    rec.record_event(Event("imu", ImuSample(1.0, np.zeros(3), np.zeros(3), 0.01)))
    assert not rec.recording
    rec.stop()
    reader = RecordingReader(rec.session_dir)
    assert len(list(reader)) > 10
    assert reader.damage.truncated_segments == 0  # cut back to the last whole record


def test_disk_full_stops_recording_injected_enospc(small_cfg):
    room = [300_000]
    events: list = []
    status_then: list[str] = []

    def on_event(kind: str, detail: str) -> None:
        status_then.append(rec.status)
        events.append((kind, detail))

    rec = Recorder(small_cfg, opener=lambda p: _FullDisk(p, room), on_event=on_event)
    _check_stops_on_full_disk(rec, events)
    # the event goes out before the status says stopped: a poller of the status has it (under
    # load the status was seen first and the event list was still short)
    assert not status_then[1].startswith("stopped")


@contextlib.contextmanager
def _small_tmpfs(path: Path, size: str):
    path.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({done.stderr.strip() or 'not root'})")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def test_disk_full_stops_recording_real_tmpfs(tmp_path):
    with _small_tmpfs(tmp_path / "small", "1m") as mnt:
        cfg = RecorderConfig(directory=str(mnt / "rec"), segment_mb=0.25, budget_mb=64.0,
                             min_free_mb=0.0, flush_s=0.2)
        events: list = []
        rec = Recorder(cfg, on_event=lambda kind, detail: events.append((kind, detail)))
        _check_stops_on_full_disk(rec, events)


def test_free_space_floor_and_unusable_folder(tmp_path):
    events: list = []
    cfg = RecorderConfig(directory=str(tmp_path / "a"), segment_mb=1, budget_mb=2,
                         min_free_mb=1e12)
    rec = Recorder(cfg, on_event=lambda kind, detail: events.append((kind, detail)))
    assert not rec.start()
    assert rec.status == "stopped: disk_floor" and events[0][0] == "recording_stopped"
    rec.record_event(Event("imu", ImuSample(1.0, np.zeros(3), np.zeros(3), 0.01)))  # no-op
    blocker = tmp_path / "file"
    blocker.write_text("x")
    bad = Recorder(replace(cfg, directory=str(blocker / "sub"), min_free_mb=0))
    assert not bad.start() and bad.status == "stopped: io_error"
    bad.stop()


def test_state_and_frame_decimation(small_cfg, make_state):
    from companion.types import Frame

    cfg = replace(small_cfg, state_rate_hz=5.0, frame_every_s=1.0)
    rec = Recorder(cfg)
    assert rec.start()
    for k in range(100):  # 10 s of 10 Hz outputs and 10 fps frames
        rec.record_state(make_state(k * 0.1))
        rec.record_frame(Frame(k * 0.1, np.full((24, 32), k, np.uint8)))
    rec.stop()
    reader = RecordingReader(rec.session_dir)
    states = [r.payload.t_s for r in reader.records((RecordType.NAV_STATE,))]
    assert 49 <= len(states) <= 51 and np.all(np.diff(states) > 0.15)
    assert len(list(reader.records((RecordType.FRAME_TIME,)))) == 100
    jpegs = [r.payload for r in reader.records((RecordType.FRAME_JPEG,))]
    assert 1 <= len(jpegs) <= 10  # at most one a second; more may be skipped while encoding
    assert np.all(np.diff([j.t_s for j in jpegs]) >= 1.0 - 1e-9)
    assert jpegs[0].decode().shape == (24, 32)


def test_recording_frame_source_records_in_passing(small_cfg):
    from companion.service.recording_source import RecordingFrameSource
    from companion.types import Frame

    class _Frames:
        closed = False

        def __init__(self) -> None:
            self._frames = [Frame(t, np.full((8, 8), 10 * k, np.uint8), "cam0")
                            for k, t in enumerate((0.0, 0.2, 1.1))]

        def read(self):
            return self._frames.pop(0) if self._frames else None

        def close(self) -> None:
            self.closed = True

    rec = Recorder(small_cfg)
    assert rec.start()
    inner = _Frames()
    source = RecordingFrameSource(inner, rec)
    got = [f.t_s for f in iter(source.read, None)]
    source.close()
    rec.stop()
    assert got == [0.0, 0.2, 1.1] and inner.closed
    reader = RecordingReader(rec.session_dir)
    assert [r.payload.t_s for r in reader.records((RecordType.FRAME_TIME,))] == got
    assert [r.payload.t_s for r in reader.records((RecordType.FRAME_JPEG,))] == [0.0, 1.1]
    from companion.replay.export import export_frames
    from companion.service.camera import DirectorySource, MonotonicClock

    out = small_cfg.directory + "-frames"
    assert export_frames(rec.session_dir, out) == 2
    played = DirectorySource(out, MonotonicClock())  # what camera.source = "dir:OUT" builds
    assert [round(t, 6) for t, _ in played.paths] == [0.0, 1.1]
    image = played.read().image
    assert image.shape == (8, 8, 3) and abs(float(image.mean()) - 0.0) < 2.0


_KILLED_WRITER = """
import sys, time
from companion.recorder.config import RecorderConfig
from companion.recorder.recorder import Recorder
rec = Recorder(RecorderConfig(directory=sys.argv[1], segment_mb=0.2, budget_mb=64,
                              min_free_mb=0, flush_s=0.05))
assert rec.start()
print(rec.session_dir, flush=True)
k = 0
while True:
    rec.record_raw(bytes(k % 251 for _ in range(300)), k * 1e-3, True)
    k += 1
    if k % 200 == 0:
        time.sleep(0.001)
"""


def test_killed_process_leaves_a_readable_recording(tmp_path):
    """SIGKILL in the middle of recording: every segment reads, at most the last ends short."""
    import signal
    import sys

    proc = subprocess.Popen([sys.executable, "-c", _KILLED_WRITER, str(tmp_path)],
                            stdout=subprocess.PIPE, text=True)
    try:
        session = Path(proc.stdout.readline().strip())
        _wait(lambda: len(segment_files(session)) >= 3, "three segments")
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10.0)
        proc.stdout.close()
    reader = RecordingReader(session)
    records = list(reader.records((RecordType.MAV_RX,)))
    assert len(records) > 500
    assert reader.damage.corrupt_records == 0 and reader.damage.truncated_segments <= 1
    assert [r.t_rec_s for r in records] == sorted(r.t_rec_s for r in records)
    assert all(r.payload.data == bytes(round(r.t_rec_s * 1e3) % 251 for _ in range(300))
               for r in records[:50])


def test_config_module_imports_nothing_of_the_service():
    """``companion.service.config`` may import ``RecorderConfig`` without an import cycle."""
    import sys

    code = ("import sys, companion.recorder.config; "
            "print([m for m in sys.modules if m.startswith('companion.service')])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "[]"
