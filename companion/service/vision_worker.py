"""Map matching off the event loop: a slow match never delays IMU processing.

One worker thread takes the newest captured frame, drops it if it is already older than
``max_frame_age_s`` (counted), looks up the navigation state at the frame's capture time as the
prior, runs the matcher and delivers the VisionFix (stamped with the capture time, so the filter
fuses it at that time) through a thread-safe callback. OpenCV releases the GIL in its heavy calls,
so the loop keeps running while a frame is matched.
"""

from __future__ import annotations

import logging
import threading
from collections import Counter
from collections.abc import Callable

from companion.service.camera import CaptureThread, Clock
from companion.service.logsetup import event
from companion.types import Frame, NavState, VisionFix

log = logging.getLogger(__name__)

Matcher = Callable[[Frame, NavState], VisionFix]


class VisionWorker:
    """Runs ``matcher`` on frames from ``capture`` and hands each fix, with the prior it was
    matched against, to ``deliver`` (so checks against the prior use that very state)."""

    def __init__(
        self,
        capture: CaptureThread,
        matcher: Matcher,
        prior_at: Callable[[float], NavState | None],
        deliver: Callable[[VisionFix, NavState], None],
        clock: Clock,
        max_frame_age_s: float,
    ) -> None:
        self.capture = capture
        self.matcher = matcher
        self.prior_at = prior_at
        self.deliver = deliver
        self.clock = clock
        self.max_frame_age_s = max_frame_age_s
        self.counters: Counter[str] = Counter()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="vision", daemon=True)

    def start(self) -> None:
        self.capture.start()
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self.capture.stop()
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        while not self._stop.is_set():
            frame = self.capture.take(timeout_s=0.2)
            if frame is None:
                if self.capture.ended:
                    event(log, "camera_ended", logging.WARNING, frames=self.capture.frames)
                    return
                continue
            self.process(frame)

    def process(self, frame: Frame) -> VisionFix | None:
        """Match one frame (also the synchronous entry for tests and replay)."""
        age_s = self.clock.now() - frame.t_s
        if age_s > self.max_frame_age_s:
            self.counters["dropped_stale"] += 1
            return None
        prior = self.prior_at(frame.t_s)
        if prior is None:
            self.counters["dropped_no_prior"] += 1
            return None
        try:
            fix = self.matcher(frame, prior)
        except Exception as exc:  # a matcher bug on one frame is a counted no-fix, not a crash
            log.exception("vision matcher failed on the frame captured at t=%.3f", frame.t_s)
            fix = VisionFix(t_s=frame.t_s, ok=False, reason=f"error:{type(exc).__name__}")
        self.counters["matched" if fix.ok else "no_fix"] += 1
        self.deliver(fix, prior)
        return fix
