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
