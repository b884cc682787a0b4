"""RTKLIB files: ``.pos`` solutions (a reference trajectory) and an IMU CSV with its time tag.

Times are GPST seconds counted like RTKLIB's ``gtime_t`` (GPS calendar time read as if it were
UTC, seconds since 1970), so a ``.pos`` epoch and a time tag compare directly.

Time tag file (RTKLIB ``stream.c``, file streams with ``::T``): a 64-byte header whose last four
bytes are the start tick ``tick_f`` (ms), then the start time as uint32 seconds and a float64
fraction, then one record per write to the data file: uint32 ms since the start and uint32 file
position after the write. A row's arrival time is the tick of the first record whose position
covers its last byte.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from companion.logs.model import LogError
from companion.nav.earth import G0_MPS2

TAG_HEADER_LEN = 64
TAG_MAGIC = b"TIMETAG"


@dataclass(frozen=True, slots=True)
class PosSolution:
    """Columns of an RTKLIB .pos file (llh, with velocity when the file has it)."""

    t_s: np.ndarray
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    height_m: np.ndarray
    q: np.ndarray  # 1 fix, 2 float, 5 single
    sats: np.ndarray
    sd_neu_m: np.ndarray  # (n, 3)
    vel_ned_mps: np.ndarray  # (n, 3), NaN when absent
    sd_vel_neu_mps: np.ndarray  # (n, 3)


def _gpst_s(date: str, clock: str) -> float:
    day = datetime.strptime(date, "%Y/%m/%d").replace(tzinfo=UTC)
    h, m, s = clock.split(":")
    return day.timestamp() + int(h) * 3600 + int(m) * 60 + float(s)


def read_pos(path: str | Path) -> PosSolution:
    """Read an RTKLIB llh .pos file (velocity columns vn ve vu are converted to NED)."""
    rows = []
    with open(path) as fh:
        for line in fh:
            if line.startswith("%") or not line.strip():
                continue
            parts = line.split()
            try:
                rows.append([_gpst_s(parts[0], parts[1]), *(float(v) for v in parts[2:])])
            except (ValueError, IndexError) as exc:
                raise LogError(f"{path}: bad .pos row {line.strip()!r}") from exc
    if not rows:
        raise LogError(f"{path}: no solution rows")
    a = np.array(rows)
    n_cols = a.shape[1]
    vel = np.full((len(a), 3), np.nan)
    sd_vel = np.full((len(a), 3), np.nan)
    if n_cols >= 20:  # demo5 adds vn ve vu and their sigmas after age and ratio
        vel = a[:, 14:17] * np.array([1.0, 1.0, -1.0])
        sd_vel = a[:, 17:20]
    return PosSolution(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4].astype(int),
                       a[:, 5].astype(int), a[:, 6:9], vel, sd_vel)


@dataclass(frozen=True, slots=True)
class TimeTag:
    start_gpst_s: float
    tick_ms: np.ndarray  # since start
    file_pos: np.ndarray  # bytes written so far


def read_time_tag(path: str | Path) -> TimeTag:
    blob = Path(path).read_bytes()
    if not blob.startswith(TAG_MAGIC) or len(blob) < TAG_HEADER_LEN + 12:
        raise LogError(f"{path}: not an RTKLIB time tag file")
    seconds, fraction = struct.unpack_from("<Id", blob, TAG_HEADER_LEN)
    body = blob[TAG_HEADER_LEN + 12:]
    records = np.frombuffer(body[: len(body) // 8 * 8], dtype="<u4").reshape(-1, 2)
    return TimeTag(seconds + fraction, records[:, 0].astype(float), records[:, 1].astype(np.int64))


@dataclass(frozen=True, slots=True)
class TaggedImu:
    """IMU rows in sensor axes with their own clock and their arrival time from the tag."""

    t_imu_s: np.ndarray  # the IMU's own clock (s since power-up)
    arrival_gpst_s: np.ndarray  # when RTKLIB wrote the row (NaN where the tag has no record)
    accel_mps2: np.ndarray  # (n, 3) sensor axes
    gyro_radps: np.ndarray  # (n, 3)
    skipped_rows: int


def read_tagged_imu(csv_path: str | Path, line_ending_bytes: int | None = None) -> TaggedImu:
    """Read ``ax, ay, az [g], gx, gy, gz [deg/s], t [ms]`` rows and their tag arrival times.

    The tag counts bytes as written, so ``line_ending_bytes`` (2 for CRLF) matters when the file
    was re-saved with other line endings; None infers it from the tag's last file position.
    """
    csv_path = Path(csv_path)
    tag = read_time_tag(str(csv_path) + ".tag")
    raw = csv_path.read_bytes()
    lines = raw.split(b"\n")
    if lines and lines[-1] == b"":
        lines.pop()
    if line_ending_bytes is None:
        stripped = sum(len(x.rstrip(b"\r")) for x in lines)
        extra = (int(tag.file_pos[-1]) - stripped) / max(len(lines), 1) if len(tag.file_pos) else 1
        line_ending_bytes = 2 if extra > 1.5 else 1
    ends = np.cumsum([len(x.rstrip(b"\r")) + line_ending_bytes for x in lines])
    values, end_pos, skipped = [], [], 0
    for line, end in zip(lines, ends, strict=True):
        parts = line.split(b",")
        try:
            row = [float(v) for v in parts]
        except ValueError:
            skipped += 1
            continue
        if len(row) != 7 or not all(math.isfinite(v) for v in row):
            skipped += 1
            continue
        values.append(row)
        end_pos.append(end)
    if not values:
        raise LogError(f"{csv_path}: no IMU rows")
    a = np.array(values)
    idx = np.searchsorted(tag.file_pos, np.array(end_pos))
    arrival = np.full(len(a), np.nan)
    has = idx < len(tag.file_pos)
    arrival[has] = tag.start_gpst_s + tag.tick_ms[idx[has]] * 1e-3
    return TaggedImu(a[:, 6] * 1e-3, arrival, a[:, 0:3] * G0_MPS2, np.radians(a[:, 3:6]), skipped)


def fit_clock(t_imu_s: np.ndarray, arrival_gpst_s: np.ndarray) -> tuple[float, float, float]:
    """GPST = a + b * t_imu fitted to the earliest arrivals (lower envelope of the delays).

    Arrivals lag the sample by a varying transfer delay that is never negative, so a fit to
    all points is biased; the line through the per-second minima is not. Returns (a, b, the
    median delay above the line in s).
    """
    ok = np.isfinite(arrival_gpst_s)
    t, g = t_imu_s[ok], arrival_gpst_s[ok]
    bins = np.floor((t - t[0]) / 1.0).astype(int)
    keep = np.zeros(len(t), dtype=bool)
    order = np.lexsort((g - t, bins))
    first = np.concatenate(([True], np.diff(bins[order]) != 0))
    keep[order[first]] = True
    b, a = np.polyfit(t[keep], g[keep], 1)
    for _ in range(3):  # drop the bins that sit well above the line (bursty arrivals)
        resid = g[keep] - (a + b * t[keep])
        good = resid < np.percentile(resid, 75)
        b, a = np.polyfit(t[keep][good], g[keep][good], 1)
    return float(a), float(b), float(np.median(g - (a + b * t)))
