"""What a log reader returns: time-ordered sensor streams, the reference solution, and problems.

Every reader (DataFlash, ULog, tlog, CSV, RTKLIB) fills the same ``LogData`` so replay, the
report and the benchmark never care where the samples came from. Times are the log's own clock
in seconds (autopilot time since boot, or GPST seconds for RTKLIB files): replay uses it as the
companion clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from companion.types import BaroSample, GnssFix, ImuSample, SpeedSample


class LogError(ValueError):
    """Nothing usable could be read from a log (the message says what and where)."""


@dataclass(frozen=True, slots=True)
class ParseIssue:
    """One problem met while reading: ``where`` is a byte offset or message index."""

    where: str
    what: str

    def __str__(self) -> str:
        return f"{self.where}: {self.what}"


class TalliedIssues:
    """Issues of one kind: the first ``listed`` go into ``issues`` as met, ``close`` adds the
    total when there were more, so a badly damaged file does not bury the rest of the list."""

    def __init__(self, issues: list[ParseIssue], kind: str, listed: int = 5) -> None:
        self.issues = issues
        self.kind = kind
        self.listed = listed
        self.count = 0

    def add(self, where: str, what: str) -> None:
        self.count += 1
        if self.count <= self.listed:
            self.issues.append(ParseIssue(where, what))

    def close(self, where: str) -> None:
        if self.count > self.listed:
            self.issues.append(ParseIssue(where, f"{self.count} {self.kind} in all"))


@dataclass(slots=True)
class AttitudeSample:
    """The autopilot's own attitude estimate (roll, pitch, yaw rad), used to start the filter."""

    t_s: float
    euler_rad: np.ndarray


def attitude_deg_at(attitude: list[AttitudeSample], t_s: np.ndarray, max_gap_s: float
                    ) -> np.ndarray:
    """(n, 3) roll, pitch, yaw in degrees of the first attitude sample at or after each time
    (the last one after the end), NaN where it is more than ``max_gap_s`` away."""
    t_s = np.asarray(t_s, dtype=float)
    out = np.full((len(t_s), 3), np.nan)
    if not attitude:
        return out
    att_t = np.array([a.t_s for a in attitude])
    idx = np.clip(np.searchsorted(att_t, t_s), 0, len(att_t) - 1)
    near = np.abs(att_t[idx] - t_s) <= max_gap_s
    out[near] = np.degrees(np.array([a.euler_rad for a in attitude]))[idx[near]]
    return out


@dataclass(slots=True)
class Reference:
    """A reference trajectory to compare with (autopilot EKF output or RTK truth).

    Arrays share one time axis; a quantity the source does not give is NaN. Heights are on the
    same datum as the log's GNSS heights, so differences are meaningful.
    """

    source: str
    t_s: np.ndarray
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    height_m: np.ndarray
    vel_ned_mps: np.ndarray  # (n, 3)
    euler_deg: np.ndarray  # (n, 3) roll, pitch, yaw

    def __len__(self) -> int:
        return len(self.t_s)


@dataclass(slots=True)
class LogData:
    """Everything one log gave, time-ordered, with the problems met while reading it."""

    format: str
    path: str
    imu: list[ImuSample] = field(default_factory=list)
    gnss: list[GnssFix] = field(default_factory=list)
    baro: list[BaroSample] = field(default_factory=list)
    attitude: list[AttitudeSample] = field(default_factory=list)
    speed: list[SpeedSample] = field(default_factory=list)  # wheel speeds (--speed CSV)
    reference: Reference | None = None
    issues: list[ParseIssue] = field(default_factory=list)
    messages: int = 0
    meta: dict[str, object] = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        """Span of the IMU stream (0 when it has fewer than two samples)."""
        return self.imu[-1].t_s - self.imu[0].t_s if len(self.imu) > 1 else 0.0

    def summary(self) -> str:
        ref = f"{self.reference.source} ({len(self.reference)})" if self.reference else "none"
        return (f"{self.format} {self.path}: {len(self.imu)} IMU, {len(self.gnss)} GNSS, "
                f"{len(self.baro)} baro, {len(self.speed)} wheel speed, reference {ref}, "
                f"{self.duration_s:.1f} s, {len(self.issues)} issue(s)")


def finalize_imu(times_s: np.ndarray, accel_mps2: np.ndarray, gyro_radps: np.ndarray,
                 issues: list[ParseIssue], source: str) -> list[ImuSample]:
    """Sort, drop duplicate or non-finite epochs (counted), and set each sample's ``dt_s``.

    The first sample's interval is the median interval, so its increment is not zero-length.
    """
    t = np.asarray(times_s, dtype=float)
    a = np.asarray(accel_mps2, dtype=float).reshape(-1, 3)
    g = np.asarray(gyro_radps, dtype=float).reshape(-1, 3)
    ok = np.isfinite(t) & np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(g), axis=1)
    if not np.all(ok):
        issues.append(ParseIssue(source, f"{int((~ok).sum())} IMU sample(s) not finite, dropped"))
    t, a, g = t[ok], a[ok], g[ok]
    order = np.argsort(t, kind="stable")
    t, a, g = t[order], a[order], g[order]
    if len(t) == 0:
        return []
    keep = np.concatenate(([True], np.diff(t) > 0.0))
    if not np.all(keep):
        issues.append(ParseIssue(source, f"{int((~keep).sum())} IMU sample(s) with a repeated "
                                         "time stamp, dropped"))
    t, a, g = t[keep], a[keep], g[keep]
    dt = np.diff(t)
    first_dt = float(np.median(dt)) if len(dt) else 0.0
    dts = np.concatenate(([first_dt], dt))
    return [ImuSample(float(t[i]), a[i].copy(), g[i].copy(), float(dts[i])) for i in range(len(t))]


def sort_by_time(items: list, issues: list[ParseIssue], source: str) -> list:
    """Time-order samples that carry ``t_s``, dropping non-finite times (counted)."""
    good = [s for s in items if math.isfinite(s.t_s)]
    if len(good) != len(items):
        issues.append(ParseIssue(source, f"{len(items) - len(good)} sample(s) without a time"))
    return sorted(good, key=lambda s: s.t_s)
