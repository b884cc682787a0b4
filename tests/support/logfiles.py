"""Shared inputs for the log-reader and replay tests: paths to the real fixtures, small
generated logs."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest

from companion.mavlink._pymavlink import mavlink

SHARED = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
LOGS = SHARED / "logs"
BIN = LOGS / "ardupilot_plane_test.BIN"
ULG = LOGS / "px4_sample_log_small.ulg"

G0 = 9.80665
LAT0, LON0, ALT0 = 47.397742, 8.545594, 488.0  # a field near Zurich

MOVING_LAT0, MOVING_LON0, MOVING_H0 = 47.0, 8.0, 500.0  # write_moving_csv's track


def need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"{path} absent (shared data not available)")
    return path


def write_tlog(path: Path, seconds: float = 6.0, imu_hz: float = 50.0, gps_hz: float = 5.0,
               speed_mps: float = 0.0, seed: int = 1, imu_message: str = "RAW_IMU") -> Path:
    """A small ArduPilot-like tlog: HEARTBEAT, RAW_IMU, GPS_RAW_INT, ATTITUDE,
    GLOBAL_POSITION_INT, encoded with pymavlink's MAVLink 2 encoder, level and heading north."""
    rng = np.random.default_rng(seed)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    unix0_us = 1_700_000_000_000_000
    boot0_ms = 100_000
    out = bytearray()

    def put(t_s: float, msg: object) -> None:
        out.extend(struct.pack(">Q", unix0_us + round(t_s * 1e6)))
        out.extend(msg.pack(mav))

    events: list[tuple[float, int, str]] = []
    events += [(i / imu_hz, 0, "imu") for i in range(int(seconds * imu_hz))]
    events += [(i / gps_hz + 0.003, 1, "gps") for i in range(int(seconds * gps_hz))]
    events += [(i * 1.0, 2, "hb") for i in range(int(seconds) + 1)]
    events += [(i / 10.0 + 0.001, 3, "att") for i in range(int(seconds * 10))]
    for t, _, kind in sorted(events):
        boot_ms = boot0_ms + round(t * 1000)
        north_m = speed_mps * t
        lat = LAT0 + math.degrees(north_m / 6_371_000.0)
        if kind == "hb":
            put(t, mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3))
        elif kind == "imu" and imu_message == "HIGHRES_IMU":
            acc = np.array([0.0, 0.0, -G0]) + rng.normal(0, 0.05, 3)
            gyr = rng.normal(0, 0.002, 3)
            put(t, mavlink.MAVLink_highres_imu_message(
                boot_ms * 1000, *acc, *gyr, 0, 0, 0, 1013.0, 0, 0, 20.0, 0x3F))
        elif kind == "imu":
            acc = np.array([0.0, 0.0, -G0]) + rng.normal(0, 0.05, 3)
            gyr = rng.normal(0, 0.002, 3)
            put(t, mavlink.MAVLink_raw_imu_message(
                boot_ms * 1000, *(round(v * 1000 / G0) for v in acc),
                *(round(v * 1000) for v in gyr), 0, 0, 0))
        elif kind == "gps":
            put(t, mavlink.MAVLink_gps_raw_int_message(
                boot_ms * 1000, 3, round(lat * 1e7), round(LON0 * 1e7), round(ALT0 * 1000),
                80, 120, round(speed_mps * 100), 0, 12, 0, 1500, 2500, 300, 0))
        elif kind == "att":
            put(t, mavlink.MAVLink_attitude_message(boot_ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
            put(t, mavlink.MAVLink_global_position_int_message(
                boot_ms, round(lat * 1e7), round(LON0 * 1e7), round(ALT0 * 1000), 0,
                round(speed_mps * 100), 0, 0, 0))
    path.write_bytes(bytes(out))
    return path


def tlog_packet_offsets(blob: bytes) -> list[int]:
    """Byte offset of every packet's stamp in a tlog ``write_tlog`` made (unsigned MAVLink 2)."""
    offsets, pos = [], 0
    while pos < len(blob):
        offsets.append(pos)
        pos += 8 + mavlink.HEADER_LEN_V2 + blob[pos + 9] + 2
    return offsets


@pytest.fixture
def make_tlog():
    """The tlog writer above, for tests that need their own variant."""
    return write_tlog


@pytest.fixture
def tlog_path(tmp_path: Path) -> Path:
    return write_tlog(tmp_path / "static.tlog")


@pytest.fixture
def bin_path() -> Path:
    return need(BIN)


@pytest.fixture
def ulg_path() -> Path:
    return need(ULG)


# ----- DataFlash -------------------------------------------------------------------------------
DF_HEAD = b"\xa3\x95"
# name: (format, columns) of the ArduPilot 4.x messages the reader takes, plus BCN (never logged)
DF_MESSAGES_4 = {
    "IMU": ("QBffffffIIBB", "TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ,EG,EA,GH,AH"),
    "GPS": ("QBBIHBCLLefff", "TimeUS,I,Status,GMS,GWk,NSats,HDop,Lat,Lng,Alt,Spd,GCrs,VZ"),
    "GPA": ("QBCCCC", "TimeUS,I,VDop,HAcc,VAcc,SAcc"),
    "ATT": ("Qfff", "TimeUS,Roll,Pitch,Yaw"),
    "XKF1": ("QBfffffffff", "TimeUS,C,Roll,Pitch,Yaw,VN,VE,VD,PN,PE,PD"),
    "ORGN": ("QBLLe", "TimeUS,Type,Lat,Lng,Alt"),
    "POS": ("QLLf", "TimeUS,Lat,Lng,Alt"),
    "BCN": ("QBBfffffff", "TimeUS,Health,Cnt,D0,D1,D2,D3,PosX,PosY,PosZ"),
    "PARM": ("QNf", "TimeUS,Name,Value"),
    "MSG": ("QZ", "TimeUS,Message"),
}
# ArduPilot 3.x: TimeMS, IMU2 instead of an instance field, GPS boot time in T (TimeMS is the
# GPS time of week), the u-blox accuracy in UBX3 (no GPA), EKF1 and no ORGN
DF_MESSAGES_3 = {
    "IMU": ("Iffffff", "TimeMS,GyrX,GyrY,GyrZ,AccX,AccY,AccZ"),
    "IMU2": ("Iffffff", "TimeMS,GyrX,GyrY,GyrZ,AccX,AccY,AccZ"),
    "GPS": ("BIHBCLLeefffI", "Status,TimeMS,Week,NSats,HDop,Lat,Lng,RelAlt,Alt,Spd,GCrs,VZ,T"),
    "UBX3": ("IBfff", "TimeMS,Instance,hAcc,vAcc,sAcc"),
    "MAG": ("Ihhh", "TimeMS,MagX,MagY,MagZ"),
    "ATT": ("Ifff", "TimeMS,Roll,Pitch,Yaw"),
    "EKF1": ("Ifffffffff", "TimeMS,Roll,Pitch,Yaw,VN,VE,VD,PN,PE,PD"),
    "AHR2": ("IffffLL", "TimeMS,Roll,Pitch,Yaw,Alt,Lat,Lng"),
}
_DF_STRUCT = {"B": "B", "C": "H", "e": "i", "f": "f", "h": "h", "H": "H", "I": "I", "L": "i",
              "Q": "Q", "N": "16s", "Z": "64s"}
_DF_SCALE = {"C": 100.0, "e": 100.0, "L": 1e7}  # stored integer = value * scale


class DataFlashWriter:
    """A DataFlash log built message by message, values in the units DFReader returns."""

    def __init__(self, messages: dict[str, tuple[str, str]]) -> None:
        self.out = bytearray()
        self.types: dict[str, tuple[int, str, list[str]]] = {}
        self._fmt(0x80, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns", 89)
        for i, (name, (fmt, cols)) in enumerate(messages.items()):
            size = 3 + struct.calcsize("<" + "".join(_DF_STRUCT[c] for c in fmt))
            self._fmt(0x81 + i, name, fmt, cols, size)
            self.types[name] = (0x81 + i, fmt, cols.split(","))

    def _fmt(self, mtype: int, name: str, fmt: str, cols: str, size: int) -> None:
        self.out += DF_HEAD + bytes([0x80]) + struct.pack(
            "<BB4s16s64s", mtype, size, name.encode(), fmt.encode(), cols.encode())

    def put(self, name: str, **values: float | str) -> None:
        mtype, fmt, cols = self.types[name]
        packed = [str(values.get(c, "")).encode() if f in "NZ" else
                  values.get(c, 0.0) if f == "f" else round(values.get(c, 0) * _DF_SCALE.get(f, 1))
                  for c, f in zip(cols, fmt, strict=True)]
        self.out += DF_HEAD + bytes([mtype]) + struct.pack(
            "<" + "".join(_DF_STRUCT[c] for c in fmt), *packed)

    def write(self, path: Path) -> Path:
        path.write_bytes(bytes(self.out))
        return path


def write_dataflash(path: Path, era: int = 4, seconds: float = 4.0, imus: int = 1,
                    gps_instances: int = 1, orgn: bool = True, pos: bool = True,
                    sick_imu: int | None = None, sick_gps: int | None = None,
                    boot_per_gps: float = 1.0, zero_mag: bool = False,
                    params: dict[str, float] | None = None, texts: tuple[str, ...] = ()) -> Path:
    """A static quad's DataFlash log: IMU at 50 Hz per instance, GPS at 5 Hz, ATT and the EKF at
    10 Hz. ``sick_imu`` has its health flags down and errors counting; ``sick_gps`` no fix.
    ``boot_per_gps`` is the rate of the boot clock that stamps the messages (boot seconds per
    GPS second; the Erle PXF's runs at 12/13); with 3.x messages the GPS time is logged, and
    MAG, all zero with ``zero_mag`` (a compass that never read, as on the Erle PXF). A 4.x log
    starts with ``params`` (PARM) and ``texts`` (MSG)."""
    w = DataFlashWriter(DF_MESSAGES_4 if era >= 4 else DF_MESSAGES_3)
    boot_s = 100.0
    for name, value in (params or {}).items():
        w.put("PARM", TimeUS=boot_s * 1e6, Name=name, Value=value)
    for text in texts:
        w.put("MSG", TimeUS=boot_s * 1e6, Message=text)
    if era >= 4 and orgn:
        w.put("ORGN", TimeUS=boot_s * 1e6, Type=0, Lat=LAT0, Lng=LON0, Alt=ALT0)
    for k in range(int(seconds * 50)):
        t_gps = boot_s + k / 50.0
        t = boot_s + k / 50.0 * boot_per_gps
        for i in range(imus):
            sick = i == sick_imu
            vals = dict(GyrX=0.001, AccZ=-G0, GH=0 if sick else 1, AH=0 if sick else 1,
                        EG=k if sick else 0)
            if era >= 4:
                w.put("IMU", TimeUS=t * 1e6, I=i, **vals)
            else:
                w.put("IMU" if i == 0 else f"IMU{i + 1}", TimeMS=t * 1e3, **vals)
        if k % 10 == 0:
            for i in range(gps_instances):
                fix = dict(Status=1 if i == sick_gps else 3, NSats=4 if i == sick_gps else 14,
                           HDop=0.7, Lat=LAT0, Lng=LON0, Alt=ALT0, Spd=0.0, GCrs=0.0, VZ=0.0)
                if era >= 4:
                    w.put("GPS", TimeUS=t * 1e6, I=i, **fix)
                    w.put("GPA", TimeUS=t * 1e6, I=i, HAcc=0.8, VAcc=1.2, SAcc=0.2)
                else:  # TimeMS is the GPS time of week here, boot time is T
                    w.put("GPS", TimeMS=3e8 + t_gps * 1e3, Week=2200, T=t * 1e3, **fix)
                    w.put("UBX3", TimeMS=t * 1e3, Instance=i, hAcc=2.3, vAcc=4.0, sAcc=0.6)
        if k % 5 == 0:
            if era >= 4:
                w.put("ATT", TimeUS=t * 1e6)
                w.put("XKF1", TimeUS=t * 1e6, C=0)
                if pos:
                    w.put("POS", TimeUS=t * 1e6, Lat=LAT0, Lng=LON0, Alt=ALT0)
            else:
                w.put("ATT", TimeMS=t * 1e3)
                w.put("MAG", TimeMS=t * 1e3, **({} if zero_mag else dict(MagX=200, MagZ=-400)))
                w.put("EKF1", TimeMS=t * 1e3)
                if pos:
                    w.put("AHR2", TimeMS=t * 1e3, Alt=ALT0, Lat=LAT0, Lng=LON0)
    return w.write(path)


# ----- ULog ------------------------------------------------------------------------------------
_ULOG_TYPES = {"uint64_t": "Q", "int32_t": "i", "float": "f", "uint8_t": "B"}
BARO_ALT0_M = 312.5  # the synthetic ULog's barometric altitude (m, on its own datum)
ULOG_TOPICS = {
    "sensor_combined": "uint64_t timestamp;float[3] gyro_rad;float[3] accelerometer_m_s2",
    "vehicle_gps_position": ("uint64_t timestamp;int32_t lat;int32_t lon;int32_t alt;"
                             "int32_t alt_ellipsoid;float eph;float epv;float vel_n_m_s;"
                             "float vel_e_m_s;float vel_d_m_s;uint8_t fix_type;"
                             "uint8_t satellites_used"),
    "vehicle_air_data": "uint64_t timestamp;float baro_alt_meter",
}


def _ulog_struct(fields: str) -> str:
    out = "<"
    for f in fields.split(";"):
        kind, _ = f.split(" ")
        base, _, n = kind.partition("[")
        out += (n.rstrip("]") or "") + _ULOG_TYPES[base]
    return out


def write_ulog(path: Path, seconds: float = 4.0, gps_instances: int = 1,
               sick_gps: int | None = None, params: dict[str, float] | None = None) -> Path:
    """A static PX4 ULog: sensor_combined at 50 Hz, GNSS at 5 Hz per receiver instance
    (``sick_gps`` has no fix), the barometer at 10 Hz, float ``params``; the ULog file format as
    documented (header, F, P, A and D)."""
    out = bytearray(b"ULog\x01\x12\x35\x01" + struct.pack("<Q", 0))

    def msg(kind: str, body: bytes) -> None:
        out.extend(struct.pack("<HB", len(body), ord(kind)) + body)

    msg("B", bytes(40))
    for name, fields in ULOG_TOPICS.items():
        msg("F", f"{name}:{fields}".encode())
    for name, value in (params or {}).items():
        key = f"float {name}".encode()
        msg("P", struct.pack("<B", len(key)) + key + struct.pack("<f", value))
    msg("A", struct.pack("<BH", 0, 0) + b"sensor_combined")
    for i in range(gps_instances):
        msg("A", struct.pack("<BH", i, 1 + i) + b"vehicle_gps_position")
    baro_id = 1 + gps_instances
    msg("A", struct.pack("<BH", 0, baro_id) + b"vehicle_air_data")
    sc, gps, baro = (_ulog_struct(ULOG_TOPICS[n]) for n in ULOG_TOPICS)
    for k in range(int(seconds * 50)):
        t_us = 10_000_000 + k * 20_000
        msg("D", struct.pack("<H", 0) + struct.pack(sc, t_us, 0.001, 0, 0, 0, 0, -G0))
        if k % 10 == 0:
            for i in range(gps_instances):
                fix, sats = (0, 3) if i == sick_gps else (3, 15)
                msg("D", struct.pack("<H", 1 + i) + struct.pack(
                    gps, t_us, round(LAT0 * 1e7), round(LON0 * 1e7), round(ALT0 * 1e3),
                    round((ALT0 + 48.0) * 1e3), 0.8, 1.2, 0.0, 0.0, 0.0, fix, sats))
        if k % 5 == 0:
            msg("D", struct.pack("<H", baro_id) + struct.pack(baro, t_us, BARO_ALT0_M))
    path.write_bytes(bytes(out))
    return path


def write_moving_csv(tmp_path: Path, seconds: float = 20.0, speed_mps: float = 5.0
                     ) -> tuple[Path, Path]:
    """Level flight north at constant speed: the IMU senses only gravity (earth rate and
    transport rate, < 1e-4 rad/s, are left out: a few cm over the run)."""
    rng = np.random.default_rng(7)
    imu = ["t_s,ax,ay,az,gx,gy,gz"]
    for k in range(int(seconds * 100)):
        a = np.array([0.0, 0.0, -G0]) + rng.normal(0, 0.02, 3)
        g = rng.normal(0, 1e-4, 3)
        imu.append(f"{k * 0.01:.2f},{a[0]:.5f},{a[1]:.5f},{a[2]:.5f},{g[0]:.6f},{g[1]:.6f},"
                   f"{g[2]:.6f}")
    gnss = ["t_s,lat_deg,lon_deg,alt_m,vn_mps,ve_mps,vd_mps,sigma_h_m,sigma_v_m"]
    for k in range(int(seconds * 5)):
        t = k * 0.2
        lat = MOVING_LAT0 + math.degrees(speed_mps * t / 6_367_000.0)
        gnss.append(f"{t:.1f},{lat:.9f},{MOVING_LON0},{MOVING_H0},{speed_mps},0,0,0.5,1.0")
    (tmp_path / "imu.csv").write_text("\n".join(imu) + "\n")
    (tmp_path / "gnss.csv").write_text("\n".join(gnss) + "\n")
    return tmp_path / "imu.csv", tmp_path / "gnss.csv"
