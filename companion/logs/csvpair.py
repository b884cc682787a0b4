"""The documented generic CSV pair (docs/replay.md), for logs from any source.

IMU file, one row per sample: ``t_s, ax, ay, az, gx, gy, gz`` (s; m/s^2 specific force and rad/s,
body FRD). GNSS file: ``t_s, lat_deg, lon_deg, alt_m`` (alt ellipsoidal, or MSL plus the
configured geoid undulation) with optional ``vn_mps, ve_mps, vd_mps, sigma_h_m, sigma_v_m``.
Wheel-speed file (ground vehicles, any log format): ``t_s, speed_mps, sigma_mps`` (signed forward
speed on the log's time axis, and its 1-sigma including any scale error).
Both need a header row naming the columns (any order; unknown columns are ignored; ``#`` starts
a comment line). A row that does not parse is skipped and counted with its line number.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from companion.logs.model import (
    LogData,
    LogError,
    ParseIssue,
    TalliedIssues,
    finalize_imu,
    sort_by_time,
)
from companion.types import GnssFix, SpeedSample

IMU_COLUMNS = ("t_s", "ax", "ay", "az", "gx", "gy", "gz")
GNSS_COLUMNS = ("t_s", "lat_deg", "lon_deg", "alt_m")
GNSS_OPTIONAL = ("vn_mps", "ve_mps", "vd_mps", "sigma_h_m", "sigma_v_m")
SPEED_COLUMNS = ("t_s", "speed_mps", "sigma_mps")


def _rows(path: Path, required: tuple[str, ...], optional: tuple[str, ...],
          issues: list[ParseIssue]) -> Iterator[dict[str, float]]:
    """Yield parsed rows as floats; bad rows become issues (the first few with line numbers)."""
    try:
        # undecodable bytes become U+FFFD: that row is then skipped and counted, not a traceback
        fh = open(path, newline="", encoding="utf-8", errors="replace")
    except OSError as exc:
        raise LogError(f"{path}: cannot read: {exc.strerror}") from exc
    with fh:
        lines = (line for line in fh if line.strip() and not line.lstrip().startswith("#"))
        reader = csv.reader(lines)
        header = [h.strip() for h in next(reader, [])]
        missing = [c for c in required if c not in header]
        if missing:
            raise LogError(f"{path}: header lacks column(s) {', '.join(missing)} "
                           f"(needs {', '.join(required)})")
        index = {c: header.index(c) for c in (*required, *optional) if c in header}
        bad = TalliedIssues(issues, "bad row(s) skipped")
        for row in reader:
            try:
                values = {c: float(row[i]) if row[i].strip() else math.nan
                          for c, i in index.items()}
            except (ValueError, IndexError):
                bad.add(f"{path.name} line {reader.line_num + 1}",
                        f"unparsable row {row!r}, skipped")
                continue
            if not all(math.isfinite(values[c]) for c in required):
                bad.count += 1  # in the total, not listed
                continue
            yield values
        bad.close(path.name)


def read_imu_csv(path: str | Path, issues: list[ParseIssue]) -> list:
    rows = list(_rows(Path(path), IMU_COLUMNS, (), issues))
    if not rows:
        return []
    arr = np.array([[r[c] for c in IMU_COLUMNS] for r in rows])
    return finalize_imu(arr[:, 0], arr[:, 1:4], arr[:, 4:7], issues, Path(path).name)


def read_gnss_csv(path: str | Path, issues: list[ParseIssue],
                  undulation_m: float = 0.0) -> list[GnssFix]:
    fixes = []
    for r in _rows(Path(path), GNSS_COLUMNS, GNSS_OPTIONAL, issues):
        if not (-90.0 <= r["lat_deg"] <= 90.0 and -180.0 <= r["lon_deg"] <= 180.0):
            issues.append(ParseIssue(Path(path).name, f"fix at t={r['t_s']} outside the globe"))
            continue
        fixes.append(GnssFix(
            t_s=r["t_s"], lat_deg=r["lat_deg"], lon_deg=r["lon_deg"],
            height_m=r["alt_m"] + undulation_m,
            vel_ned_mps=np.array([r.get(c, math.nan) for c in ("vn_mps", "ve_mps", "vd_mps")]),
            sigma_h_m=r.get("sigma_h_m", math.nan), sigma_v_m=r.get("sigma_v_m", math.nan)))
    return sort_by_time(fixes, issues, Path(path).name)


def read_speed_csv(path: str | Path, issues: list[ParseIssue]) -> list[SpeedSample]:
    """Wheel speeds; the filter refuses (and counts) out-of-range values and sigmas."""
    samples = [SpeedSample(r["t_s"], r["speed_mps"], r["sigma_mps"])
               for r in _rows(Path(path), SPEED_COLUMNS, (), issues)]
    return sort_by_time(samples, issues, Path(path).name)


def read_csv_pair(imu_path: str | Path, gnss_path: str | Path | None,
                  undulation_m: float = 0.0) -> LogData:
    """Read the IMU CSV and (optionally) the GNSS CSV into one LogData."""
    data = LogData(format="csv", path=str(imu_path))
    data.imu = read_imu_csv(imu_path, data.issues)
    if gnss_path is not None:
        data.gnss = read_gnss_csv(gnss_path, data.issues, undulation_m)
        data.meta["gnss_path"] = str(gnss_path)
    data.messages = len(data.imu) + len(data.gnss)
    return data
