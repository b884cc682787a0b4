"""ArduPilot DataFlash (.BIN) logs through pymavlink's DFReader: IMU, GPS(+GPA), BARO, ATT and
the autopilot's own EKF solution (XKF1 for EKF3, NKF1 for EKF2) as the reference.

DFReader resynchronises silently over damaged bytes; the reader notices every jump of the read
offset larger than the message it returned and records the byte offset and how much was
skipped, and a tail shorter than a message (a truncated log). Units as logged: IMU m/s^2 and
rad/s body FRD, GPS lat/lon deg and altitude m MSL, EKF position m NED from the EKF origin
(ORGN type 0), velocity m/s, angles deg.
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import os
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from companion.logs.model import (
    AttitudeSample,
    BaroSample,
    LogData,
    LogError,
    ParseIssue,
    Reference,
    finalize_imu,
    sort_by_time,
)
from companion.mavlink._pymavlink import mavutil  # noqa: F401  (selects MAVLink 2 first)
from companion.nav.earth import ned_to_geodetic
from companion.types import GnssFix

log = logging.getLogger(__name__)

DATAFLASH_MAGIC = b"\xa3\x95"
EKF_MESSAGES = ("XKF1", "NKF1")  # EKF3 first: a log with both runs EKF3 as primary by default


@contextlib.contextmanager
def _quiet_native_stderr():
    """Silence file descriptor 2 while DFReader's native indexer prints one line per bad byte.

    The damage is reported in ``issues`` instead (byte offsets), so nothing is lost.
    """
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _gnss_fix(m: object, gpa: object | None, undulation_m: float) -> GnssFix:
    speed = float(m.Spd)
    course = math.radians(float(m.GCrs))
    vel = np.array([speed * math.cos(course), speed * math.sin(course), float(m.VZ)])
    sigma_h = sigma_v = sigma_vel = math.nan
    if gpa is not None:
        sigma_h = float(gpa.HAcc) if float(gpa.HAcc) > 0 else math.nan
        sigma_v = float(gpa.VAcc) if float(gpa.VAcc) > 0 else math.nan
        sigma_vel = float(gpa.SAcc) if float(gpa.SAcc) > 0 else math.nan
    return GnssFix(
        t_s=m.TimeUS * 1e-6,
        lat_deg=float(m.Lat),
        lon_deg=float(m.Lng),
        height_m=float(m.Alt) + undulation_m,
        vel_ned_mps=vel,
        sigma_h_m=sigma_h,
        sigma_v_m=sigma_v,
        sigma_vel_mps=sigma_vel,
        fix_type=int(m.Status),
        satellites=int(m.NSats),
    )


def _is_imu(m: object, name: str, instance: int) -> bool:
    """Newer logs tag every IMU message with its instance ``I``; older ones use IMU2, IMU3."""
    if name == "IMU":
        return int(getattr(m, "I", 0)) == instance
    return instance > 0 and name == f"IMU{instance + 1}"


def _ekf_core(m: object) -> int:
    """XKF1 carries its core in ``C``; NKF1 is always core 0 (core 1 logs as NKF6)."""
    return int(getattr(m, "C", 0))


def read_dataflash(path: str | Path, undulation_m: float = 0.0, imu_instance: int = 0,
                   progress: Callable[[float], None] | None = None) -> LogData:
    """Read a DataFlash log; damaged parts are skipped and listed in ``issues``.

    ``imu_instance`` picks IMU (0), IMU2 (1)...; newer logs put the instance in ``I``.
    Raises LogError when the file is not a DataFlash log at all.
    """
    from pymavlink import DFReader

    path = Path(path)
    with open(path, "rb") as fh:
        head = fh.read(2)
    if head != DATAFLASH_MAGIC:
        raise LogError(f"{path}: not a DataFlash log (first bytes {head.hex() or 'empty'})")
    data = LogData(format="dataflash", path=str(path))
    chatter = io.StringIO()
    with (contextlib.redirect_stdout(chatter), contextlib.redirect_stderr(chatter),
          _quiet_native_stderr()):
        try:
            reader = DFReader.DFReader_binary(str(path), zero_time_base=False)
        except Exception as exc:  # DFReader raises bare exceptions on broken indexes
            raise LogError(f"{path}: DataFlash index failed: {exc}") from exc
        _read_messages(reader, data, undulation_m, imu_instance, progress)
    for line in chatter.getvalue().splitlines()[:20]:
        log.debug("DFReader: %s", line)
    return data


# the autopilot's attitude (ATT) is of the IMU frame rotated by this roll, pitch, yaw (rad)
AHRS_TRIM_PARAMS = ("AHRS_TRIM_X", "AHRS_TRIM_Y", "AHRS_TRIM_Z")


def _read_messages(reader: object, data: LogData, undulation_m: float, imu_instance: int,
                   progress: Callable[[float], None] | None) -> None:
    imu_name = f"IMU instance {imu_instance}"
    imu_t, imu_a, imu_g = [], [], []
    gnss_msgs: list[object] = []
    gpa_by_time: dict[int, object] = {}
    ekf: dict[str, list[object]] = {name: [] for name in EKF_MESSAGES}
    origin: tuple[float, float, float] | None = None
    trim = [0.0, 0.0, 0.0]
    index = 0
    while True:
        before = reader.offset
        try:
            m = reader.recv_msg()
        except Exception as exc:  # a damaged message DFReader could not step over
            data.issues.append(ParseIssue(f"byte {before}", f"unreadable message ({exc}); "
                                                            "reading stopped"))
            break
        if m is None:
            break
        index += 1
        length = m.fmt.len
        if reader.offset - before > length:
            data.issues.append(ParseIssue(
                f"byte {before} (message {index})",
                f"{reader.offset - before - length} damaged byte(s) skipped"))
        if progress is not None and index % 5000 == 0:
            progress(reader.offset / max(reader.data_len, 1))
        name = m.get_type()
        if _is_imu(m, name, imu_instance):
            imu_t.append(m.TimeUS * 1e-6)
            imu_a.append((m.AccX, m.AccY, m.AccZ))
            imu_g.append((m.GyrX, m.GyrY, m.GyrZ))
        elif name == "GPS" and int(getattr(m, "I", 0)) == 0:
            gnss_msgs.append(m)
        elif name == "GPA" and int(getattr(m, "I", 0)) == 0:
            gpa_by_time[int(m.TimeUS)] = m
        elif name == "BARO" and int(getattr(m, "I", 0)) == 0:
            data.baro.append(BaroSample(m.TimeUS * 1e-6, float(m.Alt)))
        elif name == "ATT":
            data.attitude.append(AttitudeSample(m.TimeUS * 1e-6, np.radians(
                [float(m.Roll), float(m.Pitch), float(m.Yaw)])))
        elif name in EKF_MESSAGES and _ekf_core(m) == 0:
            ekf[name].append(m)
        elif name == "PARM" and m.Name in AHRS_TRIM_PARAMS:
            trim[AHRS_TRIM_PARAMS.index(m.Name)] = float(m.Value)
        elif name == "ORGN" and int(m.Type) == 0 and origin is None:
            origin = (math.radians(float(m.Lat)), math.radians(float(m.Lng)),
                      float(m.Alt) + undulation_m)
    data.messages = index
    tail = reader.data_len - reader.offset
    if tail > 0:
        data.issues.append(ParseIssue(f"byte {reader.offset}",
                                      f"log ends inside a message ({tail} byte(s) left): "
                                      "truncated"))
    data.imu = finalize_imu(np.array(imu_t), np.array(imu_a), np.array(imu_g), data.issues,
                            imu_name)
    fixes = [_gnss_fix(m, gpa_by_time.get(int(m.TimeUS)), undulation_m) for m in gnss_msgs]
    data.gnss = sort_by_time(fixes, data.issues, "GPS")
    data.baro = sort_by_time(data.baro, data.issues, "BARO")
    data.meta["imu"] = imu_name
    data.meta["ahrs_trim_rad"] = tuple(trim)
    source = next((name for name in EKF_MESSAGES if ekf[name]), None)
    if source is None:
        return
    if origin is None:
        data.issues.append(ParseIssue(source, "no EKF origin (ORGN) in the log: the EKF's "
                                              "positions cannot be placed; reference dropped"))
        return
    data.reference = _reference(source, ekf[source], origin)
    data.meta["ekf_origin_deg"] = (math.degrees(origin[0]), math.degrees(origin[1]), origin[2])


def _reference(source: str, msgs: list[object], origin: tuple[float, float, float]) -> Reference:
    """EKF NED position from the origin -> geodetic (WGS-84 tangent plane; ArduPilot's own
    spherical conversion differs by < 1 mm within 100 m of the origin)."""
    n = len(msgs)
    lat, lon, h = np.empty(n), np.empty(n), np.empty(n)
    for i, m in enumerate(msgs):
        la, lo, hh = ned_to_geodetic(np.array([m.PN, m.PE, m.PD], dtype=float), origin)
        lat[i], lon[i], h[i] = math.degrees(la), math.degrees(lo), hh
    return Reference(
        source=source,
        t_s=np.array([m.TimeUS * 1e-6 for m in msgs]),
        lat_deg=lat, lon_deg=lon, height_m=h,
        vel_ned_mps=np.array([[m.VN, m.VE, m.VD] for m in msgs], dtype=float),
        euler_deg=np.array([[m.Roll, m.Pitch, m.Yaw] for m in msgs], dtype=float),
    )
