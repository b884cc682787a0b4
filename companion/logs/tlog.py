"""MAVLink telemetry logs (.tlog: each packet preceded by its 8-byte big-endian arrival time in
microseconds) decoded exactly as a live link decodes them.

Every packet goes through ``companion.mavlink.link.MavlinkLink``'s own message handling, with the
log's arrival stamps as the link's clock: the same vehicle/source filtering, IMU message choice
(RAW_IMU / SCALED_IMU / HIGHRES_IMU), unit scaling, GPS time handling, reboot detection and
autopilot-to-companion time mapping as ``companion run``. The autopilot's GLOBAL_POSITION_INT and
ATTITUDE (its EKF) become the reference. Damaged packets are counted with their byte offsets.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from companion.logs.model import (
    AttitudeSample,
    LogData,
    LogError,
    ParseIssue,
    Reference,
    attitude_deg_at,
    sort_by_time,
)
from companion.mavlink._pymavlink import mavutil
from companion.mavlink.decode import AutopilotAttitude
from companion.mavlink.link import LinkEvent
from companion.mavlink.offline import OfflineLink
from companion.mavlink.options import LinkOptions
from companion.types import GnssFix, ImuSample

MAX_LISTED_BAD = 5


def read_tlog(path: str | Path, undulation_m: float = 0.0,
              progress: Callable[[float], None] | None = None) -> LogData:
    path = Path(path)
    size = path.stat().st_size
    if size < 8:
        raise LogError(f"{path}: too short for a tlog ({size} bytes)")
    conn = mavutil.mavlink_connection(str(path), robust_parsing=True, notimestamps=False)
    link = OfflineLink(LinkOptions(geoid_undulation_m=undulation_m))
    data = LogData(format="tlog", path=str(path))
    ref_rows: list[tuple[float, ...]] = []
    bad = 0
    index = 0
    while True:
        try:
            msg = conn.recv_msg()
        except Exception as exc:  # pymavlink raises on an unreadable packet
            data.issues.append(ParseIssue(f"byte {conn.f.tell()} (message {index})",
                                          f"unreadable packet ({exc}); reading stopped"))
            break
        if msg is None:
            break
        index += 1
        if msg.get_type() == "BAD_DATA":
            bad += 1
            if bad <= MAX_LISTED_BAD:
                data.issues.append(ParseIssue(f"byte ~{conn.f.tell()} (message {index})",
                                              "damaged packet skipped"))
            continue
        arrival_s = float(getattr(msg, "_timestamp", 0.0))
        link.receive(msg, arrival_s)
        if msg.get_type() == "GLOBAL_POSITION_INT" and link.connected:
            t = link.mapper.to_companion(msg.time_boot_ms * 1e-3, arrival_s)
            ref_rows.append((t, msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3 + undulation_m,
                             msg.vx * 1e-2, msg.vy * 1e-2, msg.vz * 1e-2))
        if progress is not None and index % 5000 == 0:
            progress(conn.f.tell() / size)
    if bad > MAX_LISTED_BAD:
        data.issues.append(ParseIssue(path.name, f"{bad} damaged packet(s) skipped in all"))
    leftover = conn.mav.buf_len()  # bytes the parser holds that never completed a packet
    if leftover > 0 or conn.f.tell() < size:
        at = min(conn.f.tell(), size) - leftover
        data.issues.append(ParseIssue(f"byte {at}", f"log ends inside a packet ({leftover} "
                                                    "byte(s) left): truncated"))
    data.messages = index
    _collect(link, data)
    data.reference = _reference(ref_rows, data.attitude)
    data.meta.update(imu_source=link.imu_source, autopilot=link.autopilot_kind(),
                     link_counters=dict(link.counters))
    return data


def _collect(link: OfflineLink, data: LogData) -> None:
    imu: list[ImuSample] = []
    gnss: list[GnssFix] = []
    for _, item in link.items:
        if isinstance(item, ImuSample):
            imu.append(item)
        elif isinstance(item, GnssFix):
            gnss.append(item)
        elif isinstance(item, AutopilotAttitude):
            data.attitude.append(AttitudeSample(item.t_s, np.asarray(item.euler_rad)))
        elif isinstance(item, LinkEvent) and item.kind in ("reboot", "imu_gap"):
            data.issues.append(ParseIssue(f"t {item.t_s:.3f} s", f"{item.kind} {item.detail}"))
    if imu and imu[0].dt_s <= 0.0 and len(imu) > 1:
        imu[0].dt_s = imu[1].t_s - imu[0].t_s
    data.imu = sort_by_time(imu, data.issues, "imu")
    data.gnss = sort_by_time(gnss, data.issues, "gnss")


def _reference(rows: list[tuple[float, ...]], attitude: list[AttitudeSample]) -> Reference | None:
    if not rows:
        return None
    a = np.array(rows)
    euler = attitude_deg_at(attitude, a[:, 0], max_gap_s=0.2)
    euler[:, 2] = np.where(np.isfinite(euler[:, 2]), euler[:, 2] % 360.0, math.nan)
    return Reference("GLOBAL_POSITION_INT", a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4:7], euler)
