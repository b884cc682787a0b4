"""The ``dir:`` camera source against stray file names and gaps: a bad name is skipped with its
reason, a long pause is shortened, and stop() is prompt whatever the source is waiting for."""

from __future__ import annotations

import logging
import struct
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from companion.service.camera import CaptureThread, DirectorySource, MonotonicClock


def _images(folder: Path, names: list[str]) -> Path:
    for name in names:
        cv2.imwrite(str(folder / name), np.full((8, 8, 3), 100, np.uint8))
    return folder


class _StepClock:
    """A clock that moves 10 ms at every reading and 1000 times faster than the wall while
    waited on: what a source does with it depends on the calls it makes, not on the load."""

    speedup = 1000.0

    def __init__(self) -> None:
        self.t_s = 0.0

    def now(self) -> float:
        self.t_s += 0.01
        return self.t_s


def _played(source: DirectorySource) -> list[float]:
    """The stamps of every frame the source gives, read as the capture thread reads them."""
    return [frame.t_s for frame in iter(source.read, None)]


def test_stray_names_are_skipped_with_their_reasons(tmp_path: Path, caplog) -> None:
    good = [f"{10 + 0.05 * k:.2f}.png" for k in range(8)]
    _images(tmp_path, [*good, "-1e9.png", "nan.png", "inf.png", "1e9.png", "notes.png"])
    with caplog.at_level(logging.WARNING, logger="companion.service.camera"):
        source = DirectorySource(str(tmp_path), MonotonicClock())
    assert [p.name for _, p in source.paths] == good
    assert source.skipped == {"name_not_a_time": 1, "time_not_finite_or_negative": 3,
                              "far_out_of_line": 1}
    logged = [r.fields for r in caplog.records if r.getMessage() == "camera_skip"]
    assert {f["reason"]: f["files"] for f in logged} == source.skipped
    stamps = _played(source)
    assert len(stamps) == len(good)
    assert np.allclose(np.diff(stamps), 0.05, atol=1e-6)


def test_no_usable_image_is_a_clear_error(tmp_path: Path) -> None:
    _images(tmp_path, ["-1.png", "nan.png", "later.png"])
    with pytest.raises(ValueError, match=r"no usable image .*\(name_not_a_time: 1, "
                                         r"time_not_finite_or_negative: 2 skipped\)"):
        DirectorySource(str(tmp_path), MonotonicClock())


def test_a_long_pause_is_shortened(tmp_path: Path, caplog) -> None:
    _images(tmp_path, ["0.000.png", "1000.000.png", "1000.100.png"])  # two sessions' clocks
    source = DirectorySource(str(tmp_path), _StepClock(), max_gap_s=0.2)
    assert len(source.paths) == 3  # not out of line: a gap, not a stray
    with caplog.at_level(logging.WARNING, logger="companion.service.camera"):
        stamps = _played(source)
    assert len(stamps) == 3 and source.gaps_shortened == 1
    gaps = np.diff(stamps)  # the shortened pause counts from when the next frame was asked for
    assert 0.2 <= gaps[0] < 0.5 and gaps[1] == pytest.approx(0.1, abs=1e-6)
    assert any(r.getMessage() == "camera_gap_shortened" for r in caplog.records)


def test_stop_is_prompt_while_the_source_waits_for_a_frame(tmp_path: Path) -> None:
    _images(tmp_path, ["0.0.png", "5.0.png"])
    source = DirectorySource(str(tmp_path), MonotonicClock())
    capture = CaptureThread(source, 100.0, source.clock)
    capture.start()
    assert capture.take(2.0) is not None  # the first frame; the next is 5 s away
    t0 = time.monotonic()
    capture.stop()
    assert time.monotonic() - t0 < 0.5 and capture.ended


def _avi(path: Path, frames: int, fps_scale_rate: tuple[int, int] | None = None) -> Path:
    """An MJPEG AVI of ``frames`` frames at 5 fps; ``fps_scale_rate`` overwrites the stream
    header's (dwScale, dwRate): 1e-6 fps puts the frames 1e6 s apart (corrupt timing)."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 5.0, (32, 24))
    for i in range(frames):
        writer.write(np.full((24, 32, 3), 40 * i, np.uint8))
    writer.release()
    if fps_scale_rate is not None:
        raw = bytearray(path.read_bytes())
        struct.pack_into("<II", raw, raw.index(b"strh") + 8 + 20, *fps_scale_rate)
        path.write_bytes(bytes(raw))
    return path


def test_video_file_with_corrupt_frame_times_is_bounded(tmp_path: Path, caplog) -> None:
    """Frames 1e6 s apart (a corrupt header) are played at most max_gap_s apart, not never."""
    from companion.service.camera import OpenCVSource

    video = _avi(tmp_path / "bad.avi", 4, (1_000_000, 1))
    source = OpenCVSource(str(video), _StepClock(), max_gap_s=0.2)
    with caplog.at_level(logging.WARNING, logger="companion.service.camera"):
        stamps = [frame.t_s for frame in iter(source.read, None)]
    assert len(stamps) == 4 and source.gaps_shortened == 3
    assert all(0.2 <= gap < 0.5 for gap in np.diff(stamps))
    assert sum(r.getMessage() == "camera_gap_shortened" for r in caplog.records) == 3


def test_video_file_plays_at_its_own_times(tmp_path: Path) -> None:
    from companion.service.camera import OpenCVSource

    source = OpenCVSource(str(_avi(tmp_path / "ok.avi", 4)), _StepClock(), max_gap_s=0.2)
    stamps = [frame.t_s for frame in iter(source.read, None)]
    assert np.diff(stamps) == pytest.approx([0.2] * 3, abs=0.02)
    assert source.gaps_shortened == 0 and source.bad_stamps == 0
