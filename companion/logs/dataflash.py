"""ArduPilot DataFlash (.BIN) logs through pymavlink's DFReader: IMU, GPS (+GPA, or UBX3 in 3.x
logs), BARO, ATT and the autopilot's own EKF solution (XKF1 for EKF3, NKF1 for EKF2) as the
reference.

DFReader resynchronises silently over damaged bytes; the reader notices every jump of the read
offset larger than the message it returned and records the byte offset and how much was
skipped, and a tail shorter than a message (a truncated log). Units as logged: IMU m/s^2 and
rad/s body FRD, GPS lat/lon deg and altitude m MSL, EKF position m NED from the EKF origin
(ORGN type 0), velocity m/s, angles deg.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import logging
import math
import os
import sys
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.logs.clockrate import BootClock, measure_boot_clock, needs_rescale
from companion.logs.dataflash_formats import damaged_formats
from companion.logs.gnss_lag import DELAY_PARAMS, receiver_lag_s
from companion.logs.heading import measure_heading_offset
from companion.logs.instances import ImuHealth, choose_gnss, choose_imu
from companion.logs.model import (
    AttitudeSample,
    BaroSample,
    LogData,
    LogError,
    ParseIssue,
    Reference,
    TalliedIssues,
    attitude_deg_at,
    finalize_imu,
    sort_by_time,
)
from companion.mavlink._pymavlink import mavutil  # noqa: F401  (selects MAVLink 2 first)
from companion.nav.earth import ned_to_geodetic
from companion.types import GnssFix

log = logging.getLogger(__name__)

DATAFLASH_MAGIC = b"\xa3\x95"
EKF_MESSAGES = ("XKF1", "NKF1", "EKF1")  # EKF3 first: a log with both runs EKF3 as primary
# the autopilot's geodetic position output, for a log without an EKF origin
POSITION_MESSAGES = {"POS": "the autopilot's position output",
                     "AHR2": "the autopilot's backup DCM estimate"}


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


# the numeric columns each handler reads (besides the time): a damaged FMT that renamed or retyped
# one makes its messages unusable (skipped and counted), never an AttributeError later on
TAKEN = {
    "IMU": ("AccX", "AccY", "AccZ", "GyrX", "GyrY", "GyrZ"),
    "GPS": ("Status", "NSats", "Lat", "Lng", "Alt", "Spd", "GCrs", "VZ"),
    "GPA": ("HAcc", "VAcc", "SAcc"),
    "BARO": ("Alt",),
    "ATT": ("Roll", "Pitch", "Yaw"),
    **dict.fromkeys(EKF_MESSAGES, ("Roll", "Pitch", "Yaw", "VN", "VE", "VD", "PN", "PE", "PD")),
    "POS": ("Lat", "Lng", "Alt"),
    "AHR2": ("Roll", "Pitch", "Yaw", "Lat", "Lng", "Alt"),
    "ORGN": ("Type", "Lat", "Lng", "Alt"),
    "PARM": ("Value",),
}


def _unusable(m: object, name: str) -> str:
    """What makes a message of a type the reader takes unusable ("" when nothing does)."""
    base = name[:-1] if name[-1:] in "23" and name[:-1] in ("IMU", "GPS") else name
    taken = TAKEN.get(base)
    if taken is None:
        return ""
    fields = set(getattr(m, "_fieldnames", ()))
    time_fields = ("TimeUS", "T") if base == "GPS" else ("TimeUS", "TimeMS")
    if base not in ("ORGN", "PARM") and not fields.intersection(time_fields):
        return f"no time column ({' or '.join(time_fields)})"
    for column in (*taken, *(c for c in ("I", "C") if c in fields)):  # instance, EKF core
        if column not in fields:
            return f"no {column} column"
        if not isinstance(getattr(m, column), int | float):
            return f"{column} is not a number"
    return ""


def _time_s(m: object) -> float:
    """A message's boot time (s): ``TimeUS`` (ArduPilot 3.5 and later) or ``TimeMS`` before it,
    where GPS messages carry boot time in ``T`` (their ``TimeMS`` is the GPS time of week)."""
    us = getattr(m, "TimeUS", None)
    if us is not None:
        return us * 1e-6
    if m.get_type() in ("GPS", "GPS2"):
        return m.T * 1e-3
    return m.TimeMS * 1e-3


def _gps_time_s(m: object) -> float:
    """A GPS message's GPS time (s since the GPS epoch): ``Week``/``TimeMS`` in 3.x logs,
    ``GWk``/``GMS`` later; NaN when the receiver gave no time (week 0)."""
    week, ms = ((m.Week, m.TimeMS) if getattr(m, "TimeUS", None) is None
                else (getattr(m, "GWk", 0), getattr(m, "GMS", 0)))
    return float(week) * 604800.0 + float(ms) * 1e-3 if week else math.nan


def _instance(m: object, name: str, base: str) -> int | None:
    """Instance of a ``base`` message (IMU, GPS...): the ``I`` field of newer logs, the digit of
    IMU2/GPS2 in older ones; None when ``name`` is not one of them."""
    if name == base:
        return int(getattr(m, "I", 0))
    if name.startswith(base) and name[len(base):] in ("2", "3"):
        return int(name[len(base):]) - 1
    return None


@dataclass(slots=True)
class _ImuStream:
    t_s: list[float] = field(default_factory=list)
    accel: list[tuple[float, float, float]] = field(default_factory=list)
    gyro: list[tuple[float, float, float]] = field(default_factory=list)
    healthy: int = 0
    errors: list[int] = field(default_factory=list)

    def add(self, m: object) -> None:
        self.t_s.append(_time_s(m))
        self.accel.append((m.AccX, m.AccY, m.AccZ))
        self.gyro.append((m.GyrX, m.GyrY, m.GyrZ))
        d = m.to_dict()
        flags = [d[k] for k in ("GH", "AH", "GyHlt", "AcHlt") if k in d]
        self.healthy += all(int(f) == 1 for f in flags)
        self.errors.append(sum(int(d[k]) for k in ("EG", "EA", "ErrG", "ErrA") if k in d))

    def health(self) -> ImuHealth:
        n = len(self.t_s)
        return ImuHealth(n, self.healthy / n if n else 0.0,
                         max(self.errors) - self.errors[0] if self.errors else 0)


# the receiver's own accuracy (horizontal, vertical m; speed m/s): GPA in ArduPilot 3.4 and
# later; UBX3 (u-blox NAV-POSLLH/NAV-VELNED hAcc, vAcc, sAcc) in 3.x logs of a u-blox receiver
ACCURACY_MESSAGES = {"GPA": ("I", "HAcc", "VAcc", "SAcc"),
                     "UBX3": ("Instance", "hAcc", "vAcc", "sAcc")}
ACCURACY_MAX_AGE_S = 0.05  # an accuracy report belongs to the fix logged with it
MAG_FIELDS = ("MagX", "MagY", "MagZ")  # all zero throughout: the compass never read


@dataclass(slots=True)
class _Accuracies:
    """The receivers' accuracy reports per instance, in boot time order."""

    t_s: dict[int, list[float]] = field(default_factory=dict)
    values: dict[int, list[tuple[float, float, float]]] = field(default_factory=dict)

    def add(self, m: object, name: str) -> None:
        inst, *keys = ACCURACY_MESSAGES[name]
        i = int(getattr(m, inst, 0))
        self.t_s.setdefault(i, []).append(_time_s(m))
        self.values.setdefault(i, []).append(tuple(float(getattr(m, k, math.nan)) for k in keys))

    def at(self, i: int, t_s: float) -> tuple[float, float, float] | None:
        """The report of instance ``i`` nearest ``t_s`` (boot s), if within the max age."""
        times = self.t_s.get(i)
        if not times:
            return None
        k = int(np.searchsorted(times, t_s))
        near = min((j for j in (k - 1, k) if 0 <= j < len(times)),
                   key=lambda j: abs(times[j] - t_s))
        return self.values[i][near] if abs(times[near] - t_s) <= ACCURACY_MAX_AGE_S else None


def _gnss_fix(m: object, accuracy: tuple[float, float, float] | None, undulation_m: float,
              clock: BootClock, lag_s: float) -> GnssFix:
    speed = float(m.Spd)
    course = math.radians(float(m.GCrs))
    vel = np.array([speed * math.cos(course), speed * math.sin(course), float(m.VZ)])
    sigma_h = sigma_v = sigma_vel = math.nan
    if accuracy is not None:
        sigma_h, sigma_v, sigma_vel = (a if a > 0 else math.nan for a in accuracy)
    return GnssFix(
        t_s=clock.gps_seconds(_time_s(m)) - lag_s,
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


def _ekf_core(m: object) -> int:
    """XKF1 carries its core in ``C``; NKF1 and EKF1 are always core 0."""
    return int(getattr(m, "C", 0))


def _hidden_formats(path: Path, issues: list[ParseIssue]) -> Path | None:
    """A temporary copy of the log with its damaged FMT records' headers cleared (so DFReader
    skips them, and their messages, as damaged bytes), or None when every FMT is sound."""
    blob = bytearray(path.read_bytes())
    damaged = damaged_formats(blob)
    if not damaged:
        return None
    for offset, what in damaged:
        issues.append(ParseIssue(f"byte {offset}", f"damaged FMT record ({what}): skipped, its "
                                                   "messages are skipped as damaged bytes"))
        blob[offset:offset + 2] = b"\0\0"
    fd, name = tempfile.mkstemp(suffix=".BIN", prefix="companion-df-")
    with os.fdopen(fd, "wb") as fh:
        fh.write(blob)
    return Path(name)


def read_dataflash(path: str | Path, undulation_m: float = 0.0,
                   imu_instance: int | None = None,
                   progress: Callable[[float], None] | None = None) -> LogData:
    """Read a DataFlash log of any ArduPilot era; damaged parts are skipped and listed in
    ``issues``, and so are the IMU and GNSS instances chosen and where the reference came from.

    ``imu_instance`` None takes the healthiest IMU (``companion.logs.instances``); 0 is IMU,
    1 IMU2 (or ``I`` = 1 in newer logs)... Raises LogError when the file is not a DataFlash log.
    """
    from pymavlink import DFReader

    path = Path(path)
    with open(path, "rb") as fh:
        head = fh.read(2)
    if head != DATAFLASH_MAGIC:
        raise LogError(f"{path}: not a DataFlash log (first bytes {head.hex() or 'empty'})")
    data = LogData(format="dataflash", path=str(path))
    repaired = _hidden_formats(path, data.issues)
    chatter = io.StringIO()
    try:
        with (contextlib.redirect_stdout(chatter), contextlib.redirect_stderr(chatter),
              _quiet_native_stderr()):
            try:
                reader = DFReader.DFReader_binary(str(repaired or path), zero_time_base=False)
            except Exception as exc:  # DFReader raises bare exceptions on broken indexes
                raise LogError(f"{path}: DataFlash index failed: {exc}") from exc
            _read_messages(reader, data, undulation_m, imu_instance, progress)
    finally:
        if repaired is not None:
            repaired.unlink()
    for line in chatter.getvalue().splitlines()[:20]:
        log.debug("DFReader: %s", line)
    return data


# the autopilot's attitude (ATT) is of the IMU frame rotated by this roll, pitch, yaw (rad)
AHRS_TRIM_PARAMS = ("AHRS_TRIM_X", "AHRS_TRIM_Y", "AHRS_TRIM_Z")
GPS_DELAY_PARAMS = frozenset(n for names in DELAY_PARAMS.values() for n in names)


def _read_messages(reader: object, data: LogData, undulation_m: float,
                   imu_instance: int | None, progress: Callable[[float], None] | None) -> None:
    imus: dict[int, _ImuStream] = {}
    gnss_msgs: dict[int, list[object]] = {}
    accuracies = _Accuracies()
    ekf: dict[str, list[object]] = {name: [] for name in EKF_MESSAGES}
    positions: dict[str, list[object]] = {name: [] for name in POSITION_MESSAGES}
    origin: tuple[float, float, float] | None = None
    skipped = TalliedIssues(data.issues, "damaged stretch(es) skipped")
    unusable = TalliedIssues(data.issues, "message(s) of a damaged format skipped")
    verdicts: dict[object, str] = {}
    trim = [0.0, 0.0, 0.0]
    delays: dict[str, float] = {}
    texts: list[str] = []
    compass = {"logged": 0, "nonzero": 0}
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
            skipped.add(f"byte {before} (message {index})",
                        f"{reader.offset - before - length} damaged byte(s) skipped")
        if progress is not None and index % 5000 == 0:
            progress(reader.offset / max(reader.data_len, 1))
        name = m.get_type()
        if (why := verdicts.get(m.fmt)) is None:  # it depends on the FMT alone: once per type
            why = verdicts[m.fmt] = _unusable(m, name)
        if why:
            unusable.add(f"byte {before} (message {index})", f"{name}: {why}: skipped")
            continue
        if (i := _instance(m, name, "IMU")) is not None:
            imus.setdefault(i, _ImuStream()).add(m)
        elif (i := _instance(m, name, "GPS")) is not None:
            gnss_msgs.setdefault(i, []).append(m)
        elif name in ACCURACY_MESSAGES:
            accuracies.add(m, name)
        elif name == "BARO" and int(getattr(m, "I", 0)) == 0:
            data.baro.append(BaroSample(_time_s(m), float(m.Alt)))
        elif name == "ATT":
            data.attitude.append(AttitudeSample(_time_s(m), np.radians(
                [float(m.Roll), float(m.Pitch), float(m.Yaw)])))
        elif name == "MAG":
            compass["logged"] += 1
            compass["nonzero"] += any(float(getattr(m, k, 0)) != 0 for k in MAG_FIELDS)
        elif name in EKF_MESSAGES and _ekf_core(m) == 0:
            ekf[name].append(m)
        elif name in POSITION_MESSAGES:
            positions[name].append(m)
        elif name == "PARM" and m.Name in AHRS_TRIM_PARAMS:
            trim[AHRS_TRIM_PARAMS.index(m.Name)] = float(m.Value)
        elif name == "PARM" and m.Name in GPS_DELAY_PARAMS:
            delays[m.Name] = float(m.Value)
        elif name == "MSG":
            texts.append(str(getattr(m, "Message", "")))
        elif name == "ORGN" and int(m.Type) == 0 and origin is None:
            origin = (math.radians(float(m.Lat)), math.radians(float(m.Lng)),
                      float(m.Alt) + undulation_m)
    skipped.close("damage")
    unusable.close("damaged formats")
    data.messages = index
    tail = reader.data_len - reader.offset
    if tail > 0:
        data.issues.append(ParseIssue(f"byte {reader.offset}",
                                      f"log ends inside a message ({tail} byte(s) left): "
                                      "truncated"))
    clock = _boot_clock(gnss_msgs, data)
    for stream in imus.values():
        stream.t_s = [clock.gps_seconds(t) for t in stream.t_s]
    data.baro = [dataclasses.replace(b, t_s=clock.gps_seconds(b.t_s)) for b in data.baro]
    data.attitude = [dataclasses.replace(a, t_s=clock.gps_seconds(a.t_s))
                     for a in data.attitude]
    _take_imu(imus, imu_instance, data)
    _take_gnss(gnss_msgs, accuracies, undulation_m, clock, data,
               lambda i: receiver_lag_s(delays, texts, i))
    if compass["logged"] and not compass["nonzero"]:
        _reference_yaw(data)
    data.baro = sort_by_time(data.baro, data.issues, "BARO")
    data.meta["ahrs_trim_rad"] = tuple(trim)
    _take_reference(ekf, positions, origin, undulation_m, clock, data)


def _boot_clock(gnss_msgs: dict[int, list[object]], data: LogData) -> BootClock:
    """The boot clock measured against the first receiver's GPS time
    (``companion.logs.clockrate``): when it runs wrong, every time in the log is put on GPS
    seconds, said in ``issues``; else the boot clock as it is."""
    fixes = [m for m in gnss_msgs.get(min(gnss_msgs), []) if int(m.Status) >= 3] \
        if gnss_msgs else []
    clock = measure_boot_clock(np.array([_time_s(m) for m in fixes]),
                               np.array([_gps_time_s(m) for m in fixes]))
    if clock is None or not needs_rescale(clock):
        return BootClock()
    data.issues.append(ParseIssue("clock", f"the boot clock runs at {clock.boot_per_gps:.5f} "
                                           "of GPS time: every time stamp rescaled to GPS "
                                           "seconds"))
    data.meta["boot_per_gps"] = clock.boot_per_gps
    return clock


def _reference_yaw(data: LogData) -> None:
    """A log whose compass read zero throughout: the autopilot's yaw is not a heading, so ATT's
    yaw is turned by the offset GNSS shows (``companion.logs.heading``), said in ``issues``;
    without enough motion to measure it, said too (the start heading is then the autopilot's)."""
    fixes = [f for f in data.gnss if f.fix_type >= 3]
    found = None
    if data.imu and data.attitude and fixes:
        found = measure_heading_offset(
            np.array([s.t_s for s in data.imu]), np.array([s.accel_mps2 for s in data.imu]),
            np.array([a.t_s for a in data.attitude]),
            np.array([a.euler_rad for a in data.attitude]),
            np.array([f.t_s for f in fixes]), np.array([f.vel_ned_mps for f in fixes]))
    if found is None:
        data.issues.append(ParseIssue("MAG", "the compass read zero throughout: the autopilot's "
                                             "yaw is not a heading, and too little motion to "
                                             "measure its offset from GNSS"))
        return
    turn = np.array([0.0, 0.0, found.offset_rad])
    data.attitude = [dataclasses.replace(a, euler_rad=a.euler_rad + turn) for a in data.attitude]
    data.meta["yaw_offset_rad"] = found.offset_rad
    data.issues.append(ParseIssue("MAG", f"the compass read zero throughout: the autopilot's yaw "
                                         f"is not a heading; turned by "
                                         f"{math.degrees(found.offset_rad):+.1f} deg, measured "
                                         f"from GNSS velocity changes against the specific "
                                         f"force ({found.windows} windows, t={found.t0_s:.1f}-"
                                         f"{found.t1_s:.1f} s, agreement {found.agreement:.2f})"))


def _take_imu(imus: dict[int, _ImuStream], wanted: int | None, data: LogData) -> None:
    if not imus:
        data.issues.append(ParseIssue("IMU", "no IMU messages in the log"))
        return
    if wanted is None:
        wanted, why = choose_imu({i: s.health() for i, s in imus.items()})
    elif wanted in imus:
        why = f"IMU instance {wanted} (as asked)"
    else:
        data.issues.append(ParseIssue("IMU", f"no IMU instance {wanted} in the log (it has "
                                             f"{', '.join(map(str, sorted(imus)))})"))
        return
    if len(imus) > 1 or wanted != 0:
        data.issues.append(ParseIssue("IMU", f"using {why}"))
    s = imus[wanted]
    data.imu = finalize_imu(np.array(s.t_s), np.array(s.accel), np.array(s.gyro), data.issues,
                            f"IMU instance {wanted}")
    data.meta["imu"] = why


def _take_gnss(msgs: dict[int, list[object]], accuracies: _Accuracies,
               undulation_m: float, clock: BootClock, data: LogData,
               lag: Callable[[int], tuple[float, str]]) -> None:
    """The healthiest receiver's fixes, each stamped when it was measured: its log stamp less
    the receiver's lag (``companion.logs.gnss_lag``)."""
    if not msgs:
        return
    lags = {i: lag(i) for i in msgs}
    streams = {i: [_gnss_fix(m, accuracies.at(i, _time_s(m)), undulation_m, clock, lags[i][0])
                   for m in ms]
               for i, ms in msgs.items()}
    best, why = choose_gnss(streams)
    if len(streams) > 1:
        data.issues.append(ParseIssue("GPS", f"using {why}"))
    data.gnss = sort_by_time(streams[best], data.issues, "GPS")
    data.meta["gnss"] = why
    data.meta["gnss_lag"] = f"{lags[best][0]:.2f} s ({lags[best][1]})"


def _take_reference(ekf: dict[str, list[object]], positions: dict[str, list[object]],
                    origin: tuple[float, float, float] | None, undulation_m: float,
                    clock: BootClock, data: LogData) -> None:
    """The EKF solution placed by its origin (ORGN); without one, the autopilot's geodetic
    position output (POS, else AHR2), said in ``issues``; else no reference, said too."""
    source = next((name for name in EKF_MESSAGES if ekf[name]), None)
    if source is not None and origin is not None:
        data.reference = _reference(source, ekf[source], origin, clock)
        data.meta["ekf_origin_deg"] = (math.degrees(origin[0]), math.degrees(origin[1]),
                                       origin[2])
        return
    fallback = next((name for name in POSITION_MESSAGES if positions[name]), None)
    why = f"no EKF origin (ORGN) to place {source}'s positions" if source else "no EKF solution"
    if fallback is None:
        data.issues.append(ParseIssue("reference", f"{why} and no POS or AHR2: no reference"))
        return
    data.issues.append(ParseIssue("reference", f"{why}: reference from {fallback} "
                                               f"({POSITION_MESSAGES[fallback]})"))
    data.reference = _position_reference(fallback, positions[fallback], undulation_m,
                                         data.attitude, clock)


def _position_reference(source: str, msgs: list[object], undulation_m: float,
                        attitude: list[AttitudeSample], clock: BootClock) -> Reference:
    """Geodetic positions as logged (MSL + N); no velocity; attitude from ATT (AHR2 its own)."""
    t = np.array([clock.gps_seconds(_time_s(m)) for m in msgs])
    if source == "AHR2":
        euler = np.array([[m.Roll, m.Pitch, m.Yaw] for m in msgs], dtype=float)
    else:
        euler = attitude_deg_at(attitude, t, max_gap_s=0.2)
    return Reference(
        source=source, t_s=t,
        lat_deg=np.array([m.Lat for m in msgs], dtype=float),
        lon_deg=np.array([m.Lng for m in msgs], dtype=float),
        height_m=np.array([m.Alt for m in msgs], dtype=float) + undulation_m,
        vel_ned_mps=np.full((len(t), 3), np.nan), euler_deg=euler)


def _reference(source: str, msgs: list[object], origin: tuple[float, float, float],
               clock: BootClock) -> Reference:
    """EKF NED position from the origin -> geodetic (WGS-84 tangent plane; ArduPilot's own
    spherical conversion differs by < 1 mm within 100 m of the origin)."""
    n = len(msgs)
    lat, lon, h = np.empty(n), np.empty(n), np.empty(n)
    for i, m in enumerate(msgs):
        la, lo, hh = ned_to_geodetic(np.array([m.PN, m.PE, m.PD], dtype=float), origin)
        lat[i], lon[i], h[i] = math.degrees(la), math.degrees(lo), hh
    return Reference(
        source=source,
        t_s=np.array([clock.gps_seconds(_time_s(m)) for m in msgs]),
        lat_deg=lat, lon_deg=lon, height_m=h,
        vel_ned_mps=np.array([[m.VN, m.VE, m.VD] for m in msgs], dtype=float),
        euler_deg=np.array([[m.Roll, m.Pitch, m.Yaw] for m in msgs], dtype=float),
    )
