"""The flight recorder: ``record_*`` only enqueue, a writer thread serialises and writes.

Every ``record_*`` call is an ``O(1)`` append to a bounded deque (thread-safe under the GIL):
it never blocks the event loop, and when the queue is full the record is dropped and counted
(a NOTE record marks the loss in the file). The writer thread wakes every ``POLL_S``, drains the
queue into one buffer, writes it, rotates segments at ``segment_mb``, keeps all recordings
within ``budget_mb`` (oldest segments deleted) and fsyncs every ``flush_s``. Disk full (ENOSPC,
or free space below ``min_free_mb``) stops recording with an event; ``record_*`` keep returning
and navigation is not affected. Frames are JPEG-encoded in the writer thread (OpenCV releases
the GIL), at most one per ``frame_every_s``. The queue holds references: a payload must not be
changed once recorded (images are copied; samples, fixes and states are never changed).
"""

from __future__ import annotations

import errno
import logging
import math
import os
import shutil
import struct
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from companion.recorder.config import RecorderConfig
from companion.recorder.format import (
    EVENT_TYPES,
    PAYLOAD_ENCODERS,
    FrameTime,
    RecordType,
    encode_frame_jpeg,
    encode_json,
    frame_record,
)
from companion.recorder.storage import (
    FileOpener,
    SegmentFile,
    enforce_budget,
    new_session_dir,
    open_segment_file,
    sync_dir,
)
from companion.types import Event, Frame, NavState

log = logging.getLogger(__name__)

POLL_S = 0.05  # writer wake-up interval: bounds the queue's latency, not the disk's
WRITE_CHUNK = 1 << 20  # write at least every this many bytes while draining a long backlog
MAX_PENDING_FRAMES = 4  # images waiting for JPEG encoding (each holds a full frame)

EventCallback = Callable[[str, str], None]


def _encode_frame(item: tuple[float, str, np.ndarray, int]) -> bytes:
    import cv2

    t_s, camera_id, image, quality = item
    ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError(f"frame at {t_s:.3f} s: JPEG encoding failed")
    return encode_frame_jpeg(t_s, camera_id, jpeg.tobytes())


_ENCODERS = {**PAYLOAD_ENCODERS, RecordType.FRAME_JPEG: _encode_frame}


class EventSink:
    """A stand-in for ``Pipeline.events`` that records instead of keeping (``append`` only).

    ``Pipeline(..., options=PipelineOptions(record=True), events=recorder.event_sink())``
    records every pipeline input, including the resets ``Pipeline.state()`` makes itself.
    """

    def __init__(self, recorder: Recorder) -> None:
        self.append = recorder.record_event

    def __iter__(self):  # an empty list to code that reads Pipeline.events
        return iter(())

    def __len__(self) -> int:
        return 0


class Recorder:
    """One recording per ``start()``/``stop()``; see the module docstring."""

    def __init__(self, cfg: RecorderConfig, clock: Callable[[], float] = time.monotonic,
                 on_event: EventCallback | None = None,
                 opener: FileOpener = open_segment_file) -> None:
        self.cfg = cfg
        self.clock = clock
        self.on_event = on_event
        self.counters: Counter[str] = Counter()
        self.status = "idle"  # idle | recording | stopped: REASON | closed
        self.session_dir: Path | None = None
        self.writer_cpu_s = 0.0  # CPU time of the writer thread so far (for status, benchmarks)
        self._opener = opener
        self._queue: deque[tuple[int, float, Any]] = deque()
        self._max_items = cfg.queue_size
        self._active = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._segment: SegmentFile | None = None
        self._segment_start = 0
        self._meta: dict[str, Any] = {}
        self._state_period_s = 1.0 / cfg.state_rate_hz if cfg.state_rate_hz > 0 else 0.0
        self._next_state_s = -math.inf
        self._next_frame_s = -math.inf
        self._frames_queued = 0  # only record_frame's thread writes this
        self._frames_done = 0  # only the writer thread writes this
        self._drops_noted = 0
        self._drop_lock = threading.Lock()

    # ----- lifecycle -------------------------------------------------------------------------
    def start(self, meta: dict[str, Any] | None = None) -> bool:
        """Open a new recording (``meta`` is stored in every segment's META record).

        Returns False, with ``status`` and an event saying why, when it cannot record; it never
        raises for disk trouble, so the service navigates regardless.
        """
        if self._thread is not None:
            raise RuntimeError("Recorder.start() called twice")
        root = Path(self.cfg.directory)
        self._meta = {"software": _software_version(), "config": _config_dict(self.cfg),
                      **(meta or {})}
        try:
            enforce_budget(root, self.cfg.budget_bytes - self.cfg.segment_bytes, None)
            self.session_dir = new_session_dir(root)
            if self._below_floor():
                self._halt("disk_floor", f"less than {self.cfg.min_free_mb} MB free in {root}")
                return False
            self._open_segment(0)
        except OSError as exc:
            self._halt(_reason(exc), f"{root}: {exc.strerror or exc}")
            return False
        self._active = True
        self.status = "recording"
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()
        self._notify("recording_started", str(self.session_dir))
        return True

    def stop(self, timeout_s: float = 5.0) -> None:
        """Write what is queued, fsync and close (safe to call more than once)."""
        self._active = False
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():  # a hung disk: the daemon thread is left behind
                log.warning("recorder writer still busy after %.1f s; not waiting", timeout_s)
        if self.status == "recording":
            self.status = "closed"

    @property
    def recording(self) -> bool:
        return self._active

    def event_sink(self) -> EventSink:
        return EventSink(self)

    # ----- record_* (any thread; never block) --------------------------------------------------
    def _put(self, rtype: int, t_rec_s: float, obj: Any) -> bool:
        if not self._active:
            return False
        if len(self._queue) >= self._max_items:
            with self._drop_lock:
                self.counters["dropped"] += 1
                self.counters[f"dropped_{RecordType(rtype).name.lower()}"] += 1
            return False
        self._queue.append((rtype, t_rec_s, obj))
        return True

    def record_event(self, ev: Event) -> None:
        """A pipeline input event (what replay re-runs); kinds as ``Pipeline`` records them.

        A kind this format does not know yet is dropped and counted (the file notes it, so
        the replay is reported inexact), never raised into the pipeline.
        """
        rtype = EVENT_TYPES.get(ev.kind)
        if rtype is None:
            if self._active:
                with self._drop_lock:
                    self.counters["dropped"] += 1
                    self.counters[f"dropped_unknown_event_{ev.kind}"] += 1
            return
        self._put(rtype, self.clock(), ev.payload)

    def record_state(self, state: NavState) -> None:
        """An output state; kept at ``state_rate_hz`` (decimated on ``state.t_s``)."""
        period = self._state_period_s
        if period <= 0.0 or state.t_s < self._next_state_s - 0.25 * period:
            return  # a quarter period early is on time: outputs come at IMU-sample jitter
        on_grid = state.t_s - self._next_state_s < period  # else first, or after a pause
        self._next_state_s = (self._next_state_s if on_grid else state.t_s) + period
        self._put(RecordType.NAV_STATE, self.clock(), state)

    def record_frame(self, frame: Frame) -> None:
        """A captured frame: its time always, its image at most every ``frame_every_s``."""
        if not self._active:
            return
        shape = frame.image.shape
        now = self.clock()
        self._put(RecordType.FRAME_TIME, now,
                  FrameTime(frame.t_s, frame.camera_id, int(shape[0]), int(shape[1])))
        every = self.cfg.frame_every_s
        if every <= 0.0 or frame.t_s < self._next_frame_s:
            return
        if self._frames_queued - self._frames_done >= MAX_PENDING_FRAMES:
            with self._drop_lock:
                self.counters["frames_skipped_busy"] += 1
            return
        item = (frame.t_s, frame.camera_id, frame.image.copy(), self.cfg.jpeg_quality)
        if self._put(RecordType.FRAME_JPEG, now, item):
            self._next_frame_s = frame.t_s + every
            self._frames_queued += 1

    def record_raw(self, data: bytes, t_s: float, rx: bool) -> None:
        """Raw MAVLink bytes (the link's ``raw_tap`` signature); ``t_s`` = receive/send time."""
        if self.cfg.raw_mavlink:
            self._put(RecordType.MAV_RX if rx else RecordType.MAV_TX, t_s, bytes(data))

    def record_note(self, kind: str, **fields: Any) -> None:
        """A free-form annotation (JSON), e.g. a service event worth seeing next to the data."""
        self._put(RecordType.NOTE, self.clock(), {"kind": kind, **fields})

    # ----- writer thread ---------------------------------------------------------------------
    def _run(self) -> None:
        next_sync = time.monotonic() + self.cfg.flush_s
        try:
            while self._segment is not None:
                stopping = self._stop.wait(POLL_S)
                self._drain()
                self.writer_cpu_s = time.thread_time()
                if self._segment is None:
                    break
                if stopping or time.monotonic() >= next_sync:
                    next_sync = time.monotonic() + self.cfg.flush_s
                    self._segment.sync()
                    if self._below_floor():
                        self._halt("disk_floor", f"less than {self.cfg.min_free_mb} MB free")
                        break
                if stopping:
                    break
        except OSError as exc:
            self._halt(_reason(exc), str(exc))
        except Exception as exc:  # a recorder bug must not take navigation down
            log.exception("recorder writer failed")
            self._halt("writer_error", repr(exc))
        finally:
            self._close_segment()
            self.writer_cpu_s = time.thread_time()

    def _drain(self) -> None:
        buf = bytearray()
        q = self._queue
        while q:
            rtype, t_rec, obj = q.popleft()
            if rtype == RecordType.FRAME_JPEG:
                self._frames_done += 1
            try:
                rec = frame_record(rtype, t_rec, _ENCODERS[rtype](obj))
            except (ValueError, TypeError, KeyError, UnicodeError, struct.error) as exc:
                self.counters["encode_errors"] += 1
                log.warning("record type %s not encodable: %s", rtype, exc)
                continue
            grown = self._segment.size + len(buf) > self._segment_start
            if grown and self._segment.size + len(buf) + len(rec) > self.cfg.segment_bytes:
                self._write(buf)
                buf.clear()
                self._rotate()
            buf += rec
            self.counters["records"] += 1
            if len(buf) >= WRITE_CHUNK:
                self._write(buf)
                buf.clear()
        lost = self.counters["dropped"] + self.counters["encode_errors"]
        if lost != self._drops_noted:  # the reader reports it: such a replay is not exact
            self._drops_noted = lost
            note = {"kind": "dropped", "total": lost,
                    "encode_errors": self.counters["encode_errors"],
                    **{k: v for k, v in self.counters.items() if k.startswith("dropped_")}}
            buf += frame_record(RecordType.NOTE, self.clock(), encode_json(note))
        self._write(buf)

    def _write(self, buf: bytearray) -> None:
        if buf:
            self._segment.write(buf)
            self.counters["bytes"] += len(buf)

    def _rotate(self) -> None:
        old = self._segment
        old.close()
        self._segment = None
        self._open_segment(old.index + 1)
        if self._below_floor():
            raise OSError(errno.ENOSPC, f"less than {self.cfg.min_free_mb} MB free")

    def _open_segment(self, index: int) -> None:
        assert self.session_dir is not None
        self._segment = SegmentFile(self.session_dir, index, self._opener)
        meta = {**self._meta, "segment": index, "session": self.session_dir.name}
        self._segment.write(frame_record(RecordType.META, self.clock(), encode_json(meta)))
        self._segment_start = self._segment.size  # a record larger than a segment gets one
        self.counters["segments"] += 1
        for p in enforce_budget(Path(self.cfg.directory), self.cfg.budget_bytes
                                - self.cfg.segment_bytes, self._segment.path):
            self.counters["segments_deleted"] += 1
            log.info("recording budget: deleted %s", p)
        sync_dir(self.session_dir)

    def _close_segment(self) -> None:
        seg, self._segment = self._segment, None
        if seg is None:
            return
        try:
            seg.close()
        except OSError as exc:
            self._halt(_reason(exc), str(exc))

    def _below_floor(self) -> bool:
        if self.cfg.min_free_bytes <= 0:
            return False
        path = self.session_dir or Path(self.cfg.directory)
        return shutil.disk_usage(path).free < self.cfg.min_free_bytes

    def _halt(self, reason: str, detail: str) -> None:
        """Stop recording for good (navigation goes on); one event, sent before ``status``
        says stopped, so whoever sees the status has the event too (a loaded machine showed
        the status first)."""
        self._active = False
        self._queue.clear()
        if self.status.startswith("stopped"):
            return
        self.counters[f"stopped_{reason}"] += 1
        log.error("recording stopped (%s): %s", reason, detail)
        self._notify("recording_stopped", f"{reason}: {detail}")
        self.status = f"stopped: {reason}"

    def _notify(self, kind: str, detail: str) -> None:
        if self.on_event is None:
            return
        try:
            self.on_event(kind, detail)
        except Exception:
            log.exception("recorder on_event callback failed")


def _reason(exc: OSError) -> str:
    return "disk_full" if exc.errno in (errno.ENOSPC, errno.EDQUOT) else "io_error"


def _config_dict(cfg: RecorderConfig) -> dict[str, Any]:
    return {k: getattr(cfg, k) for k in cfg.__dataclass_fields__}


def _software_version() -> dict[str, Any]:
    try:
        version = metadata.version("companion")
    except metadata.PackageNotFoundError:
        version = "unknown"
    return {"companion": version, "numpy": np.__version__, "pid": os.getpid()}
