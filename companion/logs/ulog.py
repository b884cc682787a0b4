"""PX4 ULog through pyulog: sensor_combined (IMU, body FRD, SI), vehicle_gps_position or
sensor_gps, vehicle_air_data (the barometer), vehicle_attitude, and vehicle_local_position /
vehicle_global_position as the reference.

Heights: PX4 logs GNSS altitude both MSL and ellipsoidal; the geoid undulation ``N`` is taken
from their difference (median over the log) and applied to the reference's MSL heights, so GNSS
and reference are both ellipsoidal (docs/conventions.md). pyulog keeps what it parsed of a damaged
file but does not say where; a framing scan of the message headers (ULog spec: uint16 size,
uint8 type, payload) finds the byte offset of the first damage and a truncated tail.
"""

from __future__ import annotations

import contextlib
import io
import math
import re
import struct
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from companion.logs.gnss_lag import px4_lag_s
from companion.logs.instances import choose_gnss
from companion.logs.model import (
    AttitudeSample,
    BaroSample,
    LogData,
    LogError,
    ParseIssue,
    Reference,
    attitude_deg_at,
    finalize_imu,
    sort_by_time,
)
from companion.logs.ulog_topics import MESSAGE_TYPES, instances, mend, mend_definitions
from companion.nav.earth import ned_to_geodetic
from companion.nav.rotations import quat_to_euler
from companion.types import GnssFix

ULOG_MAGIC = b"ULog\x01\x12\x35"
ULOG_HEADER_LEN = 16
GPS_TOPICS = ("vehicle_gps_position", "sensor_gps")


def scan_framing(blob: bytes) -> list[ParseIssue]:
    """Walk the ULog message headers; report the first broken frame and a truncated tail."""
    issues: list[ParseIssue] = []
    offset, index = ULOG_HEADER_LEN, 0
    while offset + 3 <= len(blob):
        size, kind = struct.unpack_from("<HB", blob, offset)
        if kind not in MESSAGE_TYPES:
            issues.append(ParseIssue(f"byte {offset} (message {index})",
                                     f"damaged data (message type 0x{kind:02x}); pyulog resumed "
                                     "at the next sync marker"))
            return issues
        if offset + 3 + size > len(blob):
            issues.append(ParseIssue(f"byte {offset} (message {index})",
                                     f"log ends inside a message ({len(blob) - offset} of "
                                     f"{size + 3} bytes): truncated"))
            return issues
        offset += 3 + size
        index += 1
    if offset != len(blob):
        issues.append(ParseIssue(f"byte {offset}", "log ends inside a message header: truncated"))
    return issues


@contextlib.contextmanager
def _fields_of(topic: str, without: str, issues: list[ParseIssue]) -> Iterator[None]:
    """A topic whose (damaged) definition lacks a field the reader takes is left out, said:
    one flipped bit in a field name must cost that topic, not the file."""
    try:
        yield
    except KeyError as exc:
        issues.append(ParseIssue(f"topic {topic}", f"field {exc} missing: {without}"))


def _field(d: dict[str, np.ndarray], *names: str) -> np.ndarray | None:
    return next((d[n] for n in names if n in d), None)


def _dataset(topics: list, name: str) -> dict[str, np.ndarray] | None:
    """The lowest instance of topic ``name`` with data, None without one."""
    found = instances(topics, name)
    return found[min(found)] if found else None


def _gnss_streams(topics: list, undulation_m: float | None, fallback_undulation_m: float,
                  issues: list[ParseIssue], lag_s: float) -> tuple[list[GnssFix], float | None]:
    """The healthiest receiver's fixes (``companion.logs.instances``), stamped ``lag_s`` before
    their log time (``companion.logs.gnss_lag``), and its undulation; the choice is an issue
    when the log has several receivers."""
    for topic in GPS_TOPICS:
        found = instances(topics, topic)
        if found:
            break
    else:
        issues.append(ParseIssue("vehicle_gps_position", "topic missing: no GNSS"))
        return [], None
    streams: dict[int, tuple[list[GnssFix], float]] = {}
    for multi_id, d in found.items():
        with _fields_of(f"{topic} instance {multi_id}", "instance skipped", issues):
            streams[multi_id] = _gnss(d, undulation_m, fallback_undulation_m, lag_s)
    if not streams:
        return [], None
    best, why = choose_gnss({i: f for i, (f, _) in streams.items()})
    if len(found) > 1:
        issues.append(ParseIssue(topic, f"using {why}"))
    return streams[best]


def _gnss(d: dict[str, np.ndarray], undulation_m: float | None,
          fallback_undulation_m: float, lag_s: float) -> tuple[list[GnssFix], float]:
    """GNSS fixes; returns the undulation used (from alt_ellipsoid - alt when the log has both)."""
    t = d["timestamp"].astype(float) * 1e-6 - lag_s
    lat = _field(d, "latitude_deg")
    lat = lat.astype(float) if lat is not None else d["lat"].astype(float) * 1e-7
    lon = _field(d, "longitude_deg")
    lon = lon.astype(float) if lon is not None else d["lon"].astype(float) * 1e-7
    msl = _field(d, "altitude_msl_m")
    msl = msl.astype(float) if msl is not None else d["alt"].astype(float) * 1e-3
    ell = _field(d, "altitude_ellipsoid_m")
    if ell is None and "alt_ellipsoid" in d:
        ell = d["alt_ellipsoid"].astype(float) * 1e-3
    if undulation_m is None:
        diff = (ell - msl) if ell is not None else np.array([])
        diff = diff[np.isfinite(diff) & (np.abs(diff) < 150.0) & (ell != 0.0)] \
            if len(diff) else diff
        undulation_m = float(np.median(diff)) if len(diff) else fallback_undulation_m
    vel = np.column_stack([d["vel_n_m_s"], d["vel_e_m_s"], d["vel_d_m_s"]]).astype(float)
    if "vel_ned_valid" in d:
        vel[d["vel_ned_valid"] == 0] = np.nan
    speed_sd = _field(d, "s_variance_m_s")
    fixes = [
        GnssFix(
            t_s=float(t[i]), lat_deg=float(lat[i]), lon_deg=float(lon[i]),
            height_m=float(msl[i]) + undulation_m, vel_ned_mps=vel[i].copy(),
            sigma_h_m=float(d["eph"][i]), sigma_v_m=float(d["epv"][i]),
            sigma_vel_mps=float(speed_sd[i]) if speed_sd is not None else math.nan,
            fix_type=int(d["fix_type"][i]),
            satellites=int(d["satellites_used"][i]) if "satellites_used" in d else 0,
        )
        for i in range(len(t))
    ]
    return fixes, undulation_m


def _quaternions(d: dict[str, np.ndarray]) -> np.ndarray:
    return np.column_stack([d[f"q[{i}]"] for i in range(4)]).astype(float)


def _local_reference(lp: dict[str, np.ndarray], undulation_m: float,
                     euler_at: Callable[[np.ndarray], np.ndarray]) -> Reference:
    """Rows placed by their reference point where PX4 had one (``xy_valid`` and a set
    ``ref_lat/ref_lon``); elsewhere position is NaN but velocity and attitude still compare."""
    t = lp["timestamp"].astype(float) * 1e-6
    n = len(t)
    lat, lon, h = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
    ref = np.column_stack([lp["ref_lat"], lp["ref_lon"], lp["ref_alt"]]).astype(float)
    ned = np.column_stack([lp["x"], lp["y"], lp["z"]]).astype(float)
    placed = (lp["xy_valid"] != 0) & (lp["z_valid"] != 0) & ((ref[:, 0] != 0) | (ref[:, 1] != 0))
    for i in np.flatnonzero(placed):
        origin = (math.radians(ref[i, 0]), math.radians(ref[i, 1]), ref[i, 2] + undulation_m)
        la, lo, hh = ned_to_geodetic(ned[i], origin)
        lat[i], lon[i], h[i] = math.degrees(la), math.degrees(lo), hh
    vel = np.column_stack([lp["vx"], lp["vy"], lp["vz"]]).astype(float)
    vel[lp["v_xy_valid"] == 0, :2] = np.nan
    vel[lp["v_z_valid"] == 0, 2] = np.nan
    return Reference("vehicle_local_position", t, lat, lon, h, vel, euler_at(t))


def _reference(topics: list, undulation_m: float,
               attitude: list[AttitudeSample]) -> Reference | None:
    """vehicle_local_position (valid rows, placed by its reference point), else global."""
    def euler_at(t: np.ndarray) -> np.ndarray:
        return attitude_deg_at(attitude, t, max_gap_s=0.1)

    lp = _dataset(topics, "vehicle_local_position")
    if lp is not None and len(lp["timestamp"]):
        return _local_reference(lp, undulation_m, euler_at)
    gp = _dataset(topics, "vehicle_global_position")
    if gp is not None and len(gp["timestamp"]):
        t = gp["timestamp"].astype(float) * 1e-6
        return Reference("vehicle_global_position", t, gp["lat"].astype(float),
                         gp["lon"].astype(float), gp["alt"].astype(float) + undulation_m,
                         np.full((len(t), 3), np.nan), euler_at(t))
    return None


def read_ulog(path: str | Path, undulation_m: float | None = None,
              fallback_undulation_m: float = 0.0,
              progress: Callable[[float], None] | None = None) -> LogData:
    """Read a ULog; ``undulation_m`` None = from the log's own MSL/ellipsoid heights."""
    from pyulog import ULog
    from pyulog.core import ULogException

    path = Path(path)
    blob = path.read_bytes()
    if not blob.startswith(ULOG_MAGIC):
        raise LogError(f"{path}: not a ULog file (first bytes {blob[:7].hex() or 'empty'})")
    data = LogData(format="ulog", path=str(path))
    chatter = io.StringIO()
    with contextlib.redirect_stdout(chatter), contextlib.redirect_stderr(chatter):
        try:
            mended, wanted = mend_definitions(blob, ULOG_HEADER_LEN, data.issues)
            ulog = ULog(io.BytesIO(mended), wanted, disable_str_exceptions=True)
        except (ULogException, struct.error, ValueError, IndexError) as exc:
            raise LogError(f"{path}: ULog header unreadable: {exc}") from exc
    if progress is not None:
        progress(0.5)
    data.issues += scan_framing(blob)
    for offset in re.findall(r"Found sync at (\d+)", chatter.getvalue()):
        data.issues.append(ParseIssue(f"byte {offset}", "reading resumed at a sync marker"))
    for dropout in ulog.dropouts:
        data.issues.append(ParseIssue(f"t {dropout.timestamp * 1e-6:.3f} s",
                                      f"logger dropout of {dropout.duration} ms"))
    topics = mend(ulog.data_list, data.issues)
    data.messages = sum(len(d.data["timestamp"]) for d in topics)
    sc = _dataset(topics, "sensor_combined")  # the autopilot's selected IMU, one instance
    if sc is not None and len(sc["timestamp"]):
        with _fields_of("sensor_combined", "no IMU", data.issues):
            t = sc["timestamp"].astype(float) * 1e-6
            accel = np.column_stack([sc[f"accelerometer_m_s2[{i}]"] for i in range(3)])
            gyro = np.column_stack([sc[f"gyro_rad[{i}]"] for i in range(3)])
            data.imu = finalize_imu(t, accel, gyro, data.issues, "sensor_combined")
    else:
        data.issues.append(ParseIssue("sensor_combined", "topic missing: no IMU"))
    lag_s, lag_why = px4_lag_s(ulog.initial_parameters)
    fixes, used_n = _gnss_streams(topics, undulation_m, fallback_undulation_m, data.issues,
                                  lag_s)
    if used_n is None:
        used_n = fallback_undulation_m if undulation_m is None else undulation_m
    data.gnss = sort_by_time(fixes, data.issues, "gps")
    air = _dataset(topics, "vehicle_air_data")  # the barometer PX4's EKF2 fuses
    if air is not None:
        with _fields_of("vehicle_air_data", "no barometer", data.issues):
            t = air["timestamp"].astype(float) * 1e-6
            alt = air["baro_alt_meter"].astype(float)
            data.baro = sort_by_time([BaroSample(float(t[i]), float(alt[i]))
                                      for i in range(len(t)) if math.isfinite(alt[i])],
                                     data.issues, "vehicle_air_data")
    va = _dataset(topics, "vehicle_attitude")
    if va is not None:
        with _fields_of("vehicle_attitude", "no attitude", data.issues):
            t = va["timestamp"].astype(float) * 1e-6
            q = _quaternions(va)
            data.attitude = [AttitudeSample(float(t[i]), quat_to_euler(q[i]))
                             for i in range(len(t)) if np.all(np.isfinite(q[i]))]
    with _fields_of("vehicle_local_position / vehicle_global_position", "no reference",
                    data.issues):
        data.reference = _reference(topics, used_n, data.attitude)
    data.meta.update(undulation_m=used_n, corrupt=bool(ulog.file_corruption),
                     gnss_lag=f"{lag_s:.2f} s ({lag_why})",
                     topics=sorted({d.name for d in topics}))
    return data
