"""Autopilot time since boot → companion monotonic clock, and autopilot reboot detection.

Two offset sources, ``offset = autopilot_boot_s - companion_s``:

* TIMESYNC round trips (NTP-style, Mills 1991): a request stamped ``ts1`` at our send time is
  answered with the autopilot's ``tc1``; the offset is ``tc1 - (ts1 + t_recv)/2`` with an
  error bounded by RTT/2. Over a sliding window the samples with at most the median RTT are
  fitted with a line (offset and skew: SITL's clock ran 4-13 % fast), evaluated now.
* Arrival times, when the autopilot does not answer TIMESYNC: every message arrives after it
  was stamped, so ``boot_s - arrival_s`` is at most the true offset; the window maximum is the
  least-delayed message. Used only until a TIMESYNC estimate exists.

Reboots: a TIMESYNC offset that drops by more than the threshold from the previous one (this
also catches a reboot whose new uptime already exceeds the old; a stalled reader cannot fake
it, its RTT would be rejected). Time since boot falling back is judged, on consistent evidence,
by ``companion.mavlink.reboot``.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class SyncSample:
    t_s: float  # companion time of the exchange's midpoint
    offset_s: float
    rtt_s: float


class TimeSync:
    """Min-RTT filter over the last ``window`` TIMESYNC exchanges."""

    def __init__(self, window: int = 16, max_rtt_s: float = 0.5) -> None:
        self._samples: deque[SyncSample] = deque(maxlen=window)
        self.max_rtt_s = max_rtt_s
        self.rejected = 0
        self._fit: tuple[float, float, float] | None = None

    def add_exchange(self, ts1_s: float, tc1_s: float, t_recv_s: float) -> SyncSample | None:
        """Add one round trip (our send time, their stamp, our receive time); None if unusable."""
        rtt_s = t_recv_s - ts1_s
        if not 0.0 <= rtt_s <= self.max_rtt_s:
            self.rejected += 1
            return None
        mid_s = 0.5 * (ts1_s + t_recv_s)
        sample = SyncSample(mid_s, tc1_s - mid_s, rtt_s)
        self._samples.append(sample)
        self._fit = self._fit_line()
        return sample

    def discard_latest(self) -> None:
        """Drop the newest exchange again (one that must not move the mapping)."""
        self._samples.pop()
        self._fit = self._fit_line() if self._samples else None

    def latest(self) -> SyncSample | None:
        return self._samples[-1] if self._samples else None

    def best(self) -> SyncSample | None:
        return min(self._samples, key=lambda s: s.rtt_s) if self._samples else None

    def _fit_line(self) -> tuple[float, float, float]:
        """(reference time, offset there, skew): line through the low-RTT half, else min-RTT."""
        median_rtt = float(np.median([s.rtt_s for s in self._samples]))
        good = [s for s in self._samples if s.rtt_s <= median_rtt]
        t = np.array([s.t_s for s in good])
        if len(good) < 4 or t[-1] - t[0] < 2.0:
            best = self.best()
            return best.t_s, best.offset_s, 0.0
        slope, intercept = np.polyfit(t - t[-1], [s.offset_s for s in good], 1)
        return float(t[-1]), float(intercept), float(slope)

    def offset_at(self, t_s: float) -> float | None:
        """Offset at companion time ``t_s`` (the fit is redone only when a sample arrives)."""
        if self._fit is None:
            return None
        t_ref, offset_s, skew = self._fit
        return offset_s + skew * (t_s - t_ref)

    def reset(self) -> None:
        self._samples.clear()
        self._fit = None


class ArrivalSync:
    """Offset bound from arrival times: the maximum of ``boot - arrival`` over the last
    ``window`` samples, kept as a monotonic deque (O(1) per sample: it is read on every IMU
    sample while no TIMESYNC estimate exists)."""

    def __init__(self, window: int = 200) -> None:
        self.window = window
        self._count = 0
        self._candidates: deque[tuple[int, float]] = deque()  # (index, bound), bounds decreasing

    def add(self, time_boot_s: float, arrival_s: float) -> None:
        bound = time_boot_s - arrival_s
        while self._candidates and self._candidates[-1][1] <= bound:
            self._candidates.pop()
        self._candidates.append((self._count, bound))
        self._count += 1
        if self._candidates[0][0] <= self._count - 1 - self.window:
            self._candidates.popleft()

    def offset_s(self) -> float | None:
        return self._candidates[0][1] if self._candidates else None

    def reset(self) -> None:
        self._candidates.clear()
        self._count = 0


class TimeMapper:
    """Maps autopilot boot time to the companion clock; a TIMESYNC offset that falls back by
    more than ``reboot_threshold_s`` reveals a reboot."""

    def __init__(self, reboot_threshold_s: float = 1.0) -> None:
        self.timesync = TimeSync()
        self.arrival = ArrivalSync()
        self.reboot_threshold_s = reboot_threshold_s

    def observe_sync(self, ts1_s: float, tc1_s: float, t_recv_s: float,
                     reboot_allowed: Callable[[], bool] = lambda: True) -> bool:
        """Feed a TIMESYNC reply; True when its offset reveals a reboot (state reset). An offset
        that fell back while ``reboot_allowed()`` says no is dropped, the mapping kept."""
        previous = self.timesync.latest()
        sample = self.timesync.add_exchange(ts1_s, tc1_s, t_recv_s)
        if sample is None or previous is None:
            return False
        if sample.offset_s < previous.offset_s - self.reboot_threshold_s:
            if not reboot_allowed():
                self.timesync.discard_latest()
                return False
            self.reset()
            self.timesync.add_exchange(ts1_s, tc1_s, t_recv_s)
            return True
        return False

    def observe(self, time_boot_s: float, arrival_s: float) -> None:
        """Feed a current boot-time stamp (one ``companion.mavlink.reboot`` accepted)."""
        self.arrival.add(time_boot_s, arrival_s)

    def offset_s(self, t_s: float | None = None) -> float | None:
        """boot - companion offset (at companion time ``t_s``, default the latest sample)."""
        latest = self.timesync.latest()
        if latest is None:
            return self.arrival.offset_s()
        return self.timesync.offset_at(latest.t_s if t_s is None else t_s)

    @property
    def synced(self) -> bool:
        """True once a TIMESYNC round trip backs the mapping (not just arrival times)."""
        return self.timesync.best() is not None

    def to_companion(self, time_boot_s: float, arrival_s: float) -> float:
        """Companion time of an autopilot stamp; never later than its arrival."""
        offset = self.offset_s(arrival_s)
        if offset is None:
            return arrival_s
        return min(time_boot_s - offset, arrival_s)

    def reset(self) -> None:
        self.timesync.reset()
        self.arrival.reset()
