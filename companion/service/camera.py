"""Frame sources, each stamping frames at capture on the companion clock.

Sources: an OpenCV device index ("0"), a GStreamer pipeline ("gst:..."), a network stream
(rtsp://, http://), a video file, a directory of images named by capture time ("dir:PATH", e.g.
``12.250.png``), and frames scheduled in advance (the simulated camera). Reading blocks, so
``CaptureThread`` runs a source off the event loop and keeps only the newest frame: a slow
consumer never builds a queue of old frames. A source that waits for a frame's time waits in
short slices and wakes at ``close()``, so stopping is prompt whatever it waits for.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from companion.service.logsetup import event
from companion.types import Frame

log = logging.getLogger(__name__)
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
WAIT_SLICE_S = 0.1  # wall: the longest a source sleeps before looking at the clock again
MAX_FRAME_GAP_S = 10.0  # dir: a longer pause between frames is shortened to this
FAR_OUT_IQR = 3.0  # dir: Tukey's "far out", beyond 3 interquartile ranges of the quartiles


class Clock(Protocol):
    """The companion clock: ``now()`` in seconds; ``speedup`` sim seconds per wall second."""

    speedup: float

    def now(self) -> float: ...


@dataclass
class MonotonicClock:
    speedup: float = 1.0

    def now(self) -> float:
        return time.monotonic()


def wait_until(clock: Clock, t_s: float, closed: threading.Event) -> bool:
    """Block until clock time ``t_s`` or until ``closed`` is set (False then), never more than
    WAIT_SLICE_S of wall time without reading the clock again (a simulated clock may jump)."""
    while (wait_s := t_s - clock.now()) > 0:
        if closed.wait(min(wait_s / clock.speedup, WAIT_SLICE_S)):
            return False
    return not closed.is_set()


class FrameSource(Protocol):
    def read(self) -> Frame | None:
        """Block until the next frame; None when the source has ended or failed."""

    def close(self) -> None: ...


class OpenCVSource:
    """cv2.VideoCapture on a device, pipeline or URL (stamped at grab) or a video file (paced).

    A file's own frame times set every wait, so a corrupt one could stall the rest for ever, as
    a stray name could in ``dir:``: a pause longer than ``max_gap_s`` is shortened to it
    (``gaps_shortened``), a time that is not finite or goes backwards is played at once
    (``bad_stamps``); each logged.
    """

    def __init__(self, spec: str, clock: Clock, camera_id: str = "cam0",
                 max_gap_s: float = MAX_FRAME_GAP_S) -> None:
        import cv2

        self.clock = clock
        self.camera_id = camera_id
        self.is_file = Path(spec).is_file()
        if spec.isdigit():
            self.cap = cv2.VideoCapture(int(spec))
        elif spec.startswith("gst:"):
            self.cap = cv2.VideoCapture(spec[4:], cv2.CAP_GSTREAMER)
        else:
            self.cap = cv2.VideoCapture(spec)
        if not self.cap.isOpened():
            raise ValueError(f"camera.source: cannot open {spec!r}")
        self.offset_s = clock.now()  # clock time of the file's time 0
        self.max_gap_s = max_gap_s
        self.gaps_shortened = 0
        self.bad_stamps = 0
        self._last_t_s = -math.inf
        self.closed = threading.Event()

    def read(self) -> Frame | None:
        import cv2

        if not self.cap.grab():
            return None
        t_s = self.clock.now()
        if self.is_file:  # a file is replayed at its own frame times
            t_s = self._file_time(self.cap.get(cv2.CAP_PROP_POS_MSEC) * 1e-3, t_s)
            if not wait_until(self.clock, t_s, self.closed):
                return None
        ok, image = self.cap.retrieve()
        return Frame(t_s, image, self.camera_id) if ok else None

    def _file_time(self, pos_s: float, now_s: float) -> float:
        """When the frame at file time ``pos_s`` is due on the clock, its pauses bounded."""
        t_s = self.offset_s + pos_s
        if not (math.isfinite(t_s) and t_s >= self._last_t_s):
            self.bad_stamps += 1
            event(log, "camera_bad_stamp", logging.WARNING, pos_s=pos_s)
            t_s = max(now_s, self._last_t_s)
            if math.isfinite(pos_s):  # backwards: later frames keep their spacing from here
                self.offset_s = t_s - pos_s
        elif t_s - now_s > self.max_gap_s:
            self.gaps_shortened += 1
            event(log, "camera_gap_shortened", logging.WARNING, pos_s=pos_s,
                  gap_s=t_s - now_s, to_s=self.max_gap_s)
            self.offset_s -= t_s - now_s - self.max_gap_s
            t_s = now_s + self.max_gap_s
        self._last_t_s = t_s
        return t_s

    def close(self) -> None:
        self.closed.set()
        self.cap.release()


class DirectorySource:
    """Images named by capture time in seconds, replayed at their spacing from the start.

    The names set the start and every wait, so a stray one could stall the rest for ever: a
    name that is not a finite, non-negative time, or is far out of line with the others, is
    skipped (``skipped`` by reason, logged); a pause longer than ``max_gap_s`` is shortened to
    it (``gaps_shortened``, logged).
    """

    def __init__(self, folder: str, clock: Clock, camera_id: str = "cam0",
                 max_gap_s: float = MAX_FRAME_GAP_S) -> None:
        self.skipped: Counter[str] = Counter()
        self._examples: dict[str, str] = {}
        timed: list[tuple[float, Path]] = []
        for p in sorted(Path(folder).iterdir()):
            if p.suffix.lower() not in IMAGE_SUFFIXES:
                continue
            try:
                stamp = float(p.stem)
            except ValueError:
                self._skip(p.name, "name_not_a_time")
                continue
            if math.isfinite(stamp) and stamp >= 0.0:
                timed.append((stamp, p))
            else:
                self._skip(p.name, "time_not_finite_or_negative")
        low_s, high_s = _far_out_fences([stamp for stamp, _ in timed], max_gap_s)
        self.paths: list[tuple[float, Path]] = []
        for stamp, p in sorted(timed):
            if low_s <= stamp <= high_s:
                self.paths.append((stamp, p))
            else:
                self._skip(p.name, "far_out_of_line")
        for reason, files in sorted(self.skipped.items()):
            event(log, "camera_skip", logging.WARNING, reason=reason, files=files,
                  example=self._examples[reason])
        if not self.paths:
            why = ", ".join(f"{reason}: {n}" for reason, n in sorted(self.skipped.items()))
            raise ValueError(f"camera.source: no usable image named by capture time in {folder}"
                             + (f" ({why} skipped)" if why else ""))
        self.clock = clock
        self.camera_id = camera_id
        self.max_gap_s = max_gap_s
        self.gaps_shortened = 0
        self.closed = threading.Event()
        self.offset_s = clock.now() - self.paths[0][0]
        self.index = 0

    def _skip(self, name: str, reason: str) -> None:
        self.skipped[reason] += 1
        self._examples.setdefault(reason, name)

    def read(self) -> Frame | None:
        import cv2

        while self.index < len(self.paths):
            stamp, path = self.paths[self.index]
            self.index += 1
            wait_s = stamp + self.offset_s - self.clock.now()
            if wait_s > self.max_gap_s:
                self.offset_s -= wait_s - self.max_gap_s
                self.gaps_shortened += 1
                event(log, "camera_gap_shortened", logging.WARNING, file=path.name,
                      gap_s=wait_s, to_s=self.max_gap_s)
            t_s = stamp + self.offset_s
            if not wait_until(self.clock, t_s, self.closed):
                return None
            image = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if image is not None:
                return Frame(t_s, image, self.camera_id)
            self.skipped["unreadable"] += 1
            event(log, "camera_skip", logging.WARNING, file=path.name, reason="unreadable")
        return None

    def close(self) -> None:
        self.closed.set()


def _far_out_fences(stamps: list[float], min_reach_s: float) -> tuple[float, float]:
    """Tukey's far-out fences of the stamps: a stray name lies beyond them, a pause between two
    runs of frames spreads the quartiles themselves; never nearer than ``min_reach_s`` to them
    (a pause that long is shortened anyway)."""
    if not stamps:
        return -math.inf, math.inf
    q1, q3 = np.percentile(stamps, [25.0, 75.0])
    reach = max(FAR_OUT_IQR * (q3 - q1), min_reach_s)
    return float(q1 - reach), float(q3 + reach)


class ScheduledFrameSource:
    """Frames known in advance (the simulated camera), each released when the clock reaches its
    capture time and stamped with it; a frame that arrives late is released at once, still
    stamped at capture, so the worker sees its true age."""

    def __init__(self, frames: Iterable[tuple[float, np.ndarray]], clock: Clock,
                 camera_id: str = "sim") -> None:
        self._frames: Iterator[tuple[float, np.ndarray]] = iter(frames)
        self.clock = clock
        self.camera_id = camera_id
        self.closed = threading.Event()

    def read(self) -> Frame | None:
        if self.closed.is_set():
            return None
        item = next(self._frames, None)
        if item is None:
            return None
        t_s, image = item
        if not wait_until(self.clock, t_s, self.closed):
            return None
        return Frame(t_s, image, self.camera_id)

    def close(self) -> None:
        self.closed.set()


def open_source(spec: str, clock: Clock) -> FrameSource | None:
    """A source from its ``camera.source`` string; None for "none" (sim is built by the caller)."""
    if spec in ("", "none"):
        return None
    if spec.startswith("dir:"):
        return DirectorySource(spec[4:], clock)
    return OpenCVSource(spec, clock)


class CaptureThread:
    """Reads a source in a thread at up to ``fps``; ``latest()`` hands out the newest frame once."""

    def __init__(self, source: FrameSource, fps: float, clock: Clock) -> None:
        self.source = source
        self.min_period_s = 1.0 / fps
        self.clock = clock
        self.frames = 0
        self.skipped = 0  # over the configured rate
        self.overwritten = 0  # replaced before anyone took them
        self._cond = threading.Condition()
        self._frame: Frame | None = None
        self._stop = threading.Event()
        self.ended = False
        self._thread = threading.Thread(target=self._run, name="camera", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        last_t_s = -1e18
        try:
            while not self._stop.is_set():
                frame = self.source.read()
                if frame is None:
                    break
                if frame.t_s - last_t_s < 0.999 * self.min_period_s:
                    self.skipped += 1
                    continue
                last_t_s = frame.t_s
                with self._cond:
                    self.frames += 1
                    if self._frame is not None:
                        self.overwritten += 1
                    self._frame = frame
                    self._cond.notify_all()
        except Exception:  # a broken driver must not take the service down
            log.exception("camera source failed")
        finally:
            with self._cond:
                self.ended = True
                self._cond.notify_all()

    def take(self, timeout_s: float) -> Frame | None:
        """Wait up to ``timeout_s`` (wall) for a frame not handed out before."""
        with self._cond:
            if self._frame is None and not self.ended:
                self._cond.wait(timeout_s)
            frame, self._frame = self._frame, None
            return frame

    def stop(self) -> None:
        self._stop.set()
        self.source.close()
        with self._cond:
            self._cond.notify_all()
        self._thread.join(timeout=2.0)
