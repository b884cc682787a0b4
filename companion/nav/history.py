"""Delayed-measurement history: snapshots of the filter and what it applied after each.

Each covariance epoch stores a snapshot (nominal state, biases, P) followed by the raw IMU
increments and updates applied after it, for ``max_delay_s``. A measurement stamped before
the current time rewinds to the last snapshot at or before its stamp, re-runs the recorded
IMU samples up to the stamp, fuses it there and re-runs the rest (IMU samples and the updates
fused meanwhile, re-gated against the new state). That is the filter the measurement would
have had on time, to within one IMU interval of the stamp; the cost is one re-run of at most
``max_delay_s`` of IMU data, and at most ``HISTORY_MAX_EVENTS`` events, per late fix.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from companion.nav.augmented import AugmentedEstimate

EPS_T = 1e-6  # s: stamps this close are the same instant
# Bounds on the work one late measurement can cause (it replays the events after its epoch's
# snapshot). A covariance epoch normally holds its cov_interval_s of IMU samples (20 at 400 Hz)
# and a few updates; an update resets the covariance clock, so measurements at every sample
# (a telemetry log sped up by its wall-clock stamps) kept one epoch open for ever and every
# rewind replayed all of it. An epoch this full is closed (``epoch_full``), and the history
# never holds more events than the total: an older stamp is then too late.
EPOCH_MAX_EVENTS = 64
HISTORY_MAX_EVENTS = 1024


@dataclass(slots=True)  # not frozen: built at every covariance epoch, frozen costs 4x more
class Snapshot:
    """The filter at a covariance epoch: what a rewind restores (never changed once made)."""

    t_s: float
    ins: tuple  # Strapdown.snapshot()
    ba: tuple[float, float, float]
    bg: tuple[float, float, float]
    p: np.ndarray  # a copy: P is replaced by updates, the snapshot keeps its own
    last_p_t_s: float  # time of the last covariance propagation
    f_ned: np.ndarray  # mean specific force (NED) of the last covariance interval
    augmented: AugmentedEstimate


class Event(Protocol):
    """Something the filter applied after a snapshot, replayed in time order."""

    t_s: float  # filter time it was applied at


@dataclass(slots=True)  # not frozen: built for every IMU sample, and frozen costs 3x more
class ImuStep:
    """One IMU sample's raw increments (bias-corrected anew on a replay)."""

    t_s: float
    dtheta: tuple[float, float, float]
    dvel: tuple[float, float, float]
    dt: float


@dataclass(slots=True)
class ImuGap:
    """An IMU outage the filter coasted over (a time-base reset)."""

    t_s: float  # the first sample after the outage
    gap_s: float  # the time since the sample before it


@dataclass(slots=True)
class _Epoch:
    """A snapshot and the events applied after it, in order."""

    snapshot: Snapshot
    events: list[Event] = field(default_factory=list)


class History:
    """Epochs (a snapshot and the events after it) over the last ``max_delay_s``."""

    def __init__(self, max_delay_s: float) -> None:
        self.max_delay_s = max_delay_s
        self._epochs: deque[_Epoch] = deque()
        self._events = 0  # in all epochs
        self.replayed = 0  # events handed back by rewinds, in all: the work late fixes cost

    def clear(self) -> None:
        self._epochs.clear()
        self._events = 0

    @property
    def epoch_full(self) -> bool:
        """Whether the open epoch holds ``EPOCH_MAX_EVENTS``: the filter opens a new one."""
        return bool(self._epochs) and len(self._epochs[-1].events) >= EPOCH_MAX_EVENTS

    def open_epoch(self, snapshot: Snapshot) -> None:
        """Start an epoch; drop the oldest ones that no measurement within ``max_delay_s``
        needs (it rewinds to the last snapshot at or before its stamp)."""
        self._epochs.append(_Epoch(snapshot))
        horizon = snapshot.t_s - self.max_delay_s
        while len(self._epochs) > 1 and (self._epochs[1].snapshot.t_s < horizon
                                         or self._events > HISTORY_MAX_EVENTS):
            self._events -= len(self._epochs.popleft().events)

    def record(self, event: Event) -> None:
        self._epochs[-1].events.append(event)
        self._events += 1

    def rewind(self, t_s: float) -> tuple[Snapshot, list[Event], list[Event]] | None:
        """The last snapshot at or before ``t_s`` and the events since, split into those up to
        ``t_s`` (replayed before the late measurement) and after it; None when ``t_s`` is older
        than the history. The history is cut back to that snapshot: the replay records anew."""
        for start in range(len(self._epochs) - 1, -1, -1):
            if self._epochs[start].snapshot.t_s <= t_s + EPS_T:
                break
        else:
            return None
        events = [ev for epoch in list(self._epochs)[start:] for ev in epoch.events]
        snapshot = self._epochs[start].snapshot
        while len(self._epochs) > start:
            self._events -= len(self._epochs.pop().events)
        self._epochs.append(_Epoch(snapshot))
        self.replayed += len(events)
        split = next((i for i, ev in enumerate(events) if ev.t_s > t_s + EPS_T), len(events))
        return snapshot, events[:split], events[split:]
